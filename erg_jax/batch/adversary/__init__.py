"""The adversary: static worlds, people and model error as points of a unit cube, searched
for a harm, and how often a setting harms someone, estimated. Imports the batch layer's
floors 0 and 1.

  ``worlds``      static worlds as points of the unit cube: layout, ranges, admissible generator
  ``people``      people and model error as points of one unit cube, and the harms' scores there
  ``searchers``   the searches of the cube for a harm (random, CMA-ES with restarts, cross-entropy)
  ``compare``     adversaries compared by rollouts to the first harm; paired validations; importance vs plain
  ``falsify``     worlds, or people and model error, searched (random, CMA-ES, cross-entropy) for a harm
  ``importance``  rare rates on the cube: adaptive importance sampling by the cross-entropy method
  ``estimate``    ``erg-jax estimate``: how often a setting harms someone, with its interval
"""
