"""Device drivers: one interface per kind of device (drivers.interfaces) and its implementations.

The simulated instrument (drivers.sim) is the embedded default and implements the same interfaces as hardware.
"""
