"""CANopen driver for the two Faulhaber MCBL 3002 S CF motor controllers: the real CANopen master.

On the instrument CAN carries initialisation, power on/off and a status readback at about 200 Hz; the position
set-values reach the controllers as analog voltages from the DAQ, so CAN is not in the 1 kHz control path.
faulhaber_master is the driver run against real controllers (and, unchanged, against the simulated ones of
drivers.sim.canopen); config is the [can] section it is configured by; object_dictionary reads the controllers' EDS
(eds/MCBL3002S_CF.eds, or the vendor's named by [can] eds_file).
"""
