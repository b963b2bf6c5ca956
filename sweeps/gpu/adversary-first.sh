#!/bin/bash
# Beside confirm.sh: the 512-rollout people adversary for the first-contact harm on the paper's setting
# (CMA-ES: is the condition "no harm found" one that the paper's own setting meets?), then random sampling against
# the candidate of confirm.sh (rollouts to the first harm, CMA-ES against random). Same world as confirm.sh.
source sweeps/gpu/common.sh
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
E="--set scenario.duration=8.0 --set human.start=0.0"
G1C3="--set erg.kappa_s=192.88333843814695 --set erg.kappa_c=312.3270393961533 --set erg.zeta_s=0.3617493537945128
      --set erg.zeta_c=0.3418482942919839 --set erg.kappa_q=199.81786638878862 --set erg.kappa_qd=37.77782075209194"
pf() {  # name, method, then the setting's arguments
  local name=$1 m=$2; shift 2
  step pf-$name-$m 60 confirm python3 -m erg_jax falsify configs/exp6.toml --people --method $m \
    $([ $m = cmaes ] && echo --population 64) --event robot_moving_first_contact "$@" $E $R --n 512 --mismatch-seed 7 \
    --seed 1 --out /tmp/confirm/pf-$name-first-$m-512
}
pf paper cmaes
pf g1c3 random $G1C3
