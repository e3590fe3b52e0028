"""The DAQ card (NI PCIe-6321): analog setpoints to the two motor controllers, the laser trigger line and the
laser's hardware-enable input.

nidaq holds the NI-DAQmx drivers (the optional `ni` extra) and nidaq_laser the laser's hardware-timed trigger and
watchdog on the card; config describes which physical channels are wired to what. The simulated DAQ is part of the
simulated hardware's process (drivers.sim: its analog outputs and its laser trigger, drivers.sim.laser_hardware).
"""
