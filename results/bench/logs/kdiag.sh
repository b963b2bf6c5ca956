#!/usr/bin/env bash
# one lease: the kernel's compile, phase by phase
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
L=$OUT/kdiag.log
nvidia-smi -L >> $L; python3 -c "import jax; print(jax.__version__, jax.devices())" >> $L 2>&1
run() { local t=$1; shift; echo "== $(date +%T) $* (timeout $t)" >> $L; timeout $t "$@" >> $L 2>&1; echo "rc=$? $(date +%T)" >> $L; }
run 100 python3 .gpu/kdiag.py step 128
rm -rf /tmp/dump; mkdir -p /tmp/dump
XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_gpu_dump_llvmir" run 170 python3 .gpu/kdiag.py full 128
ls -la /tmp/dump | awk '{print $5, $9}' | sort -n | tail -25 >> $L
ptx=$(ls -S /tmp/dump/*.ptx 2>/dev/null | head -1)
if [ -n "$ptx" ]; then
  echo "ptx $ptx $(wc -l < $ptx) lines" >> $L; grep -c "ld.local\|st.local" $ptx >> $L
  grep -m3 "\.reg \.\|\.local" $ptx >> $L
  run 120 ptxas -arch=sm_90a -O3 -v $ptx -o /tmp/k.cubin
  run 60 ptxas -arch=sm_90a -O0 $ptx -o /tmp/k0.cubin
fi
ll=$(ls -S /tmp/dump/*.ll 2>/dev/null | head -1); [ -n "$ll" ] && echo "ll $ll $(wc -l < $ll) lines" >> $L
run 100 python3 .gpu/kdiag.py full 32
echo done >> $L
