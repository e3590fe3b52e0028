"""The tiled mosaic: placement in um, growth in every direction, insertion modes, viewers, display, memory.

The scene is a sum of plane waves, defined at every point of the plane, so a frame at any sub-pixel position and the
truth the mosaic should reproduce are both exact.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from engine.mosaic import InsertMode, Mosaic, MosaicCapacityError, PathPoint
from engine.registration import Registrar

UM_PER_PX = 1.2
FRAME_PX = 200
TILE_BYTES = 256 * 256 * 4


def bundle_mask(size: int = FRAME_PX) -> np.ndarray:
    centre = (size - 1) / 2.0
    rows, cols = np.mgrid[:size, :size]
    return (cols - centre) ** 2 + (rows - centre) ** 2 <= (size / 2.0) ** 2


MASK = bundle_mask()
FRAME_AREA_MM2 = np.count_nonzero(MASK) * UM_PER_PX**2 * 1e-6


class PlaneWaveScene:
    """A random band-limited scene in um: 0.5 plus plane waves of 6-40 um wavelength, standard deviation 0.15."""

    def __init__(self, rng: np.random.Generator, waves: int = 40) -> None:
        wavenumber = 2 * np.pi / rng.uniform(6.0, 40.0, waves)
        angle = rng.uniform(0, 2 * np.pi, waves)
        self._kx, self._ky = wavenumber * np.cos(angle), wavenumber * np.sin(angle)
        self._coefficients = 0.15 * math.sqrt(2.0 / waves) * np.exp(1j * rng.uniform(0, 2 * np.pi, waves))

    def grid(self, x_um: np.ndarray, y_um: np.ndarray) -> np.ndarray:
        """The scene on the grid of columns x_um and rows y_um, as a (rows, columns) array."""
        along_x = np.exp(1j * self._kx[:, None] * x_um[None, :])
        along_y = np.exp(1j * self._ky[:, None] * y_um[None, :])
        return 0.5 + np.real((along_y.T * self._coefficients) @ along_x)

    def frame(self, centre_um: tuple[float, float]) -> np.ndarray:
        """The working frame whose centre sees the scene point centre_um, 0 outside the bundle."""
        offsets = (np.arange(FRAME_PX) - (FRAME_PX - 1) / 2.0) * UM_PER_PX
        view = self.grid(centre_um[0] + offsets, centre_um[1] + offsets)
        return np.where(MASK, view, 0.0).astype(np.float32)

    def truth_for(self, image: np.ndarray, origin_um: tuple[float, float]) -> np.ndarray:
        rows, cols = image.shape
        return self.grid(origin_um[0] + np.arange(cols) * UM_PER_PX, origin_um[1] + np.arange(rows) * UM_PER_PX)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


@pytest.fixture
def scene(rng) -> PlaneWaveScene:
    return PlaneWaveScene(rng)


def blob_frame(sigma_px: float = 3.0) -> np.ndarray:
    """A Gaussian spot exactly at the frame centre on a dim background."""
    centre = (FRAME_PX - 1) / 2.0
    rows, cols = np.mgrid[:FRAME_PX, :FRAME_PX]
    spot = np.exp(-((cols - centre) ** 2 + (rows - centre) ** 2) / (2 * sigma_px**2))
    return np.where(MASK, 0.1 + spot, 0.0).astype(np.float32)


def reassembly_error(mosaic: Mosaic, scene: PlaneWaveScene) -> float:
    image, origin_um, _ = mosaic.render()
    covered = ~np.isnan(image)
    return float(np.sqrt(np.mean((image[covered] - scene.truth_for(image, origin_um)[covered]) ** 2)))


@pytest.mark.parametrize("subpixel", [True, False])
def test_frame_centre_lands_at_centre_um(subpixel):
    mosaic = Mosaic(UM_PER_PX, subpixel=subpixel)
    mosaic.insert(blob_frame(), MASK, (37.3, -12.9))
    image, (x0, y0), um_per_px = mosaic.render()
    spot = np.nan_to_num(image) - 0.1
    spot[spot < 0.05] = 0.0
    rows, cols = np.mgrid[: image.shape[0], : image.shape[1]]
    x_um = x0 + um_per_px * float((spot * cols).sum() / spot.sum())
    y_um = y0 + um_per_px * float((spot * rows).sum() / spot.sum())
    tolerance_um = 0.02 if subpixel else 0.5 * UM_PER_PX
    assert (x_um, y_um) == pytest.approx((37.3, -12.9), abs=tolerance_um)
    assert um_per_px == UM_PER_PX


def test_mosaic_grows_in_every_direction_and_crops_nothing(scene):
    mosaic = Mosaic(UM_PER_PX)
    centres = [(0.0, 0.0), (-2500.0, -1800.0), (2200.0, 2600.0), (-2400.0, 2500.0), (2600.0, -2300.0)]
    for centre in centres:
        mosaic.insert(scene.frame(centre), MASK, centre)
    # Bundle radius 99.5 px = 119.4 um, less the 2 px rim (2.4 um) that sub-pixel resampling gives up.
    x_min, y_min, x_max, y_max = mosaic.bounds_um()
    assert x_min == pytest.approx(-2500 - 117, abs=1.3) and x_max == pytest.approx(2600 + 117, abs=1.3)
    assert y_min == pytest.approx(-2300 - 117, abs=1.3) and y_max == pytest.approx(2600 + 117, abs=1.3)
    # Every frame is there in full (but for that rim), at the right place.
    for x, y in centres:
        image, origin_um, _ = mosaic.render((x - 130, y - 130, x + 130, y + 130))
        covered = ~np.isnan(image)
        assert 0.94 * FRAME_AREA_MM2 < np.count_nonzero(covered) * UM_PER_PX**2 * 1e-6 <= FRAME_AREA_MM2
        assert np.abs(image[covered] - scene.truth_for(image, origin_um)[covered]).max() < 0.02
    assert 0.94 * len(centres) * FRAME_AREA_MM2 < mosaic.coverage_mm2 <= len(centres) * FRAME_AREA_MM2


def test_memory_follows_the_area_touched_not_the_bounding_box(scene):
    mosaic = Mosaic(UM_PER_PX)
    # A frame centred on the origin straddles the corner of four tiles.
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    assert mosaic.memory_bytes() == 4 * TILE_BYTES
    # Another 12.8 mm away (canvas pixels 7452-7652: inside tile 29 in x and y) adds one tile, where the bounding
    # box of the two would be 31 x 31 tiles, 240 MiB.
    far = (7552 * UM_PER_PX, 7552 * UM_PER_PX)
    mosaic.insert(scene.frame(far), MASK, far)
    assert mosaic.tile_keys == {(-1, -1), (0, -1), (-1, 0), (0, 0), (29, 29)}
    assert mosaic.memory_bytes() == 5 * TILE_BYTES
    blend = Mosaic(UM_PER_PX, mode=InsertMode.blend)
    blend.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    assert blend.memory_bytes() == 2 * 4 * TILE_BYTES  # sum and weight


def test_a_frame_reaching_a_tile_only_with_its_dark_corners_does_not_create_it(scene):
    mosaic = Mosaic(UM_PER_PX)
    # Frame pixel (0, 0) on canvas pixel (-10, -10): the square frame reaches into tiles x = -1 and y = -1, but
    # only the round bundle's corner region reaches tile (-1, -1), and that holds no bundle pixel.
    centre = ((-10 + 99.5) * UM_PER_PX, (-10 + 99.5) * UM_PER_PX)
    mosaic.insert(scene.frame(centre), MASK, centre)
    assert mosaic.tile_keys == {(0, 0), (-1, 0), (0, -1)}


def test_dead_leaf_newest_frame_overwrites():
    mosaic = Mosaic(UM_PER_PX, mode=InsertMode.dead_leaf, subpixel=False)
    mosaic.insert(np.where(MASK, 1.0, 0.0).astype(np.float32), MASK, (0.0, 0.0))
    mosaic.insert(np.where(MASK, 2.0, 0.0).astype(np.float32), MASK, (120.0, 0.0))
    image, (x0, y0), _ = mosaic.render()

    def at(x_um: float, y_um: float) -> float:
        return float(image[round((y_um - y0) / UM_PER_PX), round((x_um - x0) / UM_PER_PX)])

    assert at(-100.0, 0.0) == 1.0  # only the first frame
    assert at(60.0, 0.0) == 2.0  # both: the newest wins
    assert at(60.0, 0.0) == at(100.0, 0.0) == 2.0
    assert math.isnan(at(-100.0, 100.0))  # neither


def test_blend_averages_with_weights_falling_to_the_bundle_edge():
    mosaic = Mosaic(UM_PER_PX, mode=InsertMode.blend, subpixel=False, feather_px=20.0)
    mosaic.insert(np.where(MASK, 1.0, 0.0).astype(np.float32), MASK, (0.0, 0.0))
    mosaic.insert(np.where(MASK, 2.0, 0.0).astype(np.float32), MASK, (120.0, 0.0))
    image, (x0, y0), _ = mosaic.render()
    row = image[round(-y0 / UM_PER_PX)]

    def at(x_um: float) -> float:
        return float(row[round((x_um - x0) / UM_PER_PX)])

    assert at(-100.0) == pytest.approx(1.0)
    assert at(60.0) == pytest.approx(1.5)  # deep inside both bundles: equal weights
    assert 1.0 < at(5.0) < 1.2  # 4.4 um inside the second frame's edge: its weight is small
    assert 1.8 < at(115.0) < 2.0  # 4.4 um inside the first frame's edge
    profile = row[round((-20 - x0) / UM_PER_PX) : round((140 - x0) / UM_PER_PX)]
    assert np.all(np.diff(profile) >= -1e-6)  # a smooth ramp from 1 to 2, no seam


@pytest.mark.parametrize("mode", list(InsertMode))
def test_scene_reassembled_from_frames_at_known_positions_matches_it(scene, rng, mode):
    """60 frames at random sub-pixel positions over 0.6 x 0.6 mm.

    Measured RMS error (scene standard deviation 0.15): 0.0009 with sub-pixel placement in either mode; snapped to
    whole pixels 0.020 (dead_leaf) and 0.015 (blend, whose averaging hides part of the misplacement).
    """
    errors = {}
    for subpixel in (True, False):
        mosaic = Mosaic(UM_PER_PX, mode=mode, subpixel=subpixel)
        for centre in rng.uniform(-300.0, 300.0, (60, 2)):
            mosaic.insert(scene.frame(tuple(centre)), MASK, tuple(centre))
        errors[subpixel] = reassembly_error(mosaic, scene)
    assert errors[True] < 0.003
    assert errors[False] < 0.03
    assert errors[True] < 0.2 * errors[False]


def test_registration_and_mosaic_agree_on_sign_and_scale(scene, rng):
    """Register each frame against the previous one, integrate probe shifts, insert: the scene comes back."""
    registrar = Registrar()
    mosaic = Mosaic(UM_PER_PX)
    steps_um = [8.0 * np.array([math.cos(0.1 * k), math.sin(0.1 * k)]) for k in range(40)]
    truth = np.cumsum([np.zeros(2)] + steps_um, axis=0)
    position_um = np.zeros(2)
    previous = scene.frame((0.0, 0.0))
    mosaic.insert(previous, MASK, (0.0, 0.0), seq=0)
    for seq, (step, true_position) in enumerate(zip(steps_um, truth[1:]), start=1):
        current = scene.frame(tuple(true_position))
        predicted_px = tuple(step / UM_PER_PX + rng.normal(0, 1.0, 2))
        result = registrar.register(previous, current, MASK, predicted_px)
        assert result.accepted, result
        position_um = position_um + np.asarray(result.shift_px) * UM_PER_PX
        mosaic.insert(current, MASK, tuple(position_um), seq=seq)
        previous = current
    path = mosaic.path
    assert [p.seq for p in path] == list(range(41))
    assert np.abs(np.array([(p.x_um, p.y_um) for p in path]) - truth).max() < 0.1
    assert reassembly_error(mosaic, scene) < 0.01


def test_path_records_every_insertion_with_its_seq(scene):
    mosaic = Mosaic(UM_PER_PX)
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    mosaic.insert(scene.frame((5.0, -3.0)), MASK, (5.0, -3.0), seq=17)
    mosaic.insert(scene.frame((9.0, -4.0)), MASK, (9.0, -4.0))
    assert mosaic.path == (PathPoint(0, 0.0, 0.0), PathPoint(17, 5.0, -3.0), PathPoint(2, 9.0, -4.0))


def test_each_viewer_gets_the_tiles_changed_since_it_last_asked(scene):
    mosaic = Mosaic(UM_PER_PX)
    mosaic.set_display_range(0.0, 1.0)  # a fixed range: only insertions make tiles dirty here
    early = mosaic.register_viewer()
    assert mosaic.take_dirty(early) == set()
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    first_tiles = set(mosaic.tile_keys)
    assert mosaic.take_dirty(early) == first_tiles
    assert mosaic.take_dirty(early) == set()

    late = mosaic.register_viewer()
    far = (1000.0, 0.0)
    mosaic.insert(scene.frame(far), MASK, far)
    far_tiles = set(mosaic.tile_keys) - first_tiles
    assert far_tiles
    assert mosaic.take_dirty(early) == far_tiles
    assert mosaic.take_dirty(late) == first_tiles | far_tiles  # a new viewer gets every existing tile
    mosaic.unregister_viewer(late)
    with pytest.raises(KeyError, match="unknown viewer"):
        mosaic.take_dirty(late)


def test_display_scaling_is_shared_by_all_tiles_and_stable(rng):
    dim = np.where(MASK, 0.2 + 0.05 * rng.standard_normal(MASK.shape), 0).astype(np.float32)
    bright = np.where(MASK, 0.6 + 0.05 * rng.standard_normal(MASK.shape), 0).astype(np.float32)
    mosaic = Mosaic(UM_PER_PX)
    viewer = mosaic.register_viewer()
    mosaic.insert(dim, MASK, (0.0, 0.0))
    mosaic.insert(bright, MASK, (1000.0, 0.0))
    mosaic.take_dirty(viewer)
    low, high = mosaic.display_range
    assert low < 0.2 - 0.1 and high > 0.6 + 0.1  # covers both frames
    dim_tile, dim_origin = mosaic.tile_image((0, 0))
    bright_tile, _ = mosaic.tile_image((3, 0))
    assert dim_tile.dtype == np.uint8 and dim_tile.shape == (256, 256)
    assert dim_origin == (0.0, 0.0) and mosaic.tile_image((3, 0))[1] == pytest.approx((3 * 256 * UM_PER_PX, 0.0))
    # One scale for all tiles: the dim frame stays dim (per-tile normalisation would stretch both alike).
    assert np.mean(dim_tile[dim_tile > 0]) < 0.6 * np.mean(bright_tile[bright_tile > 0])
    # A tile is the same as that part of the whole rendered mosaic.
    whole, (x0, y0), _ = mosaic.render(as_uint8=True)
    gx0, gy0 = round(x0 / UM_PER_PX), round(y0 / UM_PER_PX)
    assert np.array_equal(whole[-gy0 : -gy0 + 50, -gx0 : -gx0 + 50], dim_tile[:50, :50])
    # More frames of the same kind leave the range, and so every streamed tile, unchanged.
    mosaic.insert(dim, MASK, (0.0, 600.0))
    assert mosaic.display_range == (low, high)
    assert np.array_equal(mosaic.tile_image((3, 0))[0], bright_tile)
    assert (3, 0) not in mosaic.take_dirty(viewer)
    # A much brighter frame widens the range: every tile is re-sent.
    mosaic.insert(bright * np.float32(2.0), MASK, (0.0, -600.0))
    assert mosaic.display_range[1] > 1.2
    assert mosaic.take_dirty(viewer) == set(mosaic.tile_keys)


def test_a_fixed_display_range_is_used_as_given(scene):
    mosaic = Mosaic(UM_PER_PX)
    mosaic.set_display_range(0.25, 0.75)
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    assert mosaic.display_range == (0.25, 0.75)
    image, _, _ = mosaic.render()
    display, _, _ = mosaic.render(as_uint8=True)
    covered = ~np.isnan(image)
    expected = np.clip(np.round((image[covered] - 0.25) / 0.5 * 255), 0, 255)
    assert np.abs(display[covered].astype(int) - expected).max() <= 1
    assert np.all(display[~covered] == 0)
    with pytest.raises(ValueError, match="low < high"):
        mosaic.set_display_range(1.0, 1.0)


def test_render_of_a_region_has_the_requested_origin_and_size(scene):
    mosaic = Mosaic(UM_PER_PX)
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    image, origin_um, um_per_px = mosaic.render((-12.0, -6.0, 12.0, 6.0))
    assert origin_um == pytest.approx((-12.0, -6.0))
    assert image.shape == (11, 21)
    assert np.abs(image - scene.truth_for(image, origin_um)).max() < 0.02
    outside, _, _ = mosaic.render((5000.0, 5000.0, 5100.0, 5100.0))
    assert np.all(np.isnan(outside))
    with pytest.raises(ValueError, match="no pixel centre"):
        mosaic.render((0.1, 0.1, 0.2, 0.2))
    with pytest.raises(ValueError, match="min <= max"):
        mosaic.render((10.0, 0.0, 0.0, 10.0))
    with pytest.raises(ValueError, match="empty"):
        Mosaic(UM_PER_PX).render()
    assert Mosaic(UM_PER_PX).bounds_um() is None


def test_capacity_limit_fails_loudly_without_a_partial_insert(scene):
    mosaic = Mosaic(UM_PER_PX, max_tiles=4)
    mosaic.insert(scene.frame((0.0, 0.0)), MASK, (0.0, 0.0))
    tiles, path = mosaic.tile_keys, mosaic.path
    with pytest.raises(MosaicCapacityError, match="max_tiles = 4"):
        mosaic.insert(scene.frame((5000.0, 0.0)), MASK, (5000.0, 0.0))
    assert mosaic.tile_keys == tiles and mosaic.path == path


def test_bad_arguments_are_refused_by_name(scene):
    with pytest.raises(ValueError, match="um_per_px"):
        Mosaic(0.0)
    with pytest.raises(ValueError, match="tile_px"):
        Mosaic(UM_PER_PX, tile_px=8)
    with pytest.raises(ValueError, match="mode must be one of"):
        Mosaic(UM_PER_PX, mode="overlay")
    assert Mosaic(UM_PER_PX, mode="blend").mode is InsertMode.blend
    with pytest.raises(ValueError, match="feather_px"):
        Mosaic(UM_PER_PX, feather_px=0.0)
    with pytest.raises(ValueError, match="max_tiles"):
        Mosaic(UM_PER_PX, max_tiles=0)
    mosaic = Mosaic(UM_PER_PX)
    frame = scene.frame((0.0, 0.0))
    with pytest.raises(ValueError, match="float32"):
        mosaic.insert(frame.astype(np.float64), MASK, (0.0, 0.0))
    with pytest.raises(ValueError, match="mask must be a bool"):
        mosaic.insert(frame, MASK[:100], (0.0, 0.0))
    with pytest.raises(ValueError, match="mask is empty"):
        mosaic.insert(frame, np.zeros_like(MASK), (0.0, 0.0))
    speck = np.zeros_like(MASK)
    speck[100:103, 100:103] = True
    with pytest.raises(ValueError, match="too small for sub-pixel"):
        mosaic.insert(frame, speck, (0.0, 0.0))
    with pytest.raises(ValueError, match="centre_um must be finite"):
        mosaic.insert(frame, MASK, (math.inf, 0.0))
    with pytest.raises(KeyError, match="no tile"):
        mosaic.tile_image((99, 99))


def test_frames_of_another_size_and_mask_are_accepted(rng):
    """The mosaic does not assume 200 px frames; a new mask is picked up when it changes."""
    mosaic = Mosaic(UM_PER_PX, subpixel=False)
    small = bundle_mask(64)
    mosaic.insert(np.where(small, 0.5, 0).astype(np.float32), small, (0.0, 0.0))
    assert mosaic.coverage_mm2 == pytest.approx(np.count_nonzero(small) * UM_PER_PX**2 * 1e-6)
    mosaic.insert(np.where(MASK, 0.5, 0).astype(np.float32), MASK, (1000.0, 0.0))
    both_px = np.count_nonzero(small) + np.count_nonzero(MASK)
    assert mosaic.coverage_mm2 == pytest.approx(both_px * UM_PER_PX**2 * 1e-6)
    assert cv2.countNonZero(np.uint8(~np.isnan(mosaic.render((-50, -50, 50, 50))[0]))) == np.count_nonzero(small)


@pytest.mark.parametrize("mode", list(InsertMode))
def test_holds_data_at_tells_the_imaged_disc_from_the_empty_canvas_around_it(rng, mode):
    """Where a laser target may go: inside the inserted frame's bundle, not beyond its rim nor on a tile never made."""
    mosaic = Mosaic(UM_PER_PX, mode=mode)
    mosaic.insert(PlaneWaveScene(rng).frame((0.0, 0.0)), MASK, (0.0, 0.0))
    radius_um = FRAME_PX / 2.0 * UM_PER_PX
    assert mosaic.holds_data_at(0.0, 0.0)
    assert mosaic.holds_data_at(0.8 * radius_um, 0.0)
    assert mosaic.holds_data_at(0.0, -0.8 * radius_um)
    assert not mosaic.holds_data_at(0.8 * radius_um, 0.8 * radius_um)  # a corner of the frame, outside the bundle
    assert not mosaic.holds_data_at(1.2 * radius_um, 0.0)
    assert not mosaic.holds_data_at(5000.0, -5000.0)  # no tile there at all
