#!/bin/bash
# On one GPU: the raced tuner, then the people adversary on its choice. Everything under $OUT,
# packed after each step so a killed call still returns what finished.
# Run from the repository root on the GPU machine, carrying .whl (the wheels of docs/speed.md, "Setting up a GPU machine").
# PROBLEM names the tuning problem (default: sweeps/exp6-tune-race-rm-gpu.toml, robot-moving and energy bounded,
# the fail-safe limits free; sweeps/exp6-tune-race-gpu.toml also bounds them at 1 %).
PROBLEM=${PROBLEM:-sweeps/exp6-tune-race-rm-gpu.toml}
source sweeps/gpu/common.sh
export ERG_JAX_MIN_CHUNK=512
python3 -c "import jax; print(jax.__version__, jax.devices())" 2>&1 | tee -a $OUT/log.txt
S=$(date +%s)
# Cumulative over calls: a results folder brought back by an earlier call of the same PROBLEM (unpacked to
# results/tune/race-gpu/, committed or carried) is resumed from its chunks (one per generation and per round's
# adversary); this call's folder is packed every 20 s, so a machine taken back mid-run loses at most the
# generation in progress.
R=""
if [ -f results/tune/race-gpu/manifest.json ]; then cp -r results/tune/race-gpu /tmp/race; R=--resume; fi
( while sleep 20; do [ -d /tmp/race ] && tar czf $OUT/race-partial.tgz.tmp -C /tmp race && mv $OUT/race-partial.tgz.tmp $OUT/race-partial.tgz; done ) &
PACKER=$!
python3 -m erg_jax tune $PROBLEM --out /tmp/race $R 2>&1 | tee -a $OUT/log.txt
kill $PACKER
echo "tune: $(( $(date +%s) - S )) s" | tee -a $OUT/log.txt
[ -d /tmp/race ] && tar czf $OUT/race.tgz -C /tmp race
T=/tmp/race/tuned.toml
if [ -f $T ]; then
  for m in cmaes random; do
    S=$(date +%s)
    timeout 100 python3 -m erg_jax falsify configs/exp6.toml --people --method $m $([ $m = cmaes ] && echo --population 64) --tuned $T --set scenario.duration=8.0 \
      --set human.start=0.0 --event robot_moving_contact --n 512 --mismatch-seed 7 --seed 1 --out /tmp/pf/pf-race-gpu-$m 2>&1 | tail -5 | tee -a $OUT/log.txt
    echo "falsify $m: $(( $(date +%s) - S )) s" | tee -a $OUT/log.txt
    tar czf $OUT/pf.tgz -C /tmp pf
  done
fi
