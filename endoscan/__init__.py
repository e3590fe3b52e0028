"""endoscan: console software for a robotic endomicroscopy scanner.

This package is the composition root: the command line, and the wiring of configured drivers to the engine.
"""
