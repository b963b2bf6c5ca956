"""``erg-jax guide``: the paper's eight tuning guidelines as measurements, in order. Imports the
batch layer's floors 0 to 2 and the deployment layer's tuned files.

  ``budget``     how much the guide measures: candidates, people, draws and worlds per ``--budget``
  ``measure``    the steps' shared measurements: q_v's chattering, PD step responses, flange stiffness, update time
  ``context``    the guide's scenarios per role and the knobs fixed so far; candidates evaluated there
  ``steps``      the eight guidelines as steps: candidates, measurement, selection rule
  ``validate``   the guide's choice against the config's, on unseen people and model error
  ``page``       the guide's figures and its self-contained guide.html
  ``procedure``  the steps in order, resumable, then validation and outputs
"""
