"""Many rollouts at once. Imports the base modules, the law, the simulation, the config and
(for tuned files) the deployment layer. Its floors, from the bottom (no import runs up):

0. the evaluator and what every batch run shares:
  ``evaluate``  metrics of P parameter sets × S scenarios, chunked and sharded
  ``knobs``     the knobs a sweep or a tuning problem may vary
  ``limits``    which violation columns a constraint set counts
  ``stats``     rates with exact intervals, means with t-intervals
  ``cube``      points of the unit cube (uniform, Sobol, per-index streams) every search draws
  ``sections``  the file sections sweeps, tuning problems and falsifier runs share
  ``cmaes``     CMA-ES on the unit cube (the cmaes library), a population per batched call
  ``ranking``   constraints first (Deb's rules), then the objective
1. ``results/``    a results folder: its store, the one resumable runner, its report
2. the runs that fill a results folder:
  ``sweep``         sweep files and their run
  ``adversary/``    worlds and people searched for harm, and rare rates estimated
3. what is built on those runs:
  ``search/``       tuning problems, racing, the tuner and its gradient refinement
  ``guide/``        the paper's eight tuning guidelines as measurements
  ``replay``        one stored rollout of any results folder re-simulated from its manifest
"""
