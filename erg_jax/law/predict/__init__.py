"""The DSM's forward prediction of the closed loop, in its computational forms (the same
values; speed differs by device and batch). Imports the law's lower modules only.

  ``elementwise``  the closed-loop step and its margins in element-wise scalar form (one arm per lane)
  ``kernel``       the prediction scan as one Pallas kernel (a block of arms per program)
"""
