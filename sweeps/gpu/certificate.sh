#!/bin/bash
# On one GPU: the certificate against the nominal robot and the physical capsules (--robot true), Exp 3's 4 s static
# worlds, --n 2048 --seed 1 (random and CMA-ES). The must-show rows first (the 0.6 s certified law with the step check,
# then the paper's setting on the true robot); each folder packed as soon as it is written, and no run started that the
# call's 600 s could not finish (a run is cut at the deadline: its folder then holds no summary and is left out).
# Run from the repository root on the GPU machine, carrying .whl (the wheels of docs/speed.md, "Setting up a GPU machine").
source sweeps/gpu/common.sh
C="--set erg.terminal=\"certified\" --set erg.step_check=true"
L="--set erg.n_pred=300"
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
run() {  # name, then falsify arguments: into /tmp/falsify/<name>, packed as $OUT/falsify.tgz
  local name=$1; shift
  step $name 40 falsify python3 -m erg_jax falsify configs/exp3.toml --n ${N:-2048} --seed 1 --set scenario.duration=4.0 \
    "$@" --out /tmp/falsify/$name
}
K='--set pd.kd=[8,8,8,5,1.078,0.8608,0.8276]'  # K_D,5..7 for a 0.3 J torque level on Exp 1's path (damping_for_level)
M="--mismatch realistic --mismatch-seed 7"
# ROWS picks a set. paper-kd: the law with the paper's K_D, run 2026-12-24 on an H200
# (results/studies/falsify-exp3/*-2048-h200). kd03 (default): the certified preset of docs/certified.md
# (0.6 s, the step check, K_D for 0.3 J), then the realistic model error, then 0.2 s with the same K_D;
# run 2026-12-24 on an H100 in three calls (the deadline cut the last two rows, rerun with --resume:
# results/studies/falsify-exp3/*-2048-h100, gpu-2026-12-24-h100-log.txt).
case ${ROWS:-kd03} in
paper-kd)
  run cert-check-h06-nominal $C $L
  run cert-check-h06-true --robot true $C $L
  run paper-true --robot true
  run cert-check-h06-true-radii --robot true $C $L $R
  run cert-check-h06-cmaes-nominal --method cmaes --population 256 $C $L
  run paper-nominal
  run paper-cmaes-nominal --method cmaes --population 256 ;;
kd03)
  run cert-check-h06-kd03-nominal $C $L $K
  run cert-check-h06-kd03-cmaes-nominal --method cmaes --population 256 $C $L $K
  run cert-check-h06-kd03-true --robot true $C $L $K
  run cert-check-h06-kd03-true-radii --robot true $C $L $K $R
  run cert-check-h06-kd03-true-radii-realistic --robot true $M $C $L $K $R
  run paper-true-realistic --robot true $M
  run cert-check-kd03-nominal $C $K
  run cert-check-kd03-cmaes-nominal --method cmaes --population 256 $C $K ;;
*) echo "ROWS=$ROWS: not a row set (allowed: kd03, paper-kd)" | tee -a $OUT/log.txt; exit 2 ;;
esac
