#!/usr/bin/env bash
# probe: 4 concurrent training processes on one GPU, 420 s each
set -u
out=${OUT:-probe-out}; mkdir -p $out/probe runs/probe
export XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv > $out/gpu.txt; git rev-parse HEAD >> $out/gpu.txt
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 5 > $out/smi.csv &
smi=$!
pids=()
for spec in "expected size12m finger_turn_easy" "dreamer size12m finger_turn_easy" "expected size1m finger_turn_easy" "expected size12m walker_walk"; do
  set -- $spec; n=$1-$2-$3
  timeout -s TERM -k 30 ${PROBE_S:-420} python3 -m experiments.train --task $3 --method $1 -K 2 \
    --action-delay uniform:4 --seeds 3 --frames 100000 --train-ratio 64 --preset $2 \
    --report-every 2000 --eval-every 0 --no-checkpoint-replay --checkpoint-every 1000 \
    --logdir runs/probe/$n --progress off > $out/probe/$n.log 2>&1 &
  pids+=($!)
done
wait "${pids[@]}"
sleep 1; kill $smi
for d in runs/probe/*; do cp $d/metrics.jsonl $out/probe/$(basename $d).jsonl 2>/dev/null; done
free -g > $out/free.txt; nproc >> $out/free.txt
