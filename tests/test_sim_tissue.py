"""The simulated tissue: phantom geometry measured in the map, laser marks, image phantoms and lazy tiles."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from scipy.spatial import cKDTree

from drivers.sim.phantoms import FibrePhantom, GridPhantom, ImagePhantom
from drivers.sim.tissue import TissueMap, make_phantom
from waiting import wait_until


def half_height_runs(profile: np.ndarray, um_per_px: float) -> tuple[list[float], list[float]]:
    """Widths (um) of the dark and the bright runs of a profile, cut at half height, edges interpolated.

    Runs touching either end of the profile are not measured.
    """
    low, high = np.percentile(profile, 5), np.percentile(profile, 95)
    above = profile - (low + high) / 2.0
    crossings = []
    for i in np.nonzero(np.sign(above[:-1]) != np.sign(above[1:]))[0]:
        crossings.append((i + above[i] / (above[i] - above[i + 1]), above[i] < 0))
    dark, bright = [], []
    for (x0, rising), (x1, _) in zip(crossings[:-1], crossings[1:]):
        (bright if rising else dark).append((x1 - x0) * um_per_px)
    return dark, bright


@pytest.mark.parametrize("axis", [0, 1])
def test_grid_lines_and_squares_have_the_printed_widths(axis):
    tissue = make_phantom("grid", seed=1)
    s = tissue.um_per_px
    # A band through the middle of the central row (or column) of squares, averaged across the band.
    if axis == 1:
        view = tissue.patch(-700.0, -100.0, int(1400 / s), int(200 / s))
    else:
        view = tissue.patch(-100.0, -700.0, int(200 / s), int(1400 / s))
    profile = view.mean(axis=0 if axis == 1 else 1)
    lines, squares = half_height_runs(profile, s)
    assert len(lines) == 4 and len(squares) == 3
    # The paper's print is good to +-4 um (lines) and +-6 um (squares); the paper fibres the marker soaked into move
    # a single edge's half-height point by a micrometre or so, the median not at all.
    assert float(np.median(lines)) == pytest.approx(GridPhantom.LINE_UM, rel=0.01)
    assert float(np.median(squares)) == pytest.approx(GridPhantom.SQUARE_UM, rel=0.01)
    for width in lines:
        assert width == pytest.approx(GridPhantom.LINE_UM, abs=4.0)
    for width in squares:
        assert width == pytest.approx(GridPhantom.SQUARE_UM, abs=6.0)
    # The origin is the centre of a square: the profile is brightest-flat there and symmetric about it.
    centre = len(profile) // 2
    assert profile[centre] > 0.6
    half_period_px = int(GridPhantom.PERIOD_UM / 2 / s)
    assert profile[centre - half_period_px] < 0.2 and profile[centre + half_period_px] < 0.2


def test_coarse_views_of_the_map_keep_the_geometry():
    """The resampled view (here at the mosaic's 1.2 um/px) is low-passed, not aliased: widths survive."""
    tissue = make_phantom("grid", seed=2)
    coarse_um_per_px = 1.2
    view = tissue.patch(-700.0, -100.0, int(1400 / coarse_um_per_px), int(200 / coarse_um_per_px), coarse_um_per_px)
    lines, squares = half_height_runs(view.mean(axis=0), coarse_um_per_px)
    assert len(lines) == 4 and len(squares) == 3
    assert np.allclose(lines, GridPhantom.LINE_UM, rtol=0.02) and np.allclose(squares, GridPhantom.SQUARE_UM, rtol=0.02)
    fine = tissue.patch(-700.0, -100.0, 2800, 400)
    assert view.mean() == pytest.approx(fine.mean(), rel=0.01)


def uniform_tissue(level: float = 0.8, size_px: int = 2001) -> TissueMap:
    return TissueMap(ImagePhantom(np.full((size_px, size_px), level, dtype=np.float32), 0.5), seed=3)


def test_ablation_mark_is_centred_with_the_requested_diameter():
    tissue = uniform_tissue()
    x_um, y_um, diameter_um, spread_um = 123.3, -47.8, 104.0, 50.0
    tissue.mark_ablation(x_um, y_um, diameter_um, spread_um)
    s = tissue.um_per_px
    half_um = 150.0
    view = tissue.patch(x_um - half_um, y_um - half_um, int(2 * half_um / s) + 1, int(2 * half_um / s) + 1)
    rows, cols = np.indices(view.shape)
    dark = view < 0.3 * 0.8  # char keeps below 18 %, the ring at least 45 %
    centre_x = x_um - half_um + cols[dark].mean() * s
    centre_y = y_um - half_um + rows[dark].mean() * s
    assert math.hypot(centre_x - x_um, centre_y - y_um) < 2.0
    assert 2.0 * math.sqrt(dark.sum() * s * s / math.pi) == pytest.approx(diameter_um, rel=0.1)
    # The thermal ring loses part of its fluorescence, most near the spot, none beyond the spread.
    radius_um = np.hypot(cols * s - half_um, rows * s - half_um)
    near_ring = view[(radius_um > 56) & (radius_um < 62)].mean() / 0.8
    far_ring = view[(radius_um > 96) & (radius_um < 100)].mean() / 0.8
    beyond = view[(radius_um > 106) & (radius_um < 140)].mean() / 0.8
    assert 0.4 < near_ring < 0.65 and near_ring < far_ring < 1.0
    assert beyond == pytest.approx(1.0, abs=0.01)
    # Charred, not uniformly black: the spot keeps some texture.
    spot = view[radius_um < 45] / 0.8
    assert 0.02 < spot.mean() < 0.2 and spot.std() > 0.01


def test_ablation_applies_alike_to_tiles_rendered_before_and_after_the_mark():
    # A mark on a tile corner (tiles are 512 px = 256 um) reaches four tiles.
    corner_um = 256.0
    before = make_phantom("cells", seed=9)
    before.patch_px(300, 300, 400, 400)  # renders the four tiles around the corner
    before.mark_ablation(corner_um, corner_um, 104.0, 50.0)
    after = make_phantom("cells", seed=9)
    after.mark_ablation(corner_um, corner_um, 104.0, 50.0)
    assert after.cached_tiles == 0
    assert np.array_equal(before.patch_px(300, 300, 400, 400), after.patch_px(300, 300, 400, 400))
    untouched = make_phantom("cells", seed=9).patch_px(300, 300, 400, 400)
    assert np.mean(untouched != after.patch_px(300, 300, 400, 400)) > 0.1


def test_ablation_refuses_impossible_marks():
    tissue = uniform_tissue()
    with pytest.raises(ValueError, match="diameter_um"):
        tissue.mark_ablation(0.0, 0.0, 0.0, 50.0)
    with pytest.raises(ValueError, match="thermal_spread_um"):
        tissue.mark_ablation(0.0, 0.0, 104.0, -1.0)
    with pytest.raises(ValueError, match="x_um"):
        tissue.mark_ablation(float("nan"), 0.0, 104.0, 50.0)


def write_rectangle_image(path: Path, shape: tuple[int, int], box: tuple[int, int, int, int]) -> None:
    """A dark image with a bright rectangle: box = (first column, first row, width, height) in pixels."""
    image = np.full(shape, 20, dtype=np.uint8)
    c0, r0, w, h = box
    image[r0 : r0 + h, c0 : c0 + w] = 230
    if path.suffix == ".tif":
        tifffile.imwrite(path, image)
    else:
        cv2.imwrite(str(path), image)


@pytest.mark.parametrize("suffix, image_um_per_px", [(".tif", 2.0), (".png", 0.25)])
def test_image_phantom_keeps_its_scale_and_is_centred(tmp_path, suffix, image_um_per_px):
    path = tmp_path / f"tissue{suffix}"
    shape = (301, 401)  # odd, so the centre pixel lies on the origin
    box = (250, 120, 60, 40)
    write_rectangle_image(path, shape, box)
    tissue = make_phantom(path, seed=1, image_um_per_px=image_um_per_px)
    width_um, height_um = 400 * image_um_per_px, 300 * image_um_per_px
    s = tissue.um_per_px
    view = tissue.patch(-width_um / 2, -height_um / 2, int(width_um / s) + 1, int(height_um / s) + 1)
    bright = view > (20 + 230) / 2 / 255
    rows, cols = np.nonzero(bright)
    assert (cols.max() - cols.min() + 1) * s == pytest.approx(60 * image_um_per_px, rel=0.03)
    assert (rows.max() - rows.min() + 1) * s == pytest.approx(40 * image_um_per_px, rel=0.03)
    # Rectangle centre: image pixel (279.5, 139.5), i.e. (79.5, -10.5) px from the image centre (200, 150).
    assert cols.mean() * s - width_um / 2 == pytest.approx(79.5 * image_um_per_px, abs=max(s, 0.5))
    assert rows.mean() * s - height_um / 2 == pytest.approx(-10.5 * image_um_per_px, abs=max(s, 0.5))
    # Beyond the image: a dim constant.
    assert tissue.patch(width_um, height_um, 4, 4) == pytest.approx(ImagePhantom.OUTSIDE_LEVEL, abs=0.003)


def test_image_phantom_needs_its_scale(tmp_path):
    path = tmp_path / "tissue.tif"
    write_rectangle_image(path, (64, 64), (10, 10, 5, 5))
    with pytest.raises(ValueError, match="image_um_per_px is required"):
        make_phantom(path, seed=1)
    with pytest.raises(ValueError, match="image_um_per_px must be a positive"):
        make_phantom(path, seed=1, image_um_per_px=-1.0)
    with pytest.raises(ValueError, match="neither one of"):
        make_phantom(tmp_path / "missing.tif", seed=1, image_um_per_px=1.0)
    with pytest.raises(ValueError, match="applies only to image phantoms"):
        make_phantom("grid", seed=1, image_um_per_px=1.0)


def test_tiles_are_lazy_and_independent_of_access_order():
    first = make_phantom("fibres", seed=5)
    assert first.cached_tiles == 0
    a1 = first.patch_px(-900, 200, 700, 500)
    b1 = first.patch_px(3000, -4000, 300, 300)
    assert first.cached_tiles <= 6  # only the tiles those two patches touch
    second = make_phantom("fibres", seed=5)
    b2 = second.patch_px(3000, -4000, 300, 300)
    a2 = second.patch_px(-900, 200, 700, 500)
    assert np.array_equal(a1, a2) and np.array_equal(b1, b2)
    other = make_phantom("fibres", seed=6).patch_px(-900, 200, 700, 500)
    assert np.mean(other != a1) > 0.5


def test_dropped_tiles_come_back_identical():
    tissue = TissueMap(FibrePhantom(seed=2), seed=2, max_cached_tiles=4)
    original = tissue.patch_px(0, 0, 512, 512)
    tissue.mark_ablation(128.0, 128.0, 104.0, 50.0)
    marked = tissue.patch_px(0, 0, 512, 512)
    for k in range(1, 8):
        tissue.patch_px(512 * k, 0, 512, 512)
    assert tissue.cached_tiles == 4
    assert np.array_equal(tissue.patch_px(0, 0, 512, 512), marked)
    assert not np.array_equal(marked, original)


def test_fibres_have_texture_at_all_orientations():
    view = make_phantom("fibres", seed=3).patch(-400.0, -400.0, 1600, 1600)
    smooth = cv2.GaussianBlur(view, (0, 0), 2.0)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1)
    angles = np.arctan2(gy, gx)[np.hypot(gx, gy) > 0.05]
    histogram, _ = np.histogram(np.mod(angles, np.pi), bins=12, range=(0, np.pi))
    assert histogram.min() > 0.5 * histogram.mean()
    assert view.std() > 0.12  # contrast enough to register on


