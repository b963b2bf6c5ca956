#!/bin/bash
# The evaluator at scale on one GPU (docs/speed.md), in order of value, each figure saved under $OUT as it exists:
# (1) the 262,144-rollout sweep of 10 s rollouts end to end with both Pallas kernels, timed from the command's start
#     (its manifest's phase_seconds split the time into setup, chunks and results; no compilation cache);
# (2) the MJX plant (the true robot's contacts) on the people workload at 4,096 and 16,384 rollouts of 1 s;
# (3) both kernels at 262,144 rollouts of 10 s, and (4) the array form at 65,536 of 10 s, as benchmark rows.
# Run from the repository root on the GPU machine, carrying .whl (the wheels docs/speed.md lists):
#   bash sweeps/gpu/scale.sh
source sweeps/gpu/common.sh
mkdir -p /tmp/scale
step sweep262k 150 scale bash -c 'python3 -m erg_jax --no-cache sweep sweeps/gpu-262k-kernels.toml \
  --out /tmp/sweep262k --force; cp /tmp/sweep262k/manifest.json '"$OUT"'/sweep262k-manifest.json'
step mjx 120 scale python3 -m erg_jax bench --workload sweep --backends mjx --forms array --batch 4096,16384 \
  --duration 1 --out /tmp/scale/mjx
step kernels-262k-10s 180 scale python3 -m erg_jax bench --workload sweep --forms kernel/kernel --batch 262144 \
  --duration 10 --out /tmp/scale/kernels
step array-65k-10s 300 scale python3 -m erg_jax bench --workload sweep --forms array --batch 65536 --duration 10 \
  --out /tmp/scale/array
