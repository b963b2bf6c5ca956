#!/usr/bin/env bash
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
L=$OUT/lease4.log
nvidia-smi -L >> $L
run() { local t=$1; shift; echo "== $(date +%T) $* (timeout $t)" >> $L; timeout $t "$@" >> $L 2>&1; echo "rc=$? $(date +%T)" >> $L; }
run 240 python3 -m erg_jax bench --workload sweep --forms kernel/kernel,array --batch 65536 --duration 1 --out $OUT
echo "== $(date +%T) sweep 262k kernel/kernel" >> $L
t0=$(date +%s.%N)
timeout 200 python3 -m erg_jax sweep .gpu/gpu-262k-kernel.toml --out /tmp/s262 >> $L 2>&1; rc=$?
t1=$(date +%s.%N)
echo "sweep262k rc=$rc wall_s=$(python3 -c "print($t1-$t0)")" >> $L
cp /tmp/s262/manifest.json $OUT/s262-manifest.json 2>/dev/null; cp /tmp/s262/summary.json $OUT/s262-summary.json 2>/dev/null
ls -la /tmp/s262 >> $L 2>&1
run 110 python3 -m erg_jax bench --workload prediction --batch 1024 --out $OUT/pred
echo done >> $L
