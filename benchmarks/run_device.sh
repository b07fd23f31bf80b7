#!/usr/bin/env bash
# Every accelerator number in benchmarks/results/, in one go. Run from the repository root on a
# GPU machine where delayjax's dependencies import (MuJoCo included). Each finished benchmark is
# appended at once to $OUT/<part>.jsonl (DELAYJAX_BENCH_JSONL, see benchmarks/conftest.py), so a
# part cut short by its time cap keeps what it measured.
#   benchmarks/run_device.sh [all|expected|env|render|train|core|delayed|baselines|lease|fidelity|
#                             physics|multi|loop]
#   (OUT: ./bench-out)
# (all = expected, env, render; train, the DreamerV3 speed benchmark, runs only when named;
#  core = env and train in one call: the MJX env cases compile in the background while the
#  DreamerV3 cases time on the GPU; for a lease that may allow only one call;
#  delayed = the update cost of every delay-aware method and K, size12m pixels, to delayed.jsonl;
#  baselines = the model-free baselines' update cost, proprio and pixels, to baselines.jsonl;
#  lease = issues 7 and 8's grids (presets lease and baselines in runs/lease side by side, 4 cells
#  at a time each; DELAYJAX_LEASE_ARGS adds grid flags, e.g. "--tasks finger_turn_easy";
#  DELAYJAX_LEASE_PRESETS replaces "lease baselines") for
#  DELAYJAX_LEASE_S seconds (default 480): a SIGTERM then lets running cells checkpoint and
#  the same call on the still-warm machine resumes them; then the report (reduced.md and a
#  tarball of its figures and the runs' logs, 3 files))
#  fidelity = issue 23's whole world-model fidelity table (python -m experiments.fidelity --size
#  accelerator: 3 tasks x action delays 2, 4, 8, one process per cell side by side, stopped after
#  DELAYJAX_FIDELITY_S seconds, default 540; results resume in a later call; the report
#  fidelity-accelerator.md, its figures and the result files in fidelity.tgz)
#  physics = issue 25 step 3: mjx.step with impl jax against impl warp (MuJoCo Warp), finger and
#  walker, parity with dm_control and steps/s at 1 to 4096 worlds (benchmarks/physics_impl.py, to
#  physics_impl.jsonl); needs warp-lang==1.18.0 installed (its 149 MB wheel exceeds what a call carries)
#  multi = issue 26's table on a host with several GPUs: size12m pixels updates with n seeds on n
#  GPUs and one agent's batch 16n x 64 over n GPUs, n in 1, 2, 4, 8 (those present)
#  (benchmarks/test_multi_device.py, to multi.jsonl; then python benchmarks/report_multi.py)
#  loop = issue 43 part 1: the whole fused training loop (walker_walk pixels, size12m, 16 envs,
#  train ratio 512) of each method in DELAYJAX_LOOP_CASES (default "oracle dreamer expected",
#  expected at K=2 exact), all compiled side by side into the persistent cache first, then timed
#  and traced one at a time (benchmarks/profile_loop.py, to loop-<method>.json and loop.md); a
#  call cut short keeps the finished methods, and the next call on the warm machine, naming the
#  rest, finds their programs compiled
# Then, here: python benchmarks/report_expected.py $OUT/expected.jsonl, and
# python benchmarks/report_env.py $OUT/env.jsonl; render rates are in render.jsonl's extra_info.
set -u
out=${OUT:-bench-out}
mkdir -p "$out"
part=${1:-all}
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
bench=(python3 -m pytest --benchmark-only -q -rs -p no:cacheprovider)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt" 2>&1
python3 -c "import jax; print(jax.__version__, jax.devices())" >>"$out/gpu.txt" 2>&1
git rev-parse HEAD >>"$out/gpu.txt" 2>/dev/null
cat "$out/gpu.txt"

