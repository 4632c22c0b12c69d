"""Simulation side of asmcgen: hand-written reference controllers, plant, sensors, metrics."""
