"""The application. Imports every layer below it; its floors, from the bottom: the modules
below, then ``bench/``, then ``cli/``.

  ``runs``     ``erg-jax run``: one rollout's results folder, time series and plot
  ``page``     the self-contained HTML report of a results folder
  ``viz``      rerun recordings of the worst rollouts
  ``studies``  seeded comparisons (``erg-jax study``)
  ``bench/``   the benchmarks: their harness and one module per workload
  ``cli/``     the ``erg-jax`` command: one module per command
"""
