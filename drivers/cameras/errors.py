"""The one error every camera driver raises when its camera cannot deliver frames."""

from __future__ import annotations


class CameraUnavailableError(Exception):
    """A camera that cannot be opened or has stopped delivering; the message is one line naming the camera."""