# Compiling MJX steps dominates a cold env run (about a minute a case): compile every env case in
# parallel processes into JAX's persistent cache first (in the background, while the expected
# latent benchmark times on the GPU), then time them one at a time.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/delayjax-jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=-1
tasks=${DELAYJAX_BENCH_TASKS:-finger_spin,walker_walk}
sizes=${DELAYJAX_BENCH_SIZES:-4096 1024 64 1}
if [[ $part == all || $part == env || $part == core ]]; then
  for n in $sizes; do
    for t in ${tasks//,/ }; do
      DELAYJAX_BENCH_COMPILE_ONLY=1 DELAYJAX_BENCH_NUM_ENVS=$n DELAYJAX_BENCH_TASKS=$t \
        XLA_PYTHON_CLIENT_PREALLOCATE=false timeout 300 "${bench[@]}" \
        benchmarks/test_env_throughput.py -k "mjx" >"${LOGS:-/tmp}/compile_${t}_$n.log" 2>&1 &
    done
  done
fi
if [[ $part == all || $part == expected ]]; then
  DELAYJAX_BENCH_JSONL="$out/expected.jsonl" XLA_PYTHON_CLIENT_PREALLOCATE=false timeout 200 \
    "${bench[@]}" benchmarks/test_expected_latent.py 2>&1 | tail -2
fi
if [[ $part == core ]]; then
  export DELAYJAX_BENCH_JSONL="$out/train.jsonl"
  timeout 200 "${bench[@]}" benchmarks/test_train_step.py -k size12m 2>&1 | tail -3
  timeout 100 "${bench[@]}" benchmarks/test_train_step.py -k size1m 2>&1 | tail -3
  unset DELAYJAX_BENCH_JSONL
fi
if [[ $part == all || $part == env || $part == core ]]; then
  wait
  export DELAYJAX_BENCH_JSONL="$out/env.jsonl"
  timeout 60 "${bench[@]}" benchmarks/test_env_throughput.py -k dm_control 2>&1 | tail -2
  for n in $sizes; do  # largest first: the numbers the goal is about
    DELAYJAX_BENCH_NUM_ENVS=$n timeout 90 "${bench[@]}" benchmarks/test_env_throughput.py \
      -k "mjx_throughput or delayed" 2>&1 | tail -2
  done
  unset DELAYJAX_BENCH_JSONL
fi
if [[ $part == all || $part == render ]]; then
  DELAYJAX_BENCH_JSONL="$out/render.jsonl" DELAYJAX_BENCH_RENDER_BATCH=1024 timeout 200 \
    "${bench[@]}" benchmarks/test_render_throughput.py 2>&1 | tail -2
fi
if [[ $part == train ]]; then
  DELAYJAX_BENCH_JSONL="$out/train.jsonl" timeout 560 "${bench[@]}" benchmarks/test_train_step.py \
    2>&1 | tail -3
fi
if [[ $part == delayed ]]; then
  DELAYJAX_BENCH_JSONL="$out/delayed.jsonl" DELAYJAX_BENCH_PRESET=size12m timeout 560 \
    "${bench[@]}" benchmarks/test_delayed_update.py 2>&1 | tail -3
fi
if [[ $part == baselines ]]; then
  for obs in proprio pixels; do
    DELAYJAX_BENCH_JSONL="$out/baselines.jsonl" DELAYJAX_BENCH_OBS=$obs timeout 200 \
      "${bench[@]}" benchmarks/test_baselines_update.py 2>&1 | tail -2
  done
fi
if [[ $part == lease ]]; then
  # both grids side by side (8 cells at once: compilation is CPU-bound and the card has room),
  # stopped by SIGTERM after DELAYJAX_LEASE_S so that cells checkpoint and the report still fits
  # in one 600 s call (--foreground: timeout signals the grid alone, which passes one SIGTERM to
  # each cell; a second, from timeout's process group, would stop them without saving)
  for preset in ${DELAYJAX_LEASE_PRESETS:-lease baselines}; do
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout --foreground -s TERM -k 45 ${DELAYJAX_LEASE_S:-480} \
      python3 -m experiments.grid --preset $preset --root runs/lease \
      --jobs ${DELAYJAX_LEASE_JOBS:-4} ${DELAYJAX_LEASE_ARGS:-} >"/tmp/grid-$preset.out" 2>&1 &
  done
  wait
  tail -n 14 /tmp/grid-*.out
  mkdir -p /tmp/lease-report
  python3 -m experiments.report runs/lease --out /tmp/lease-report/reduced.md | tail -n 3
  cp /tmp/lease-report/reduced.md "$out/" 2>/dev/null
  tar -C /tmp/lease-report -czf "$out/reduced-figures.tgz" .
  tar -czf "$out/lease-runs.tgz" runs/lease/*.log runs/lease/*/metrics.jsonl \
    runs/lease/*/config.json runs/lease/*/done 2>/dev/null
fi
if [[ $part == fidelity ]]; then
  for task in cartpole_swingup finger_turn_easy walker_walk; do
    for d in 2 4 8; do
      XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.1 \
        timeout -k 20 ${DELAYJAX_FIDELITY_S:-540} python3 -m experiments.fidelity \
        --size accelerator --tasks $task --action-delays $d --root runs/fidelity-accelerator \
        --out /tmp/fidelity-$task-$d.md >"/tmp/fidelity-$task-$d.out" 2>&1 &
    done
  done
  wait
  tail -n 3 /tmp/fidelity-*.out
  python3 -m experiments.fidelity --size accelerator --report-only \
    --root runs/fidelity-accelerator --out "$out/fidelity-accelerator.md" | tail -n 1
  tar -czf "$out/fidelity.tgz" runs/fidelity-accelerator "$out"/fidelity-accelerator 2>/dev/null
fi
if [[ $part == physics ]]; then
  XLA_PYTHON_CLIENT_PREALLOCATE=false timeout 560 python3 benchmarks/physics_impl.py \
    --out "$out/physics_impl.jsonl" 2>&1 | tail -n 20
fi
if [[ $part == multi ]]; then
  DELAYJAX_BENCH_JSONL="$out/multi.jsonl" timeout 560 "${bench[@]}" \
    benchmarks/test_multi_device.py 2>&1 | tail -3
  python3 benchmarks/report_multi.py "$out/multi.jsonl" >"$out/multi-gpu.md" && cat "$out/multi-gpu.md"
fi
if [[ $part == loop ]]; then
  cases=${DELAYJAX_LOOP_CASES:-oracle dreamer expected}
  for m in $cases; do
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout 400 python3 benchmarks/profile_loop.py \
      --method "$m" --compile-only --out /dev/null >"$out/compile-loop-$m.log" 2>&1 &
  done
  wait
  for m in $cases; do
    timeout 400 python3 benchmarks/profile_loop.py --method "$m" ${DELAYJAX_LOOP_ARGS:-} \
      --out "$out/loop-$m.json" 2>&1 | tee "$out/loop-$m.log" | tail -n 2
    python3 benchmarks/report_loop_profile.py "$out"/loop-*.json >"$out/loop.md"
  done
fi
