"""endoscan engine: hardware-independent logic of the instrument (models, imaging, mosaic, control, safety).

Nothing here imports a driver implementation, the server or the web UI.

Typing: every definition is annotated, and no signature uses `Any`. JSON crosses the engine's boundaries as
engine.json_types.JsonValue (event details, wire documents, configuration data). Three kinds of vendor type carry
numpy's or pydantic's own `Any` and are used as they are: np.ndarray (numpy's shape and dtype parameters are not
spelt out; each docstring gives the shape, dtype and units), numpy.typing.ArrayLike for inputs that numpy converts,
and pydantic's ValidationInfo in validators.
"""
