"""The control law, for one arm: the Panda's numbers, the controller's settings and
internal model, the navigation field, the dynamic safety margin and the governor.
Pure functions on frozen pytrees; what is traced (Params, Obstacles) and what is
static (LawStructure) is decided by type. Depends on nothing but the base modules."""
