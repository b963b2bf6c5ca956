#!/bin/bash
# The front's question on one GPU: the front of tracking against the robot-moving contact rate, validated on
# 2,048 people no search saw (plain Monte Carlo, --seed 5001: the first 1,024 are the CPU's points of
# docs/evidence.md, "The front", so the rows extend that table), then the people adversary against the
# paper's setting. Exp 6, 8 s, the true robot, the controller told the physical radii, the realistic model error
# (seed 7). Each folder packed as soon as it is written; no run started that the call's deadline could not finish.
# Run from the repository root on the GPU machine, carrying .whl (the wheels of docs/speed.md, "Setting up a GPU machine").
source sweeps/gpu/common.sh
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
E="--set scenario.duration=8.0 --set human.start=0.0"
# the CPU race's best tracker on its 300 people (results/studies/exp6-tune-race, generation 1, candidate 3)
G1C3="--set erg.kappa_s=192.88333843814695 --set erg.kappa_c=312.3270393961533 --set erg.zeta_s=0.3617493537945128
      --set erg.zeta_c=0.3418482942919839 --set erg.kappa_q=199.81786638878862 --set erg.kappa_qd=37.77782075209194"
# the GPU race's best tracker on its 1,000 people (results/studies/exp6-tune-race-gpu, generation 0, candidate 3)
GPU3="--set erg.kappa_s=441.049304031465 --set erg.kappa_c=430.3887769636318 --set erg.zeta_s=0.3709504886944036
      --set erg.zeta_c=0.37732729370684986 --set erg.kappa_q=45.866234211561206 --set erg.kappa_qd=17.45645566632943"
TRUE="--tuned results/studies/exp6-tune-true/tuned.toml"
mc() {  # name, then the setting's arguments
  local name=$1; shift
  step mc-$name 60 evidence python3 -m erg_jax estimate configs/exp6.toml "$@" $E $R --event robot_moving_contact --method mc \
    --n ${N:-2048} --seed 5001 --mismatch-seed 7 --chunk 1024 --out /tmp/evidence/$name-${N:-2048}
}
mc paper-phys
mc race-g1c3 $G1C3
mc race-gpu-g0c3 $GPU3
mc tune-true $TRUE
step pf-paper-cmaes 60 evidence python3 -m erg_jax falsify configs/exp6.toml --people --method cmaes --population 64 \
  $E $R --event robot_moving_contact --n 512 --mismatch-seed 7 --seed 1 --out /tmp/evidence/pf-paper-phys-cmaes-512
