"""Device drivers: one interface per kind of device (engine.ports) and its implementations.

The simulated instrument (drivers.sim) is the embedded default and implements the same interfaces as hardware.
"""
