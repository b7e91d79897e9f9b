"""quadpilot simulated world: vehicle physics, sensors, the SITL launcher and ground-station scripts."""
