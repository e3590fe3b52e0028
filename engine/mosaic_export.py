"""Writing a mosaic to disk: OME-TIFF for measurement, PNG for a quick look.

OME-TIFF keeps the intensities (float32) and the physical scale (PhysicalSizeX / PhysicalSizeY in um), so napari,
Fiji or OMERO show the mosaic with a correct scale bar and measurements come out in micrometres. The mosaic-frame
position of pixel (0, 0) (its centre, in um; see engine.mosaic) is recorded as the plane's PositionX / PositionY, so
exports of different regions of one scan can be placed relative to each other. Pixels without data are written as 0.

These writers are meant to run off the acquisition path (a worker thread): Mosaic.render() takes a snapshot under
the mosaic's lock and the slow part, encoding and writing, happens outside it.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import tifffile

from engine.json_types import JsonDict
from engine.mosaic import Mosaic

_UM = "\N{MICRO SIGN}m"


def write_ome_tiff(
    path: str | Path,
    source: Mosaic | np.ndarray,
    um_per_px: float | None = None,
    origin_um: tuple[float, float] | None = None,
    region_um: tuple[float, float, float, float] | None = None,
) -> Path:
    """Write a mosaic (the whole of it, or region_um) or a 2-D image as a single-plane OME-TIFF; returns the path.

    For a Mosaic, um_per_px and origin_um come from the mosaic and must not be given. For an image, um_per_px is
    required and origin_um, the mosaic-frame position of its pixel (0, 0), is recorded when given.
    """
    if isinstance(source, Mosaic):
        if um_per_px is not None or origin_um is not None:
            raise ValueError("um_per_px and origin_um are taken from the mosaic; do not pass them with a Mosaic")
        image, origin_um, um_per_px = source.render(region_um)
        image = np.nan_to_num(image, nan=0.0)
    else:
        if region_um is not None:
            raise ValueError("region_um applies only to a Mosaic source")
        if um_per_px is None or not (math.isfinite(um_per_px) and um_per_px > 0):
            raise ValueError(f"um_per_px must be a positive number for an image source, got {um_per_px!r}")
        image = _check_image(source)
    out = Path(path)
    metadata: JsonDict = {  # OME-XML metadata, as tifffile takes it
        "axes": "YX",
        "Name": out.name,
        "Description": "endoscan mosaic; Plane PositionX/Y: mosaic-frame position of the centre of pixel (0, 0)",
        "PhysicalSizeX": float(um_per_px),
        "PhysicalSizeXUnit": _UM,
        "PhysicalSizeY": float(um_per_px),
        "PhysicalSizeYUnit": _UM,
    }
    if origin_um is not None:
        metadata["Plane"] = {
            "PositionX": [float(origin_um[0])],
            "PositionXUnit": [_UM],
            "PositionY": [float(origin_um[1])],
            "PositionYUnit": [_UM],
        }
    tifffile.imwrite(out, image, ome=True, photometric="minisblack", metadata=metadata)
    return out


def write_png(
    path: str | Path, source: Mosaic | np.ndarray, region_um: tuple[float, float, float, float] | None = None
) -> Path:
    """Write a mosaic (display-scaled as its tiles are) or a uint8 image as an 8-bit greyscale PNG; returns the path."""
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"PNG path must end in .png, got {out.name!r}")
    if isinstance(source, Mosaic):
        image, _, _ = source.render(region_um, as_uint8=True)
    else:
        if region_um is not None:
            raise ValueError("region_um applies only to a Mosaic source")
        image = _check_image(source)
        if image.dtype != np.uint8:
            raise ValueError(f"an image written as PNG must be uint8 (display-scaled), got {image.dtype}")
    encoded, png = cv2.imencode(".png", image)
    if not encoded:
        raise ValueError(f"OpenCV could not encode a {image.shape} {image.dtype} image as PNG")
    out.write_bytes(png.tobytes())
    return out


def _check_image(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.size == 0:
        raise ValueError("image must be a non-empty 2-D numpy array (rows, columns)")
    return image
