"""Offline tools around flights: benches, log review and summary figures, mission generation."""
