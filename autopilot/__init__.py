"""quadpilot autopilot: the flight-stack process (links, navigator, NMPC, mixer, logger)."""

__version__ = "0.1.0"
