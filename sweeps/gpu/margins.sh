#!/bin/bash
# On one GPU: what margin restores zero under the realistic model error. The best certified
# combination (0.6 s, the step check, K_D for 0.3 J) on the true robot with the realistic preset crossed 2 of
# 2,048 of Exp 3's 4 s worlds (docs/certified.md, "Model error": a wall by 1.4 mm, a joint speed by 0.14 %). The
# judge keeps the Panda's published limits and the physical capsules; the controller is given margins inside
# them: its capsules 5 mm thicker than the physical ones and its joint-speed limits at 98 % of the Panda's.
# ROWS: margins (random), margins-cmaes (CMA-ES, 256 a generation), physical (the same combination without the
# margins, told the physical capsules); default "margins margins-cmaes". SEED (worlds, default 1) and MSEED
# (model-error draws, default 7); other seeds name their folders ...-realistic<MSEED>-seed<SEED>:
#   SEED=2 MSEED=8 ROWS="margins physical" bash sweeps/gpu/margins.sh   (worlds and draws the first run never saw)
# Run from the repository root on the GPU machine, carrying .whl.
source sweeps/gpu/common.sh
SEED=${SEED:-1}; MSEED=${MSEED:-7}
TAG=realistic; [ "$SEED/$MSEED" = "1/7" ] || TAG=realistic$MSEED-seed$SEED
C="--set erg.terminal=\"certified\" --set erg.step_check=true --set erg.n_pred=300"
K='--set pd.kd=[8,8,8,5,1.078,0.8608,0.8276]'
M="--mismatch realistic --mismatch-seed $MSEED"
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
G='--set erg.link_radii=[0.140,0.115,0.115,0.091,0.091,0.090,0.117]
   --set erg.qd_max=[2.1315,2.1315,2.1315,2.1315,2.5578,2.5578,2.5578]'
run() {  # name, then falsify arguments: into /tmp/falsify/<name>, packed as $OUT/falsify.tgz
  local name=$1; shift
  step $name 40 falsify python3 -m erg_jax falsify configs/exp3.toml --n 2048 --seed $SEED --set scenario.duration=4.0 \
    "$@" --out /tmp/falsify/$name
}
for row in ${ROWS:-margins margins-cmaes}; do
  case $row in
    margins) run cert-check-h06-kd03-true-radii5mm-qd98-$TAG --robot true $M $C $K $G ;;
    margins-cmaes) run cert-check-h06-kd03-true-radii5mm-qd98-$TAG-cmaes --robot true $M --method cmaes --population 256 $C $K $G ;;
    physical) run cert-check-h06-kd03-true-radii-$TAG --robot true $M $C $K $R ;;
    *) echo "margins.sh: ROWS: unknown row $row (margins, margins-cmaes, physical)"; exit 2 ;;
  esac
done
