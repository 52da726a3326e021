"""Physics: airframes, rigid-body dynamics, motors, battery, the PX4-style controller,
disturbances, sensors, collisions and geodetic frames. Knows nothing of tasks."""
