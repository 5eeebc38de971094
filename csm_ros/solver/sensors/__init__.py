"""Sensors computed from the simulation state on its device, outside the step: `depth` (a virtual
depth camera) and `surface` (the particles on their fragment's surface)."""
