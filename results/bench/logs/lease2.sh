#!/usr/bin/env bash
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
L=$OUT/lease2.log
nvidia-smi -L >> $L; git rev-parse HEAD >> $L 2>&1
run() { local t=$1; shift; echo "== $(date +%T) $* (timeout $t)" >> $L; timeout $t "$@" >> $L 2>&1; echo "rc=$? $(date +%T)" >> $L; }
RELOAD=1 run 150 python3 .gpu/kdiag.py full 128 65536
RELOAD=0 run 120 python3 .gpu/kdiag.py full 128 65536
run 330 python3 -m erg_jax bench --workload prediction --out $OUT
echo done >> $L
