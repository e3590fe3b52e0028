"""Laser drivers: the CO2 laser fired through a DAQ trigger line and gated by its hardware enable input."""
