"""Reading recorded frame sequences: a multi-page TIFF, a folder of images, or a video file.

One reader for every recorded source, so offline replay and the replay camera see the same frames in the same order.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import tifffile

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".bmp", ".jpg", ".jpeg", ".pgm")
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".mpg", ".mpeg", ".webm")


class RecordingError(Exception):
    """A recorded sequence that cannot be read; the message names the path and the problem."""


def read_image(path: Path) -> np.ndarray:
    """One image as a 2-D array (colour images are converted to grey), uint8 or uint16 as stored."""
    image: np.ndarray | None
    if path.suffix.lower() in (".tif", ".tiff"):
        image = tifffile.imread(path)
    else:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RecordingError(f"{path}: not a readable image")
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    if image.ndim != 2:
        raise RecordingError(f"{path}: expected a single 2-D image, found shape {image.shape}")
    return image


def _to_grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


class RecordedFrames:
    """A recorded sequence: len() frames, iterated in order as 2-D uint8/uint16 arrays."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise RecordingError(f"{self.path}: no such file or folder")
        if self.path.is_dir():
            self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise RecordingError(f"{self.path}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            self.kind = "folder"
            self._count = len(self._files)
        elif self.path.suffix.lower() in (".tif", ".tiff"):
            self.kind = "tiff"
            try:
                with tifffile.TiffFile(self.path) as tif:
                    self._count = len(tif.pages)
                    shape = tif.pages[0].shape
            except (tifffile.TiffFileError, OSError) as error:
                raise RecordingError(f"{self.path}: not a readable TIFF ({error})") from None
            if len(shape) != 2:
                raise RecordingError(f"{self.path}: pages must be 2-D images, found shape {shape}")
        elif self.path.suffix.lower() in VIDEO_SUFFIXES:
            self.kind = "video"
            capture = cv2.VideoCapture(str(self.path))
            if not capture.isOpened():
                raise RecordingError(f"{self.path}: not a readable video")
            self._count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.video_fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
            capture.release()
        else:
            raise RecordingError(f"{self.path}: unsupported recording (a TIFF stack, a folder of images or a video)")

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[np.ndarray]:
        if self.kind == "folder":
            for file in self._files:
                yield read_image(file)
        elif self.kind == "tiff":
            with tifffile.TiffFile(self.path) as tif:
                for page in tif.pages:
                    yield page.asarray()
        else:
            capture = cv2.VideoCapture(str(self.path))
            try:
                while True:
                    ok, image = capture.read()
                    if not ok:
                        break
                    yield _to_grey(image)
            finally:
                capture.release()

    def mean_image(self, max_frames: int = 64) -> np.ndarray:
        """Temporal mean of the first frames: a flat-like image of the bundle when no background is given."""
        total: np.ndarray | None = None
        count = 0
        for image in self:
            total = image.astype(np.float64) if total is None else total + image
            count += 1
            if count >= max_frames:
                break
        if total is None:
            raise RecordingError(f"{self.path}: the recording holds no frames")
        return (total / count).astype(np.float32)
