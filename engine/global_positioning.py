"""Globally consistent keyframe positions for one track: the pose graph fed while scanning, solved in full at the end.

The mosaicker tells this part about every keyframe (with the registration that placed it against the keyframe
before: a chain constraint), every re-anchoring (a bridge constraint, as uncertain as the motion that bridged the
gap), and every frame (which keyframe it was measured from, and how far from it). Each new keyframe is registered
against the earlier keyframes that overlap it but are not its chain neighbours (engine.overlap_registration; found
with a spatial index over the keyframes' current estimates), and each such shift is an overlap constraint.

While scanning, every solve_every_keyframes keyframes that brought new overlap constraints, the last window_keyframes
keyframes are re-solved with the older ones held (engine.pose_graph): the cost is bounded by the window, whatever
the scan's length, and the correction of the newest keyframe is handed back so the live estimate follows. When the
scan ends, refine() solves every keyframe; every frame's refined position is its keyframe's refined position plus the
offset it was measured at, and compose() puts the keyframes' images into a mosaic at either the refined or the live
positions.

Memory: every keyframe's working image is kept (160 KB at 200 px; about 240 keyframes for a 1.1 mm spiral, 38 MB;
a minute of scanning at 1 mm/s, 2000 keyframes, 320 MB); max_keyframes bounds it, after which new keyframes are no
longer registered against overlaps (the chain goes on as before) and a warning says so. Each scan starts a graph of
its own (restarted()), so a session's memory is that of its longest scan, not of all its scans.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from engine.mosaic import InsertMode, Mosaic
from engine.overlap_registration import KeyframeIndex, OverlapRegistrar
from engine.pose_graph import ConstraintKind, PoseGraph, SolveReport

log = logging.getLogger(__name__)


class GlobalPositioningConfig(BaseModel):
    """Settings of the pose graph and of the overlap registration (working pixels unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    overlap_search_radius_px: int = Field(
        6, ge=2, le=60, description="search around the estimated offset of an overlapping pair: the drift allowed"
    )
    min_overlap_template_px: int = Field(24, ge=8, le=200, description="smallest side of an overlap template")
    max_overlap_template_px: int = Field(75, ge=8, le=400)
    overlap_min_quality: float = Field(0.6, gt=0, lt=1, description="NCC peak below which an overlap is not used")
    overlap_min_contrast: float = Field(0.03, ge=0, description="template std / mean below which it is not tried")
    max_overlap_pairs: int = Field(1, ge=1, le=50, description="overlapping keyframes registered per new keyframe")
    overlap_every_keyframes: int = Field(
        2, ge=1, le=1000, description="register overlaps for every n-th keyframe only (their cost per frame)"
    )
    chain_exclusion_keyframes: int = Field(
        8, ge=1, le=10_000, description="the last keyframes (chain neighbours) that are not overlap candidates"
    )
    window_keyframes: int = Field(48, ge=2, le=10_000, description="keyframes re-solved while scanning")
    solve_every_keyframes: int = Field(8, ge=1, le=10_000)
    shift_floor_px: float = Field(0.05, gt=0, le=10, description="standard deviation added to every measured shift")
    bridge_sigma_um: float = Field(30.0, gt=0, description="uncertainty of a gap bridged by the commanded motion")
    relocalised_sigma_um: float = Field(2.0, gt=0, description="uncertainty of a frame relocated on the mosaic")
    cauchy_scale: float = Field(3.0, gt=0, le=100, description="robust loss scale, in standard deviations")
    final_iterations: int = Field(6, ge=1, le=100)
    window_iterations: int = Field(1, ge=1, le=100)
    max_keyframes: int = Field(2000, ge=1)


class KeyframePositions(str, Enum):
    """Which positions of the keyframes: solved (refined), as the live track had them when each was made (with the
    windowed solve's corrections so far), or integrated from the chain's own measurements alone (no overlap at all:
    what the keyframe chain without global positioning gives)."""

    refined = "refined"
    live = "live"
    chain = "chain"


@dataclass(frozen=True, slots=True)
class _FrameAnchor:
    seq: int
    node: int
    offset_um: tuple[float, float]


class GlobalPositioning:
    """The pose graph of one track (see the module docstring); not thread-safe, like the mosaicker that owns it."""

    def __init__(self, config: GlobalPositioningConfig, mask: np.ndarray, um_per_px: float) -> None:
        self.config = config
        self.um_per_px = float(um_per_px)
        self._mask = mask.copy()
        self._overlaps = OverlapRegistrar(
            mask,
            search_radius_px=config.overlap_search_radius_px,
            min_template_px=config.min_overlap_template_px,
            max_template_px=config.max_overlap_template_px,
            min_quality=config.overlap_min_quality,
            min_contrast=config.overlap_min_contrast,
            floor_px=config.shift_floor_px,
        )
        self._reach_um = self._overlaps.reach_px() * self.um_per_px
        self.graph = PoseGraph(cauchy_scale=config.cauchy_scale, iterations=config.window_iterations)
        self._index = KeyframeIndex(max(self._reach_um, self.um_per_px))
        self._images: list[np.ndarray] = []
        self._canvas: list[int | None] = []  # per kept image, the mosaic (canvas number) it went into, if any
        self._live_um: list[np.ndarray] = []
        self._chain_um: list[np.ndarray] = []  # per node, its position integrated from chain and bridge offsets
        self._frames: list[_FrameAnchor] = []
        self._node: int | None = None
        self._keyframes_since_solve = 0
        self._overlaps_since_solve = 0
        self._refined: tuple[tuple[int, int], SolveReport] | None = None  # (nodes, constraints) solved, report

    @property
    def mask(self) -> np.ndarray:
        """The bundle mask of the keyframes' images."""
        return self._mask

    @property
    def overlap_constraints(self) -> int:
        return sum(kind is ConstraintKind.overlap for kind in self.graph.kinds())

    @property
    def node(self) -> int | None:
        """The keyframe node that new frames are measured from."""
        return self._node

    def anchor(
        self, image: np.ndarray, position_um: np.ndarray, canvas: int | None, sigma_um: float | None = None
    ) -> None:
        """A keyframe placed without a registration to the last one: the first, or after a gap, relocated or bridged.

        canvas: the number of the mosaic the frame went into (None when it only tracked the probe).
        sigma_um: the uncertainty of its offset from the current keyframe (None for the first: it fixes the origin).
        """
        previous = self._node
        node = self._add_node(image, position_um, canvas)
        if previous is not None and sigma_um is not None:
            offset = np.asarray(position_um, dtype=float) - self.graph.position_um(previous)
            self.graph.add_constraint(previous, node, offset, np.eye(2) * sigma_um**2, ConstraintKind.bridge)
            self._chain_um[node] = self._chain_um[previous] + offset
        self._node = node

    def restarted(self, keyframe_image: np.ndarray, canvas: int | None) -> GlobalPositioning:
        """A graph of its own for a new scan, holding only the keyframe the track stands on (keyframe_image, at its
        solved position) as its first anchor: a session's graph kept every scan's keyframes, some 10 MB a scan,
        with nothing reading the older scans' once they were refined and archived."""
        fresh = GlobalPositioning(self.config, self._mask, self.um_per_px)
        if self._node is not None:
            fresh.anchor(keyframe_image, self.graph.position_um(self._node), canvas)
        return fresh

    def keyframe(
        self, image: np.ndarray, position_um: np.ndarray, covariance_px2: np.ndarray, canvas: int | None
    ) -> np.ndarray:
        """A new keyframe registered from the current one; returns the correction (um) of the live estimate."""
        previous = self._node
        if previous is None:
            raise ValueError("keyframe() before the first anchor()")
        node = self._add_node(image, position_um, canvas)
        offset = np.asarray(position_um, dtype=float) - self.graph.position_um(previous)
        self.graph.add_constraint(
            previous, node, offset, np.asarray(covariance_px2) * self.um_per_px**2, ConstraintKind.chain
        )
        self._chain_um[node] = self._chain_um[previous] + offset
        self._node = node
        if len(self._images) > self.config.max_keyframes:
            return np.zeros(2)
        if node % self.config.overlap_every_keyframes == 0:
            self._overlaps_since_solve += self._register_overlaps(node, image)
        else:
            self._index.place(node, self.graph.position_um(node))
        self._keyframes_since_solve += 1
        if self._keyframes_since_solve < self.config.solve_every_keyframes or not self._overlaps_since_solve:
            return np.zeros(2)
        before = self.graph.position_um(node)
        self.graph.solve(window_nodes=self.config.window_keyframes)
        self._keyframes_since_solve = self._overlaps_since_solve = 0
        first = max(0, self.graph.nodes - self.config.window_keyframes)
        for moved, position in enumerate(self.graph.positions_um(first), start=first):
            self._index.place(moved, position)
        return self.graph.position_um(node) - before

    def record(self, seq: int, position_um: np.ndarray) -> None:
        """A frame's position (live, um), kept as an offset from the current keyframe node."""
        if self._node is None:
            return
        offset = np.asarray(position_um, dtype=float) - self.graph.position_um(self._node)
        self._frames.append(_FrameAnchor(seq, self._node, (float(offset[0]), float(offset[1]))))

    def refine(self) -> SolveReport:
        """Solve every keyframe (again only if keyframes or constraints were added since the last time)."""
        size = (self.graph.nodes, self.graph.constraints)
        if self._refined is None or self._refined[0] != size:
            self.graph.iterations = self.config.final_iterations
            report = self.graph.solve()
            self.graph.iterations = self.config.window_iterations
            self._refined = (size, report)
        return self._refined[1]

    def refined_positions_um(self) -> dict[int, tuple[float, float]]:
        """Every recorded frame's position after refine(): its keyframe's solved position plus its offset."""
        positions = self.graph.positions_um()
        return {
            f.seq: (float(positions[f.node, 0] + f.offset_um[0]), float(positions[f.node, 1] + f.offset_um[1]))
            for f in self._frames
        }

    def keyframe_images(self) -> list[np.ndarray]:
        return list(self._images)

    def keyframe_positions_um(self, which: KeyframePositions) -> np.ndarray:
        """(keyframes, 2) positions of the kind asked for (KeyframePositions)."""
        if which is KeyframePositions.refined:
            return self.graph.positions_um()
        return np.array(self._live_um if which is KeyframePositions.live else self._chain_um).reshape(-1, 2)

    def compose(
        self, which: KeyframePositions, tile_px: int, mode: InsertMode, canvas: int | None = None
    ) -> Mosaic | None:
        """A mosaic of the keyframes' images at positions `which`, in keyframe order: those that went into mosaic
        number `canvas`, or into any mosaic; None when there is none."""
        positions = self.keyframe_positions_um(which)
        nodes = [
            k for k in range(len(self._images)) if self._canvas[k] is not None and canvas in (None, self._canvas[k])
        ]
        if not nodes:
            return None
        mosaic = Mosaic(self.um_per_px, tile_px=tile_px, mode=mode)
        for node in nodes:
            mosaic.insert(self._images[node], self._mask, (float(positions[node, 0]), float(positions[node, 1])), node)
        return mosaic

    def _add_node(self, image: np.ndarray, position_um: np.ndarray, canvas: int | None) -> int:
        node = self.graph.add_node(position_um)
        self._live_um.append(np.asarray(position_um, dtype=float).copy())
        self._chain_um.append(np.asarray(position_um, dtype=float).copy())  # replaced by the integrated offsets
        if len(self._images) < self.config.max_keyframes:
            self._images.append(image.copy())
            self._canvas.append(canvas)
        elif node == self.config.max_keyframes:
            log.warning("%d keyframes kept: later ones are not registered against overlaps", len(self._images))
        return node

    def _register_overlaps(self, node: int, image: np.ndarray) -> int:
        """Overlap constraints from the new keyframe to earlier non-neighbouring ones; how many were added."""
        position = self.graph.position_um(node)
        newest_candidate = node - self.config.chain_exclusion_keyframes
        candidates = [c for c in self._index.near(position, self._reach_um) if c <= newest_candidate]
        self._index.place(node, position)
        if not candidates:
            return 0
        positions = self.graph.positions_of(candidates)
        distances = np.linalg.norm(positions - position, axis=1)
        added = 0
        for rank in np.argsort(distances):
            if distances[rank] > self._reach_um or added >= self.config.max_overlap_pairs:
                break
            older = candidates[int(rank)]
            if older >= len(self._images):
                continue
            predicted_px = (position - positions[int(rank)]) / self.um_per_px
            measured = self._overlaps.register(self._images[older], image, predicted_px)
            if measured is None:
                continue
            self.graph.add_constraint(
                older,
                node,
                np.asarray(measured.offset_px) * self.um_per_px,
                measured.covariance_px2 * self.um_per_px**2,
                ConstraintKind.overlap,
            )
            added += 1
        return added
