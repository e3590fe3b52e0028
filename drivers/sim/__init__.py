"""The simulated instrument: a driver like any other, behind the same ports (engine.ports) as the hardware.

Its parts model the physical world (mechanics, tube and tip, tissue drag and stage motion), the tissue itself
(fluorescence phantoms), and the endomicroscope's optics and camera (physics assembles them); its motor controllers
are simulated Faulhaber controllers on a virtual CAN bus (drivers.sim.canopen) behind the real CANopen master. It
runs in the engine's process (instrument.build_sim_instrument) or as separate hardware in a process of its own
(hardware_process: the parent's handle; hardware_main: what runs in the child; hardware_layout: their shared
memory). Its settings are the [simulation] section (config). Ground truth is reachable only through the explicit
simulation handle that tests and metrics use; the engine never reads it.
"""
