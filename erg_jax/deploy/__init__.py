"""What runs next to a robot: tuned files, the single-instance controller and a
real-time loop. Depends on the control law only (not on the config or the simulator)."""
