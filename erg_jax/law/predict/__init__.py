"""The DSM's forward prediction of the closed loop, one module per computational form (the same
values; speed differs by device and batch), chosen by one static value,
:attr:`~erg_jax.law.params.LawStructure.prediction_form` (:data:`~erg_jax.law.params.PREDICTION_FORMS`),
and dispatched once, by :func:`predict`. Every form has :func:`predict`'s signature and returns.
Imports the law's lower modules only.

  ``array``        small matrix operations, each sample's margins in the scan (a batch's default)
  ``window``       the array form's scan, the margins of all samples after it (one arm's default)
  ``elementwise``  every quantity a scalar, one arm per lane, margins in the scan
  ``kernel``       the element-wise scan as one Pallas kernel (a block of arms per program)
  ``margins``      what every form reads of its samples: constraint margins, last sample, terminal energy
  ``scalar``       the element-wise forms' algebra; min and max whose derivatives survive jit
"""

from __future__ import annotations

from erg_jax.law.params import LawStructure, Obstacles, Params
from erg_jax.law.predict import array, elementwise, kernel, window

__all__ = ["predict", "FORMS"]

#: form → its module's ``predict``: the forms of :data:`~erg_jax.law.params.PREDICTION_FORMS`, in that order
FORMS = {"array": array.predict, "window": window.predict, "elementwise": elementwise.predict,
         "kernel": kernel.predict}


def predict(params: Params, structure: LawStructure, q, qd, q_v, obstacles: Obstacles, velocities=None):
    """Run the prediction of one arm in ``structure.prediction_form``; return (the running
    minimum of the constraint margins (7,) over samples k = 0..n_pred, V at t + T, the last
    (q̂, q̂̇)).

    q, qd, q_v: (7,) the state and the applied reference. ``velocities`` (an :class:`Obstacles`
    of rates, zeros for radii and walls) is used when ``structure.obstacle_motion == "velocity"``:
    each predicted sample then meets the obstacles where their tracked velocity takes them.
    Otherwise obstacles are held still over the horizon (the paper).
    """
    if structure.obstacle_motion != "velocity":
        velocities = None
    return FORMS[structure.prediction_form](params, structure, q, qd, q_v, obstacles, velocities)
