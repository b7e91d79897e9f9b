"""quadpilot's world around the autopilot: the simulated vehicle, the ground station, the tools, and
the `quadpilot` command with the launcher that runs them together."""
