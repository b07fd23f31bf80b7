#!/usr/bin/env bash
# Issue 25 on one card, in one call: the size12m update and the delayed updates of this tree,
# then the same updates with the package of an earlier commit unpacked under old/ (git archive
# <commit> delayjax benchmarks pyproject.toml | tar -x -C old), on the same warm card.
#   OUT=... benchmarks/device_before_after.sh
set -u
out=${OUT:-bench-out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
bench=(python3 -m pytest --benchmark-only -q -rs -p no:cacheprovider)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
git rev-parse HEAD >>"$out/gpu.txt" 2>/dev/null
T=benchmarks/test_delayed_update.py::test_delayed_update
U=benchmarks/test_train_step.py::test_update_throughput
DELAYJAX_BENCH_JSONL="$out/train.jsonl" timeout 150 "${bench[@]}" "$U[size12m-1]" "$U[size1m-1]" \
  2>&1 | tail -2
if [[ -d old/delayjax ]]; then  # git archive <commit> delayjax benchmarks pyproject.toml
  (cd old && python3 -c "import delayjax; print('old:', delayjax.__file__)" &&
    DELAYJAX_BENCH_JSONL="$out/train-old.jsonl" timeout 150 "${bench[@]}" "$U[size12m-1]" \
      "$U[size1m-1]" 2>&1 | tail -2)
fi
export DELAYJAX_BENCH_JSONL="$out/delayed.jsonl" DELAYJAX_BENCH_PRESET=size12m
timeout 280 "${bench[@]}" "$T[dreamer-1-exact-closed_loop]" "$T[expected-2-exact-closed_loop]" \
  "$T[expected-4-collapsed-closed_loop]" "$T[expected-4-exact-closed_loop]" 2>&1 | tail -2
DELAYJAX_BENCH_REMAT=1 timeout 200 "${bench[@]}" "$T[expected-4-exact-closed_loop]" \
  "$T[expected-2-exact-closed_loop]" 2>&1 | tail -2
