"""Searching the controller's knobs. Imports the batch layer's floors 0 to 2 (the tuner
validates against the adversary's people).

  ``problem``  tuning problems: the file format and its validation
  ``racing``   a candidate's evidence grown only while it can still win: exact bounds, F-Race elimination
  ``tune``     tuning problems searched (CMA-ES / Sobol; in rounds against the people adversary), validated,
               exported only where the choice ranks ahead of its base
  ``refine``   gradient refinement of a tuning result (Adam through the rollouts)
"""
