"""Mosaic export: OME-TIFF with its physical scale and origin, read back by tifffile; 8-bit PNG."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import tifffile

from engine.mosaic import Mosaic
from engine.mosaic_export import write_ome_tiff, write_png

UM_PER_PX = 1.2


@pytest.fixture
def mosaic() -> Mosaic:
    rng = np.random.default_rng(5)
    size = 200
    centre = (size - 1) / 2.0
    rows, cols = np.mgrid[:size, :size]
    mask = (cols - centre) ** 2 + (rows - centre) ** 2 <= (size / 2.0) ** 2
    mosaic = Mosaic(UM_PER_PX)
    for x_um, y_um in [(0.0, 0.0), (150.0, 40.0), (-90.0, 160.0)]:
        frame = np.where(mask, 0.5 + 0.1 * rng.standard_normal((size, size)), 0).astype(np.float32)
        mosaic.insert(frame, mask, (x_um, y_um))
    return mosaic


def pixels_metadata(tif: tifffile.TiffFile) -> dict:
    return tifffile.xml2dict(tif.ome_metadata)["OME"]["Image"]["Pixels"]


def test_ome_tiff_carries_the_physical_pixel_size_and_origin(tmp_path, mosaic):
    path = write_ome_tiff(tmp_path / "scan.ome.tif", mosaic)
    rendered, origin_um, _ = mosaic.render()
    with tifffile.TiffFile(path) as tif:
        assert tif.is_ome
        data = tif.asarray()
        pixels = pixels_metadata(tif)
    assert data.shape == rendered.shape and data.dtype == np.float32
    covered = ~np.isnan(rendered)
    assert np.array_equal(data[covered], rendered[covered])
    assert np.all(data[~covered] == 0.0)
    assert pixels["PhysicalSizeX"] == pytest.approx(UM_PER_PX) and pixels["PhysicalSizeY"] == pytest.approx(UM_PER_PX)
    assert pixels["PhysicalSizeXUnit"] == "\N{MICRO SIGN}m" == pixels["PhysicalSizeYUnit"]
    plane = pixels["Plane"]
    assert (plane["PositionX"], plane["PositionY"]) == pytest.approx(origin_um)
    assert origin_um[0] < -100 and origin_um[1] < -100  # the mosaic extends left of and above its first frame


def test_ome_tiff_of_a_region(tmp_path, mosaic):
    path = write_ome_tiff(tmp_path / "region.ome.tif", mosaic, region_um=(0.0, 0.0, 60.0, 24.0))
    with tifffile.TiffFile(path) as tif:
        assert tif.asarray().shape == (21, 51)
        plane = pixels_metadata(tif)["Plane"]
    assert (plane["PositionX"], plane["PositionY"]) == pytest.approx((0.0, 0.0))


def test_ome_tiff_of_a_plain_image(tmp_path):
    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    path = write_ome_tiff(tmp_path / "image.ome.tif", image, um_per_px=0.6, origin_um=(-3.0, 4.5))
    with tifffile.TiffFile(path) as tif:
        assert np.array_equal(tif.asarray(), image)
        pixels = pixels_metadata(tif)
    assert pixels["PhysicalSizeX"] == pytest.approx(0.6)
    assert (pixels["Plane"]["PositionX"], pixels["Plane"]["PositionY"]) == pytest.approx((-3.0, 4.5))
    with pytest.raises(ValueError, match="um_per_px must be a positive number"):
        write_ome_tiff(tmp_path / "bad.ome.tif", image)
    with pytest.raises(ValueError, match="do not pass them with a Mosaic"):
        write_ome_tiff(tmp_path / "bad.ome.tif", Mosaic(UM_PER_PX), um_per_px=1.0)
    with pytest.raises(ValueError, match="2-D"):
        write_ome_tiff(tmp_path / "bad.ome.tif", np.zeros((2, 3, 4)), um_per_px=1.0)


def test_png_is_the_display_scaled_mosaic(tmp_path, mosaic):
    path = write_png(tmp_path / "scan.png", mosaic)
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    display, _, _ = mosaic.render(as_uint8=True)
    assert read.dtype == np.uint8 and np.array_equal(read, display)
    assert 100 < np.median(read[read > 0]) < 155  # mid-grey tissue, not stretched per tile


def test_png_refuses_what_it_cannot_write_faithfully(tmp_path, mosaic):
    with pytest.raises(ValueError, match="must be uint8"):
        write_png(tmp_path / "float.png", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="must end in .png"):
        write_png(tmp_path / "scan.jpg", mosaic)
    with pytest.raises(FileNotFoundError):
        write_png(tmp_path / "missing" / "scan.png", mosaic)
    assert cv2.imread(str(write_png(tmp_path / "plain.png", np.full((3, 5), 7, np.uint8))), -1).shape == (3, 5)
