"""Many rollouts at once: the batch evaluator, sweeps and their results store,
statistics and reports, and the tuner."""
