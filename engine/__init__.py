"""endoscan engine: hardware-independent logic of the instrument (models, imaging, mosaic, control, safety).

Nothing here imports a driver implementation, the server or the web UI.
"""