def test_cells_have_cell_sized_nuclei():
    s = 0.5
    view = make_phantom("cells", seed=4).patch(-300.0, -300.0, int(600 / s), int(600 / s))
    nuclei = (view > 0.55).astype(np.uint8)
    count, _, stats, centroids = cv2.connectedComponentsWithStats(nuclei)
    areas_um2 = stats[1:, cv2.CC_STAT_AREA] * s * s
    single = (areas_um2 > 10) & (areas_um2 < 100)
    diameters_um = 2 * np.sqrt(areas_um2[single] / np.pi)
    assert single.sum() > 500
    assert 4.0 < np.median(diameters_um) < 10.0
    spacing_um, _ = cKDTree(centroids[1:][single] * s).query(centroids[1:][single] * s, k=[2])
    assert 8.0 < np.median(spacing_um) < 20.0


def wait_for_background_tiles(tissue: TissueMap, timeout_s: float = 20.0) -> None:
    wait_until(lambda: tissue.tiles_wanted == 0, timeout_s, "the background thread making the tiles asked for")


def test_tiles_made_in_the_background_equal_those_made_on_demand():
    background = make_phantom("cells", seed=8)
    background.render_in_background()
    # 300 um of reach around (100, -50) um: the 3 x 3 tiles of 256 um that the square overlaps.
    background.render_ahead(100.0, -50.0, 300.0)
    wait_for_background_tiles(background)
    assert background.cached_tiles == 9
    on_demand = make_phantom("cells", seed=8)
    block = (-512, -1024, 1536, 1536)  # map px: exactly those tiles
    assert np.array_equal(background.patch_px(*block), on_demand.patch_px(*block))
    assert background.cached_tiles == 9  # all of it was made already


