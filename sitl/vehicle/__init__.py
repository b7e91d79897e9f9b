"""The simulated quadrotor: truth dynamics, sensor models, and the simulator process that speaks PX4's
simulator MAVLink interface to the autopilot."""
