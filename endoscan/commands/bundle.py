"""`endoscan bundle inspect IMAGE`: measure a fibre bundle in an image and show what the imaging pipeline makes of it.

The bundle's centre, radius and core spacing are measured on --background when given (a darkfield or flat frame
shows the bundle edge cleanly), otherwise on IMAGE itself. IMAGE is then processed exactly as live frames are
(background subtraction, honeycomb filter, mask, working size) and can be written as a contrast-stretched PNG.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import tifffile

from endoscan.cli import CommandError
from engine.bundle_calibration import BundleCalibration, BundleCalibrationError, calibrate_bundle, save_calibration
from engine.imaging import ImagingError, ImagingPipeline

_TIFF_SUFFIXES = (".tif", ".tiff")
_STRETCH_PERCENTILES = (0.5, 99.5)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bundle", help="fibre-bundle calibration and imaging", description="Fibre-bundle calibration and imaging."
    )
    actions = parser.add_subparsers(dest="bundle_command", metavar="ACTION", required=True)
    inspect = actions.add_parser(
        "inspect", help="measure a bundle and process an image of it", description=__doc__.splitlines()[0]
    )
    inspect.add_argument("image", type=Path, metavar="IMAGE", help="raw camera image (TIFF, PNG; 8 or 16 bit grey)")
    inspect.add_argument(
        "--background",
        type=Path,
        metavar="BG",
        help="darkfield/background frame: subtracted from IMAGE and used for the calibration",
    )
    inspect.add_argument("--out", type=Path, metavar="PROCESSED.png", help="write the processed image (8-bit PNG)")
    inspect.add_argument("--save-calibration", type=Path, metavar="FILE", help="write the calibration (JSON)")
    inspect.add_argument("--working-px", type=int, default=200, metavar="N", help="side of the processed image (200)")
    inspect.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    inspect.set_defaults(handler=_inspect)


def read_grey_image(path: Path) -> np.ndarray:
    """A 2-D uint8 or uint16 image from a file, or a CommandError that says what is wrong with it."""
    if not path.is_file():
        raise CommandError(f"{path}: file not found")
    image: np.ndarray | None  # cv2.imread's None: a file it cannot decode
    try:
        if path.suffix.lower() in _TIFF_SUFFIXES:
            image = tifffile.imread(path)
        else:
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except (OSError, ValueError, tifffile.TiffFileError) as error:
        raise CommandError(f"{path}: cannot read image: {error}") from None
    if image is None:
        raise CommandError(f"{path}: cannot read image (unknown or corrupt format)")
    if image.ndim != 2:
        raise CommandError(f"{path}: expected a grey (single-channel) image, got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise CommandError(f"{path}: expected 8- or 16-bit pixels, got {image.dtype}")
    return image


def stretched_png_pixels(processed: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """8-bit rendering: the 0.5..99.5 percentile range inside the mask spread over 0..255, black outside."""
    inside = processed[mask]
    low, high = np.percentile(inside, _STRETCH_PERCENTILES) if inside.size else (0.0, 0.0)
    span = high - low if high > low else 1.0
    pixels = np.clip((processed - low) * (255.0 / span), 0, 255).astype(np.uint8)
    pixels[~mask] = 0
    return pixels


def _figures(calibration: BundleCalibration, pipeline: ImagingPipeline) -> dict:
    return {
        "center_px": [round(calibration.center_px[0], 3), round(calibration.center_px[1], 3)],
        "radius_px": round(calibration.radius_px, 3),
        "core_spacing_px": round(calibration.core_spacing_px, 4),
        "edge_fit_rms_px": round(calibration.edge_fit_rms_px, 3),
        "image_shape": list(calibration.image_shape),
        "working_px": pipeline.working_px,
        "camera_px_per_working_px": round(pipeline.camera_px_per_working_px, 5),
        "core_sigma_px": round(pipeline.core_sigma_px, 4),
        "mask_margin_px": round(pipeline.mask_margin_px, 3),
    }


def _table(figures: dict) -> str:
    x, y = figures["center_px"]
    rows = [
        ("centre (x, y)", f"{x:.1f}, {y:.1f} px"),
        ("radius", f"{figures['radius_px']:.1f} px (edge fit RMS {figures['edge_fit_rms_px']:.2f} px)"),
        ("core spacing", f"{figures['core_spacing_px']:.3f} px centre to centre"),
        ("image", f"{figures['image_shape'][0]} rows x {figures['image_shape'][1]} columns"),
        ("working size", f"{figures['working_px']} px, {figures['camera_px_per_working_px']:.4f} camera px each"),
        ("honeycomb filter", f"sigma {figures['core_sigma_px']:.3f} camera px"),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def _inspect(args: argparse.Namespace) -> int:
    image = read_grey_image(args.image)
    background = read_grey_image(args.background) if args.background is not None else None
    if background is not None and background.shape != image.shape:
        raise CommandError(f"--background: shape {background.shape} differs from IMAGE's {image.shape}")
    try:
        calibration = calibrate_bundle(background if background is not None else image)
        pipeline = ImagingPipeline(calibration, background=background, working_px=args.working_px)
        processed = pipeline.process(image)
    except (BundleCalibrationError, ImagingError) as error:
        raise CommandError(str(error)) from None
    if args.out is not None:
        try:
            written = cv2.imwrite(str(args.out), stretched_png_pixels(processed, pipeline.mask))
        except cv2.error as error:
            raise CommandError(f"--out {args.out}: cannot write PNG: {error}") from None
        if not written:
            raise CommandError(f"--out {args.out}: cannot write PNG (check the directory and the .png suffix)")
    if args.save_calibration is not None:
        try:
            save_calibration(calibration, args.save_calibration)
        except OSError as error:
            raise CommandError(f"--save-calibration {args.save_calibration}: {error.strerror}") from None
    figures = _figures(calibration, pipeline)
    print(json.dumps(figures) if args.json else _table(figures))
    return 0
