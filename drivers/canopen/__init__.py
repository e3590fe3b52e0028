"""CANopen driver for the two Faulhaber MCBL 3002 S CF motor controllers, and their simulation.

On the instrument CAN carries initialisation, power on/off and a status readback at about 200 Hz; the position
set-values reach the controllers as analog voltages from the DAQ, so CAN is not in the 1 kHz control path.
faulhaber_master is the driver run against real controllers; faulhaber_sim plays one controller on a python-can
virtual bus; sim_bus assembles both for the simulated instrument, stepped in its time; servo_channel and
process_channel couple the simulated controllers to the simulated motors, in process or in the simulated hardware
process.
"""
