"""A corpus of tissue textures the project did not make, as simulator phantoms: what accuracy claims are measured on.

The images are scikit-image's shipped data (installed with the [test] extra; read from the installed package, never
copied into this repository). Their licences, from scikit-image's skimage/data/_fetchers.py docstrings (the package
itself is BSD-3-Clause):

* ihc.png: immunohistochemistry of colonic glands (FHL2 with DAB, haematoxylin counterstain), Center for Microscopy
  And Molecular Imaging; "No known copyright restrictions".
* retina.jpg: fundus photograph of a normal left eye, Wikimedia Commons; CC0 1.0.
* grass.png, brick.png, gravel.png: CC0 (DeviantArt "Grass 01"; CC0Textures Bricks25 and Gravel04).

Each texture has a scale (um per image pixel, which makes it tissue at the probe's scale or not) and a character;
`registers` says whether it has texture at the probe's scale, measured by `relative_contrast` against the bundle's
fixed pattern (tests/test_texture_corpus.py checks that the classification follows from the numbers). Any image a
user passes joins the corpus through `user_texture`.
"""

from __future__ import annotations

import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from sim_recordings import record_spiral

# The probe's optical resolution (FWHM, um) and the largest structure a registration template sees (about the
# 90 um template), between which a texture's contrast is what registration can use.
PROBE_RESOLUTION_UM = 2.0
TEMPLATE_SCALE_UM = 30.0  # Gaussian sigma of the low-pass whose removal leaves structure within the template
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))

Channel = Literal["luminance", "green", "as_is"]


@dataclass(frozen=True)
class Texture:
    """One corpus texture: an image file, how it becomes one grey fluorescence map, and the scale it is shown at."""

    name: str
    path: Path
    um_per_px: float
    character: str
    registers: bool
    channel: Channel = "as_is"

    def image(self) -> np.ndarray:
        """The grey image (uint8 or uint16, 2-D) the phantom is made of."""
        pixels = cv2.imread(str(self.path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if pixels is None:
            raise ValueError(f"texture {self.name}: {self.path} is not an image OpenCV can read")
        if pixels.ndim == 2:
            return pixels
        if self.channel == "green":
            return np.ascontiguousarray(pixels[:, :, 1])  # OpenCV's order is B, G, R
        return cv2.cvtColor(pixels[:, :, :3], cv2.COLOR_BGR2GRAY)

    def phantom_file(self, folder: Path) -> Path:
        """The texture as a grey PNG in folder (the simulator's `--phantom IMAGE`; kept out of the repository)."""
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.name}.png"
        if not cv2.imwrite(str(path), self.image()):
            raise OSError(f"texture {self.name}: could not write {path}")
        return path

    def record(self, out_dir: Path, diameter_um: float = 1100.0, speed_um_s: float = 1000.0, seed: int = 3) -> Path:
        """An open-loop spiral recorded over the texture (no tissue deformation): frames, background, truth, meta."""
        phantom = self.phantom_file(out_dir / "phantom")
        return record_spiral(
            out_dir,
            diameter_um=diameter_um,
            speed_um_s=speed_um_s,
            phantom=str(phantom),
            image_um_per_px=self.um_per_px,
            deformation=False,
            seed=seed,
        )

    def relative_contrast(self) -> float:
        """Standard deviation, relative to the local mean, of the texture between the probe's resolution and the
        template's scale: how strongly the tissue itself modulates a frame where registration looks."""
        image = self.image()
        gray = image.astype(np.float32) / float(np.iinfo(image.dtype).max)
        fine = cv2.GaussianBlur(gray, (0, 0), PROBE_RESOLUTION_UM / _FWHM_PER_SIGMA / self.um_per_px)
        coarse = cv2.GaussianBlur(gray, (0, 0), TEMPLATE_SCALE_UM / self.um_per_px)
        relative = (fine - coarse) / np.maximum(coarse, 1e-3)
        margin = min(gray.shape) // 4  # away from the image's border, where the blur reflects
        return float(relative[margin:-margin, margin:-margin].std())


def skimage_data(name: str) -> Path:
    """The path of one of scikit-image's shipped data images."""
    path = Path(str(importlib.resources.files("skimage.data") / name))
    if not path.is_file():
        raise FileNotFoundError(f"scikit-image's data has no {name} (install the [test] extra: scikit-image)")
    return path


def user_texture(path: Path, um_per_px: float, registers: bool = True, name: str | None = None) -> Texture:
    """Any image a user passes, at its scale, as a corpus texture (grey by luminance if it is in colour)."""
    if not (math.isfinite(um_per_px) and um_per_px > 0):
        raise ValueError(f"texture {path}: um_per_px must be a positive number, got {um_per_px!r}")
    return Texture(name or path.stem, path, um_per_px, "given by the user", registers, "luminance")


def corpus() -> tuple[Texture, ...]:
    """The corpus: textures of different character, each at a scale where it looks like tissue to the probe."""
    return (
        Texture(
            "ihc",
            skimage_data("ihc.png"),
            3.0,
            "smooth large structure: colonic glands (crypts) in a stained section, grey by luminance",
            registers=True,
            channel="luminance",
        ),
        Texture(
            "retina_green",
            skimage_data("retina.jpg"),
            2.0,
            "low contrast: the green channel of a fundus photograph, weaker than the bundle's fixed pattern",
            registers=False,
            channel="green",
        ),
        Texture("grass", skimage_data("grass.png"), 2.0, "strongly oriented blades", registers=True),
        Texture("brick", skimage_data("brick.png"), 2.0, "repetitive: courses of bricks and mortar", registers=True),
        Texture("gravel", skimage_data("gravel.png"), 2.0, "granular, isotropic", registers=True),
    )


def corpus_texture(name: str) -> Texture:
    for texture in corpus():
        if texture.name == name:
            return texture
    raise KeyError(f"no texture {name!r} in the corpus: {[t.name for t in corpus()]}")
