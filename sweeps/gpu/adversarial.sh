#!/bin/bash
# The final claim of the rounds-tuned Exp 6 setting, measured where nothing was tuned, on one GPU, in order of value:
# (a) the tuned setting and the paper's on N fresh people (--seed 7301: no search, race, round or validation drew
#     them; the CPU measured their first 256), paired, on the MJX plant: the first-contact rate (the safety
#     case's count) and the every-onset rate beside it, each with its exact one-sided upper 95 % bound; the paired
#     table at the end;
# (b) a fresh people adversary (the tuner's, erg_jax.batch.adversary.searchers.PEOPLE, another seed) of BUDGET
#     rollouts against each setting, for the first contact, on the JAX plant (the first onset is decided before
#     any contact force acts: the same on both plants, and the JAX plant's small generations run fast);
# (c) importance sampling (the cross-entropy method, every stage pooled) against plain Monte Carlo of NMC people
#     for the tuned setting's first-contact rate (JAX plant), their relative errors side by side.
# Exp 6, 8 s, the true robot, the controller told the physical link radii, the realistic model error (seed 7).
# Each step packs $OUT/adversarial.tgz (every folder without its chunks) as it ends; a step the deadline cannot
# hold is skipped and said so in $OUT/log.txt. Run from the repository root on the GPU machine, carrying .whl (the
# wheels docs/speed.md lists): bash sweeps/gpu/adversarial.sh. On a CPU, a tiny check of every command:
#   SMALL=1 bash sweeps/gpu/adversarial.sh   (OUT=/tmp/adv-out, no wheels installed)
TUNED=${TUNED:-results/studies/exp6-tune-rounds/tuned.toml}
N=${N:-2048}; NMC=${NMC:-16384}; NCE=${NCE:-2048}; STAGES=${STAGES:-3}; BUDGET=${BUDGET:-512}; SEED=${SEED:-7301}
PLANT=${PLANT:-mjx}; CHUNK=${CHUNK:-1024}; CHUNK_MC=${CHUNK_MC:-4096}; DUR=${DUR:-8.0}
if [ -n "$SMALL" ]; then  # every command at a size this CPU runs in minutes (the MJX plant too, for 2 people)
  N=2; NMC=24; NCE=20; STAGES=1; BUDGET=13; DUR=0.3; CHUNK=2; CHUNK_MC=8
  OUT=${OUT:-/tmp/adv-out}; mkdir -p $OUT; export PYTHONPATH=$PWD PYTHONUNBUFFERED=1; set -f
  START=$(date +%s); DEADLINE=$(( START + ${BUDGET_S:-3000} )); echo "cpu check" | tee $OUT/log.txt
  step() {  # as common.sh's
    local name=$1 need=$2 pack=$3; shift 3; local s=$(date +%s)
    timeout $(( DEADLINE - s )) "$@" 2>&1 | grep -v "chunk " | tail -9 | tee -a $OUT/log.txt
    echo "$name: $(( $(date +%s) - s )) s" | tee -a $OUT/log.txt
    tar czf $OUT/$pack.tgz --exclude=chunks -C /tmp $pack
  }
else
  BUDGET_S=${BUDGET_S:-470}
  source sweeps/gpu/common.sh
fi
[ -f "$TUNED" ] || { echo "no tuned setting at $TUNED" | tee -a $OUT/log.txt; exit 1; }
R='--set erg.link_radii=[0.135,0.110,0.110,0.086,0.086,0.085,0.112]'
E="--set scenario.duration=$DUR --set human.start=0.0"
W="--mismatch-seed 7"
rm -rf /tmp/adversarial
mc() {  # name, then the setting's arguments: (a), MJX plant, both counts from the same rollouts
  local name=$1; shift
  step a-$name 100 adversarial python3 -m erg_jax estimate configs/exp6.toml "$@" $E $R --set plant.backend=$PLANT \
    --event robot_moving_first_contact --method mc --n $N --seed $SEED $W --chunk $CHUNK \
    --out /tmp/adversarial/$name-$PLANT-$N-seed$SEED
}
mc tuned --tuned $TUNED
mc paper
step a-paired 5 adversarial python3 -c "from erg_jax.batch.adversary import compare; print(compare.paired_lines(
  '/tmp/adversarial/tuned-$PLANT-$N-seed$SEED', '/tmp/adversarial/paper-$PLANT-$N-seed$SEED'))"
pf() {  # name, then the setting's arguments: (b), the tuner's people adversary with a fresh seed, JAX plant
  local name=$1; shift
  step b-$name 60 adversarial python3 -m erg_jax falsify configs/exp6.toml --people --method cmaes "$@" $E $R \
    --set plant.backend=jax --event robot_moving_first_contact --n $BUDGET $W --seed 2 \
    --out /tmp/adversarial/pf-$name-first-cmaes-$BUDGET-seed2
}
pf tuned --tuned $TUNED
pf paper
# (c): plain Monte Carlo of NMC people, then the cross-entropy method's stages of NCE (pooled), JAX plant
step c-mc 60 adversarial python3 -m erg_jax estimate configs/exp6.toml --tuned $TUNED $E $R --set plant.backend=jax \
  --event robot_moving_first_contact --method mc --n $NMC --seed 11 $W --chunk $CHUNK_MC \
  --out /tmp/adversarial/is-tuned-mc-$NMC
step c-ce 60 adversarial python3 -m erg_jax estimate configs/exp6.toml --tuned $TUNED $E $R --set plant.backend=jax \
  --event robot_moving_first_contact --method ce --n $NCE --stages $STAGES --seed 12 $W --chunk $CHUNK_MC \
  --out /tmp/adversarial/is-tuned-ce-$NCE-x$STAGES
step c-ratio 5 adversarial python3 -c "from erg_jax.batch.adversary import compare; print(compare.is_vs_mc_lines(
  '/tmp/adversarial/is-tuned-mc-$NMC', '/tmp/adversarial/is-tuned-ce-$NCE-x$STAGES'))"
