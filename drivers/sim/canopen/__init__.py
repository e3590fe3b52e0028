"""The simulated motor controllers and their bus: two simulated Faulhaber MCBL 3002 S CF on a python-can virtual bus.

faulhaber_sim plays one controller; sim_bus puts two of them and the real master (drivers.canopen.faulhaber_master)
on one virtual bus, stepped in the simulated instrument's time; motor_channel is what each controller needs of its
motor, which the simulator provides (drivers.sim.servo_channel in process, drivers.sim.process_channel for the
simulated hardware process).
"""
