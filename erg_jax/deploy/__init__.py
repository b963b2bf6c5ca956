"""What runs next to a robot. Imports the base modules and the control law only (not the
config or the simulator), so a robot integration carries no simulation code.

  ``export``             tuned.toml: write and load a chosen setting
  ``mujoco_prediction``  the controller's prediction as a MuJoCo C rollout (its fast path on a CPU)
  ``controller``         the single-instance controller (torque at 1 kHz, update at 100 Hz)
  ``scheduling``         the loop's OS facts: SCHED_FIFO priority, JAX's CPU dispatch, context switches
  ``timing``             a run's timing statistics: percentiles, histograms, overruns the ERG caused
  ``erg_process``        the ERG in a child process, handed over through shared memory (a sequence lock)
  ``realtime``           the 1 kHz torque loop with the 100 Hz ERG beside it (thread, process, inline, deterministic)
  ``drive``              ``erg-jax drive``: a plant in wall-clock time through that loop, and its timing log
  ``franka``             a Panda through pylibfranka (and a simulated one), the ERG beside the torque loop
"""
