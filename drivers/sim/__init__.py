"""The simulated instrument: a driver like any other, behind the same device interfaces as the hardware.

Its parts model the physical world (mechanics, tube and tip, tissue drag and stage motion), the tissue itself
(fluorescence phantoms), and the endomicroscope's optics and camera. Ground truth is reachable only through the
explicit simulation handle that tests and metrics use; the engine never reads it.
"""
