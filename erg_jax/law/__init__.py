"""The control law for one arm: pure functions on frozen pytrees. What is traced (``Params``,
``Obstacles``) and what is static (``LawStructure``) is decided by type. Imports the base
modules only; its floors, from the bottom: the modules below, then ``predict/``, then the DSM
and the governor that use it.

  ``robot``        the Panda's published numbers and its MuJoCo model
  ``settings``     every knob of the controller as one table; ControllerSettings → Params
  ``params``       the traced Params and Obstacles, the static LawStructure
  ``dynamics``     the controller's internal model: kinematics, Jacobians, M, C q̇, g
  ``geometry``     closest points, signed distances, quaternions
  ``navigation``   the navigation field ρ (attraction and repulsion)
  ``certificate``  the certified terminal set Γ(q_v): levels of V inside the constraints
  ``tracking``     obstacle velocity from sensed positions
  ``ik``           flange-pose inverse kinematics
  ``jitted``       the law's pure helpers, each jitted so that a trace reuses its jaxpr
  ``predict/``     the DSM's forward prediction, one module per computational form
  ``dsm``          the dynamic safety margin Δ from a prediction
  ``governor``     PD+g and the discrete q_v update
"""
