"""The DAQ card (NI PCIe-6321): analog setpoints to the two motor controllers, the laser trigger line and the
laser's hardware-enable input.

nidaq holds the NI-DAQmx drivers (the optional `ni` extra); sim holds simulated digital lines that record what was
driven on them; config describes which physical channels are wired to what.
"""
