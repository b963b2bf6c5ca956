"""``erg-jax bench``: measurements written to results/bench/. Imports the application's
lower modules and every layer below.

  ``harness``     timing, peak memory, a result's header and its file in results/bench/
  ``workloads``   the benchmarks' data: Exp 6's config, start pose and person, the sweep workload, the layouts
  ``erg``         ``--workload erg``: the ERG update and Exp 1 rollouts, single and vmapped
  ``sweep``       ``--workload sweep``: the evaluator's throughput against a loop of single rollouts
  ``controller``  ``--workload controller`` and ``certification``: the single-instance controller
  ``layout``      ``--workload layout``: the compiled layouts side by side
  ``prediction``  ``--workload prediction``: the DSM's prediction alone, in each form
  ``compile``     ``--workload compile``: a first call's trace, lowering and compile, side by side
  ``peers``       ``--workload peers``: the internal model's dynamics beside mjx.forward and frax
  ``hlo``         XLA's optimized HLO read as a table of its loops (kernels per iteration)
  ``profile``     where the evaluator's time goes on a GPU (kernels, flops, bytes)
"""
