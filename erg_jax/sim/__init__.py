"""The simulated world the law is judged in. Imports the base modules and the law; its floors,
from the bottom: the modules below, then ``step/``, then the rollout and its metrics.

  ``plant``      the simulated robot: MuJoCo's step in JAX, or MJX
  ``human``      the person's body and its seeded motion sampler
  ``recorded``   motion files
  ``mismatch``   model error (payload, friction, latency, sensing) drawn per scenario
  ``scenarios``  pose references (plate, pick and place) turned into joint targets
  ``step/``      the rollout's 1 kHz plant step, one module per computational form
  ``rollout``    one closed loop: World (traced), RolloutShape (static), Record (or, with a running
                 reduction, its metrics folded into the scan: O(1) per rollout)
  ``metrics``    reductions of a Record (summarize) and the same as running reductions (Running):
                 violations, contacts, performance
"""
