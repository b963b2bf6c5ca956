"""The rollout's 1 kHz plant step in its computational forms (the same values). Imports the
law and the simulation's lower modules.

  ``elementwise``  the plant step and what it judges in element-wise scalar form, and as a Pallas kernel
"""
