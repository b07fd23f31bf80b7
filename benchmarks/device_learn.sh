#!/usr/bin/env bash
# Cells of `python -m experiments.learn_cpu` on a lent accelerator (issue 40): runs
#   python -m experiments.learn_cpu --machine card --parts "$PARTS" --jobs "$JOBS"
# for at most LIMIT_S seconds (SIGTERM then: running cells checkpoint, and the same call on the
# still-warm machine resumes them), copying the cells' small files (metrics, configs, logs,
# done markers; no checkpoints) to $OUT/learn-runs.tgz every minute, so a call cut short still
# returns what finished. Run from the repository root with delayjax importable.
#   OUT=... PARTS="pilot" JOBS=10 LIMIT_S=480 benchmarks/device_learn.sh
set -u
out=${OUT:-learn-out}
mkdir -p "$out"
out=$(cd "$out" && pwd)
root=${ROOT:-runs/learn_card}
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/delayjax-jax-cache}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
git rev-parse HEAD >>"$out/gpu.txt" 2>/dev/null
pack() {
  (cd "$root" 2>/dev/null && find . \( -name metrics.jsonl -o -name config.json -o -name done \
    -o -name '*.log' -o -name 'random*.json' -o -name '*.jsonl' \) -not -path '*/checkpoints/*' \
    -print0 | tar --null -czf "$out/learn-runs.tgz.tmp" -T - 2>/dev/null) &&
    mv "$out/learn-runs.tgz.tmp" "$out/learn-runs.tgz"
}
(while sleep 60; do pack; done) &
copier=$!
# --foreground: timeout signals learn_cpu alone, which passes one SIGTERM to each cell (a second,
# from timeout's process group, would stop the cells without saving)
timeout --foreground -s TERM -k 60 "${LIMIT_S:-480}" python3 -m experiments.learn_cpu --machine card \
  --root "$root" --parts ${PARTS:-pilot} --jobs "${JOBS:-10}" --no-report >"$out/learn.out" 2>&1
echo "learn_cpu exit $?" >>"$out/learn.out"
kill $copier 2>/dev/null
pack
tail -n 30 "$out/learn.out"
nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv >>"$out/gpu.txt" 2>&1
