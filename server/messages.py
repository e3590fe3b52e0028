"""What goes over the WebSockets: JSON text that browsers can parse, and binary image messages.

A binary message is a 4-byte big-endian header length N, N bytes of UTF-8 JSON header, then the image (JPEG).
Live frames and mosaic tiles are encoded once, on a worker thread, and the same bytes go to every client.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import cv2
import numpy as np

from engine.mosaic import Mosaic
from engine.ports import Frame


def to_json(value: Any) -> str:
    """JSON text without NaN or Infinity (browsers' parsers reject them): non-finite numbers become null."""
    try:
        return json.dumps(value, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(_finite(value), allow_nan=False, separators=(",", ":"))


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    return value


def pack(header: dict, payload: bytes = b"") -> bytes:
    """One binary message: header length, JSON header, payload."""
    encoded = to_json(header).encode("utf-8")
    return struct.pack(">I", len(encoded)) + encoded + payload


def unpack(message: bytes) -> tuple[dict, bytes]:
    """The inverse of pack (for clients written in Python: tests, benchmarks, harnesses)."""
    if len(message) < 4:
        raise ValueError(f"a binary message has at least 4 bytes, got {len(message)}")
    (length,) = struct.unpack(">I", message[:4])
    if 4 + length > len(message):
        raise ValueError(f"header length {length} runs past the message's {len(message)} bytes")
    return json.loads(message[4 : 4 + length].decode("utf-8")), message[4 + length :]


def _jpeg(image: np.ndarray, quality: int) -> bytes:
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} {image.dtype} image as JPEG")
    return encoded.tobytes()


def frame_message(frame: Frame, quality: int, t_server_s: float) -> bytes:
    """The live probe frame as the camera delivered it (16-bit frames are shown by their top 8 bits). t_server_s:
    the engine's time when the server took the frame, so a client can tell its own lag from the instrument's."""
    pixels = frame.pixels
    if pixels.dtype != np.uint8:
        pixels = (pixels >> 8).astype(np.uint8) if pixels.dtype == np.uint16 else cv2.convertScaleAbs(pixels)
    rows, columns = pixels.shape[:2]
    header = {
        "kind": "frame",
        "seq": frame.seq,
        "t_acq_s": frame.t_acq_s,
        "t_server_s": t_server_s,
        "width": columns,
        "height": rows,
    }
    return pack(header, _jpeg(pixels, quality))


def tile_messages(
    mosaic: Mosaic,
    keys: list[tuple[int, int]],
    scan_id: int,
    t_acq_s: float | None,
    t_acq_first_s: float | None,
    t_server_s: float | None,
    quality: int,
) -> list[tuple[tuple[int, int], bytes]]:
    """Changed tiles of a scan's mosaic. t_acq_s: acquisition time of the newest frame they show; t_acq_first_s:
    of the oldest frame inserted since the previous batch (so a client can measure the worst delay too);
    t_server_s: when the server took the newest frame's mosaic update (so a client can tell the engine's part of
    the delay from the server's). All on the engine's clock."""
    messages = []
    for key in keys:
        try:
            image, origin_um = mosaic.tile_image(key)
        except KeyError:
            continue
        header = {
            "kind": "tile",
            "scan_id": scan_id,
            "tx": key[0],
            "ty": key[1],
            "tile_px": mosaic.tile_px,
            "um_per_px": mosaic.um_per_px,
            "origin_um": list(mosaic.tile_origin_um((0, 0))),
            "tile_origin_um": list(origin_um),
            "t_acq_s": t_acq_s,
            "t_acq_first_s": t_acq_first_s,
            "t_server_s": t_server_s,
        }
        messages.append((key, pack(header, _jpeg(image, quality))))
    return messages


def mosaic_reset_message(scan_id: int, mosaic: Mosaic) -> bytes:
    return pack({"kind": "mosaic_reset", "scan_id": scan_id, "tile_px": mosaic.tile_px, "um_per_px": mosaic.um_per_px})
