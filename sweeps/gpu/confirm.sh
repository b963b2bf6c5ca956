#!/bin/bash
# The front's question on one GPU, as a confirmation: the one candidate named before this call (the CPU race's
# generation 1 candidate 3, the best tracker of the MJX front whose first-contact bound missed 0.5 % by 0.01 point on
# the 2,048 people of --seed 5001) measured on 4,096 fresh people (--seed 9001, which no search and no earlier
# validation saw), the paper's setting on the same people (paired), then the 512-rollout people adversary (CMA-ES)
# against the candidate for the first-contact harm. The count is whatever these people give: n is fixed here,
# before any of them is drawn, so the bound is honest. Exp 6, 8 s, the true robot on the MJX plant, the controller
# told the physical radii, the realistic model error (seed 7).
# Run from the repository root on the GPU machine, carrying .whl (the wheels of docs/speed.md, "Setting up a GPU machine").
source sweeps/gpu/common.sh
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
E="--set scenario.duration=8.0 --set human.start=0.0"
G1C3="--set erg.kappa_s=192.88333843814695 --set erg.kappa_c=312.3270393961533 --set erg.zeta_s=0.3617493537945128
      --set erg.zeta_c=0.3418482942919839 --set erg.kappa_q=199.81786638878862 --set erg.kappa_qd=37.77782075209194"
mc() {  # name, then the setting's arguments
  local name=$1; shift
  step mc-$name 140 confirm python3 -m erg_jax estimate configs/exp6.toml "$@" $E $R --event robot_moving_first_contact \
    --method mc --n 4096 --seed 9001 --mismatch-seed 7 --chunk 1024 --out /tmp/confirm/$name-4096
}
mc race-g1c3 $G1C3
mc paper-phys
step pf-g1c3-first 60 confirm python3 -m erg_jax falsify configs/exp6.toml --people --method cmaes --population 64 \
  --event robot_moving_first_contact $G1C3 $E $R --n 512 --mismatch-seed 7 --seed 1 --out /tmp/confirm/pf-g1c3-first-cmaes-512
