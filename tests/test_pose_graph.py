"""The pose graph, the overlap registration and the seam metric, on cases whose truth is known exactly.

A chain of nodes along a two-turn spiral is given noisy chain constraints (so it drifts, as a keyframe chain does)
and turn-to-turn constraints; the solved positions must be closer to the truth than the chain's, a wrong
constraint must not bend the solution, and the windowed solve must leave the nodes outside its window alone.
Frames for the overlap registration and the seams are cut from one smooth random texture at known offsets.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.mosaic_seams import overlapping_pairs, seam_figures
from engine.overlap_registration import KeyframeIndex, OverlapRegistrar, shift_covariance_px2
from engine.pose_graph import ConstraintKind, PoseGraph

CHAIN_SIGMA_UM = 0.3
OVERLAP_SIGMA_UM = 0.3
FRAME_PX = 200


def spiral_truth(nodes: int = 240, step_um: float = 29.0, pitch_um: float = 160.0) -> np.ndarray:
    """Points step_um apart along an Archimedean spiral of the given pitch, from its centre."""
    theta, points = 2.0, []
    for _ in range(nodes):
        radius = pitch_um * theta / (2 * np.pi)
        points.append((radius * np.cos(theta), radius * np.sin(theta)))
        theta += step_um / max(radius, 1.0)
    truth = np.array(points)
    return truth - truth[0]


def chain_graph(truth: np.ndarray, rng: np.random.Generator) -> PoseGraph:
    """Nodes initialised by integrating the noisy chain constraints (the live track), chain constraints added."""
    graph = PoseGraph(iterations=6)
    steps = np.diff(truth, axis=0) + rng.normal(0.0, CHAIN_SIGMA_UM, (len(truth) - 1, 2))
    graph.add_node(truth[0])
    for k, step in enumerate(steps):
        graph.add_node(graph.position_um(k) + step)
        graph.add_constraint(k, k + 1, step, np.eye(2) * CHAIN_SIGMA_UM**2, ConstraintKind.chain)
    return graph


def add_turn_constraints(graph: PoseGraph, truth: np.ndarray, rng: np.random.Generator) -> int:
    """An overlap constraint from each node to the nearest node at least 10 nodes earlier within 180 um."""
    added = 0
    for j in range(len(truth)):
        earlier = truth[: max(j - 10, 0)]
        if not len(earlier):
            continue
        distances = np.linalg.norm(earlier - truth[j], axis=1)
        i = int(np.argmin(distances))
        if distances[i] < 180.0:
            offset = truth[j] - truth[i] + rng.normal(0.0, OVERLAP_SIGMA_UM, 2)
            graph.add_constraint(i, j, offset, np.eye(2) * OVERLAP_SIGMA_UM**2, ConstraintKind.overlap)
            added += 1
    return added


def max_error_um(graph: PoseGraph, truth: np.ndarray) -> float:
    return float(np.linalg.norm(graph.positions_um() - truth, axis=1).max())


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12)


def test_turn_to_turn_constraints_remove_most_of_the_chains_drift(rng: np.random.Generator) -> None:
    truth = spiral_truth()
    graph = chain_graph(truth, rng)
    chain_error = max_error_um(graph, truth)
    assert add_turn_constraints(graph, truth, rng) > 150
    report = graph.solve()
    solved_error = max_error_um(graph, truth)
    # 239 steps of 0.3 um per axis random-walk to several um; tied to the turn before, the error stays near the
    # error of a few constraints.
    assert chain_error > 3.0
    assert solved_error < 0.4 * chain_error
    assert solved_error < 2.0
    assert report.free_nodes == len(truth) - 1 and report.downweighted == 0
    assert graph.positions_um()[0].tolist() == pytest.approx(truth[0].tolist())


def test_a_wrong_overlap_constraint_is_downweighted_and_does_not_bend_the_scan(rng: np.random.Generator) -> None:
    truth = spiral_truth()
    clean = chain_graph(truth, np.random.default_rng(5))
    add_turn_constraints(clean, truth, np.random.default_rng(6))
    clean.solve()
    graph = chain_graph(truth, np.random.default_rng(5))
    add_turn_constraints(graph, truth, np.random.default_rng(6))
    # One period off on a repetitive texture: 40 um, over a hundred standard deviations.
    wrong = graph.add_constraint(
        60, 200, truth[200] - truth[60] + (40.0, 0.0), np.eye(2) * OVERLAP_SIGMA_UM**2, ConstraintKind.overlap
    )
    report = graph.solve()
    assert graph.weights()[wrong] < 0.01
    assert report.downweighted >= 1
    moved = np.linalg.norm(graph.positions_um() - clean.positions_um(), axis=1)
    assert moved.max() < 0.5


def test_the_window_solve_moves_only_the_last_nodes_and_uses_only_their_constraints(rng: np.random.Generator) -> None:
    truth = spiral_truth()
    graph = chain_graph(truth, rng)
    add_turn_constraints(graph, truth, rng)
    before = graph.positions_um()
    report = graph.solve(window_nodes=30)
    after = graph.positions_um()
    assert np.array_equal(after[:-30], before[:-30])
    assert report.free_nodes == 30
    # The window's constraints: its 30 chain constraints (one reaching back into the held part) and about one
    # overlap each, not the whole graph's.
    assert report.constraints <= 2 * 30 + 2
    assert (
        np.linalg.norm(after[-30:] - truth[-30:], axis=1).max()
        < np.linalg.norm(before[-30:] - truth[-30:], axis=1).max()
    )


def test_bad_constraints_are_refused_with_what_is_wrong() -> None:
    graph = PoseGraph()
    graph.add_node((0.0, 0.0))
    graph.add_node((1.0, 0.0))
    with pytest.raises(ValueError, match="two different nodes"):
        graph.add_constraint(0, 2, (1.0, 0.0), np.eye(2), ConstraintKind.chain)
    with pytest.raises(ValueError, match="positive definite"):
        graph.add_constraint(0, 1, (1.0, 0.0), np.diag([1.0, -1.0]), ConstraintKind.chain)
    with pytest.raises(ValueError, match="finite"):
        graph.add_constraint(0, 1, (np.nan, 0.0), np.eye(2), ConstraintKind.chain)
    with pytest.raises(ValueError, match="cauchy_scale"):
        PoseGraph(cauchy_scale=0.0)


# ------------------------------------------------------------------------------------------- overlap registration


def texture(rng: np.random.Generator, size: int = 900) -> np.ndarray:
    noise = rng.random((size, size)).astype(np.float32)
    return (cv2.GaussianBlur(noise, (0, 0), 2.0) - 0.5) * 400.0 + 50.0


def bundle_mask() -> np.ndarray:
    centre = (FRAME_PX - 1) / 2.0
    rows, cols = np.mgrid[:FRAME_PX, :FRAME_PX]
    return (cols - centre) ** 2 + (rows - centre) ** 2 <= 98.0**2


def frame_at(scene: np.ndarray, centre_px: np.ndarray, rng: np.random.Generator, noise: float = 0.5) -> np.ndarray:
    """The frame centred at centre_px of the scene (sub-pixel, bilinear), masked, with noise."""
    half = (FRAME_PX - 1) / 2.0
    move = np.array([[1.0, 0.0, centre_px[0] - half], [0.0, 1.0, centre_px[1] - half]])
    frame = cv2.warpAffine(scene, move, (FRAME_PX, FRAME_PX), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    frame = frame + rng.normal(0.0, noise, frame.shape).astype(np.float32)
    return np.where(bundle_mask(), frame, 0.0).astype(np.float32)


@pytest.fixture
def overlaps() -> OverlapRegistrar:
    return OverlapRegistrar(
        bundle_mask(),
        search_radius_px=6,
        min_template_px=24,
        max_template_px=75,
        min_quality=0.6,
        min_contrast=0.03,
        floor_px=0.05,
    )


@pytest.mark.parametrize("offset", [(133.0, 0.0), (0.0, -133.0), (-94.0, 94.0), (60.3, 101.7)])
def test_frames_a_spiral_pitch_apart_are_registered_to_a_tenth_of_a_pixel(
    overlaps: OverlapRegistrar, rng: np.random.Generator, offset: tuple[float, float]
) -> None:
    scene = texture(rng)
    older_centre = np.array([450.0, 450.0])
    true_offset = np.array(offset)
    older = frame_at(scene, older_centre, rng)
    newer = frame_at(scene, older_centre + true_offset, rng)
    # The estimate the pose graph has is a few pixels off: the search covers it.
    measured = overlaps.register(older, newer, true_offset + (3.0, -4.0))
    assert measured is not None
    assert np.hypot(*(np.array(measured.offset_px) - true_offset)) < 0.1
    assert measured.quality > 0.95 and measured.template_area_px >= 24 * 24
    # The stated uncertainty is small for this texture and noise, and at least the floor.
    sigmas = np.sqrt(np.linalg.eigvalsh(measured.covariance_px2))
    assert 0.05 <= sigmas.min() and sigmas.max() < 0.2


def test_no_measurement_where_the_frames_cannot_overlap_enough_or_the_estimate_is_far_off(
    overlaps: OverlapRegistrar, rng: np.random.Generator
) -> None:
    scene = texture(rng)
    older = frame_at(scene, np.array([450.0, 450.0]), rng)
    far = frame_at(scene, np.array([450.0 + 170.0, 450.0]), rng)
    assert overlaps.register(older, far, np.array([170.0, 0.0])) is None
    assert overlaps.reach_px() < 170.0
    newer = frame_at(scene, np.array([450.0 + 120.0, 450.0]), rng)
    # 20 px off, beyond the 6 px search: the peak is on the search border (or weak), never a wrong shift.
    wrong = overlaps.register(older, newer, np.array([140.0, 0.0]))
    assert wrong is None or np.hypot(wrong.offset_px[0] - 120.0, wrong.offset_px[1]) < 0.2


def test_a_straight_edge_is_uncertain_along_it_and_certain_across() -> None:
    template = np.zeros((40, 40), np.float32)
    template[:, 20:] = 100.0
    template = cv2.GaussianBlur(template, (0, 0), 1.5) + np.float32(10.0)
    covariance = shift_covariance_px2(template, 0.95, 0.05)
    # The edge is vertical: x (across) is determined, y (along) is not.
    assert covariance[1, 1] > 1e4 * covariance[0, 0]
    assert covariance[0, 0] < 0.05


def test_the_spatial_index_finds_the_nodes_near_a_position_and_follows_moves() -> None:
    index = KeyframeIndex(cell_um=100.0)
    index.place(0, np.array([0.0, 0.0]))
    index.place(1, np.array([150.0, 0.0]))
    index.place(2, np.array([900.0, 900.0]))
    assert set(index.near(np.array([10.0, 10.0]), 160.0)) == {0, 1}
    index.place(2, np.array([50.0, -50.0]))
    assert set(index.near(np.array([10.0, 10.0]), 160.0)) == {0, 1, 2}
    assert index.near(np.array([900.0, 900.0]), 50.0) == []


# --------------------------------------------------------------------------------------------------- seam metric


def test_seams_grow_with_the_placement_error_and_vanish_at_the_true_positions(rng: np.random.Generator) -> None:
    scene = texture(rng)
    truth_px = np.array([[300.0, 300.0], [400.0, 300.0], [350.0, 380.0], [300.0, 420.0]])
    frames = [frame_at(scene, centre, rng, noise=0.0) for centre in truth_px]
    mask = bundle_mask()
    um_per_px = 1.2
    truth_um = (truth_px - truth_px[0]) * um_per_px
    pairs = overlapping_pairs(truth_um, um_per_px, FRAME_PX, min_gap=1)
    assert pairs == [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)]
    exact = seam_figures(frames, mask, truth_um, um_per_px, pairs)
    one_off = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [2.4, 0.0]])  # the last frame 2 px off
    off = seam_figures(frames, mask, truth_um + one_off, um_per_px, pairs)
    further = seam_figures(frames, mask, truth_um + 2 * one_off, um_per_px, pairs)
    assert exact.relative_difference < 0.02
    assert off.mean_abs_difference > 5 * exact.mean_abs_difference
    assert further.mean_abs_difference > off.mean_abs_difference