def test_render_ahead_does_nothing_unless_asked_to_render_in_background():
    tissue = make_phantom("fibres", seed=8)
    tissue.render_ahead(0.0, 0.0, 500.0)
    time.sleep(0.05)  # the time a background thread would need to start on the tiles: none must be made
    assert tissue.cached_tiles == 0 and tissue.tiles_wanted == 0


def test_marks_reach_tiles_being_made_in_the_background():
    background = make_phantom("fibres", seed=9)
    background.render_in_background()
    background.render_ahead(0.0, 0.0, 600.0)
    background.mark_ablation(-150.0, 40.0, 104.0, 50.0)  # while the thread makes the tiles it reaches
    wait_for_background_tiles(background)
    on_demand = make_phantom("fibres", seed=9)
    on_demand.mark_ablation(-150.0, 40.0, 104.0, 50.0)
    block = (-700, -500, 900, 900)
    assert np.array_equal(background.patch_px(*block), on_demand.patch_px(*block))


def test_a_later_request_replaces_the_earlier_one():
    tissue = make_phantom("grid", seed=3)
    tissue.render_in_background()
    tissue.render_ahead(5000.0, 5000.0, 2000.0)  # far more than the thread makes before the next request
    tissue.render_ahead(0.0, 0.0, 10.0)
    wait_for_background_tiles(tissue)
    # The four tiles that meet at the origin, and at most the far one the thread had begun.
    assert 4 <= tissue.cached_tiles <= 5
