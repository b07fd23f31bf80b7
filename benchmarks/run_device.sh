#!/usr/bin/env bash
# Every accelerator number in benchmarks/results/, in one go. Run from the repository root on a
# GPU machine where delayjax's dependencies import (MuJoCo included); JSON lands in $OUT
# (default ./bench-out). Parts: expected (issue 3), env (issue 4), render (issue 4), or all.
#   benchmarks/run_device.sh [all|expected|env|render]
# Then, here: python benchmarks/report_expected.py $OUT/expected_*.json, and likewise
# report_env.py $OUT/env.json; render throughput is in the JSON's extra_info.
set -u
out=${OUT:-bench-out}
mkdir -p "$out"
part=${1:-all}
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
bench=(python3 -m pytest --benchmark-only -q -rs -p no:cacheprovider)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >>"$out/gpu.txt" 2>&1
cat "$out/gpu.txt"

if [[ $part == all || $part == expected ]]; then
  for model in collapsed exact paper; do
    timeout 170 "${bench[@]}" benchmarks/test_expected_latent.py -k "$model" \
      --benchmark-json "$out/expected_$model.json" 2>&1 | tail -4
  done
fi
if [[ $part == all || $part == render ]]; then
  DELAYJAX_BENCH_RENDER_BATCH=1024 timeout 200 "${bench[@]}" benchmarks/test_render_throughput.py \
    --benchmark-json "$out/render.json" 2>&1 | tail -4
fi
if [[ $part == all || $part == env ]]; then
  timeout 420 "${bench[@]}" benchmarks/test_env_throughput.py \
    --benchmark-json "$out/env.json" 2>&1 | tail -6
fi
