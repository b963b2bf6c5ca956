"""What runs next to a robot: tuned files, the single-instance controller, and the real-time
loop split by stage (scheduling, timing, erg_process, realtime, drive, franka). Depends on the
control law only (not on the config or the simulator)."""
