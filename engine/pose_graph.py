"""Keyframe poses and every measured shift between them, solved for the globally most consistent positions.

The keyframe chain alone integrates one registration error per keyframe, so the position random-walks along the
scan and a spiral's turn does not quite meet the turn before it (the mosaic shows seams, or a gap). Vercauteren et
al. (Medical Image Analysis 10(5), 2006) position every frame from all overlapping pairs instead of only
consecutive ones; this is that global positioning for the keyframes: each node is a keyframe's 2-D position in the
mosaic frame (um), each constraint a measured displacement between two nodes with its covariance (chain
registrations, turn-to-turn overlaps, bridges across gaps), and the positions minimise the sum of squared
Mahalanobis residuals.

Translations only: the probe does not rotate on the tissue during a scan (phi is fixed by the probe's mounting and
calibrated once; the registration is translational, and its peaks stay round on every corpus texture), so a
rotation per node would add unknowns the measurements do not determine.

Robustness: the weights are re-computed from the residuals (iteratively re-weighted least squares with a Cauchy
loss of scale cauchy_scale, in standard deviations), so a wrong overlap registration (a repetitive texture matched
one period off) is pulled in by a bounded force instead of bending the whole scan towards it.

Cost: the problem is linear in the positions; each re-weighting is one sparse solve. solve(window_nodes=W) frees only
the last W nodes (the rest are held where they are), so its cost is bounded by W and the number of constraints per
node whatever the length of the scan: the incremental solve run while scanning. solve() frees every node but the
first (which fixes the mosaic's origin): the full solve when the scan ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

_REGULARISATION = 1e-9
"""Added to the normal equations' diagonal (per um^-2) so that a node held only by down-weighted constraints stays
solvable; negligible against any real constraint's information."""


class ConstraintKind(str, Enum):
    """Where a constraint came from (for reports; the solver treats them alike)."""

    chain = "chain"
    overlap = "overlap"
    bridge = "bridge"


@dataclass(frozen=True, slots=True)
class SolveReport:
    """What one solve did: free nodes, constraints used, the largest correction (um) and the down-weighted ones."""

    free_nodes: int
    constraints: int
    max_correction_um: float
    downweighted: int


class PoseGraph:
    """Nodes (2-D positions, um) and constraints (measured offsets with covariances); not thread-safe."""

    def __init__(self, cauchy_scale: float = 3.0, iterations: int = 3) -> None:
        if not (math.isfinite(cauchy_scale) and cauchy_scale > 0):
            raise ValueError(f"cauchy_scale must be a positive number, got {cauchy_scale!r}")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
        self.cauchy_scale = float(cauchy_scale)
        self.iterations = iterations
        self._positions = np.zeros((0, 2))
        self._first: list[int] = []
        self._second: list[int] = []
        self._offsets: list[np.ndarray] = []
        self._information: list[np.ndarray] = []
        self._kinds: list[ConstraintKind] = []
        self._weights = np.ones(0)

    @property
    def nodes(self) -> int:
        return len(self._positions)

    @property
    def constraints(self) -> int:
        return len(self._first)

    def kinds(self) -> list[ConstraintKind]:
        return list(self._kinds)

    def position_um(self, node: int) -> np.ndarray:
        return self._positions[node].copy()

    def positions_um(self) -> np.ndarray:
        """(nodes, 2) positions, a copy."""
        return self._positions.copy()

    def weights(self) -> np.ndarray:
        """The robust weight (0..1) of each constraint after the last solve that used it (1 before)."""
        return self._weights.copy()

    def add_node(self, position_um: np.ndarray | tuple[float, float]) -> int:
        """A new node at its initial estimate; returns its index."""
        position = np.asarray(position_um, dtype=float).reshape(2)
        if not np.isfinite(position).all():
            raise ValueError(f"position_um must be finite, got {position_um!r}")
        self._positions = np.vstack([self._positions, position])
        return len(self._positions) - 1

    def add_constraint(
        self,
        first: int,
        second: int,
        offset_um: np.ndarray | tuple[float, float],
        covariance_um2: np.ndarray,
        kind: ConstraintKind,
    ) -> int:
        """Measured position of `second` minus position of `first` (um) with its 2 x 2 covariance (um^2)."""
        n = self.nodes
        if not (0 <= first < n and 0 <= second < n and first != second):
            raise ValueError(f"constraint nodes must be two different nodes of 0..{n - 1}, got {first}, {second}")
        offset = np.asarray(offset_um, dtype=float).reshape(2)
        covariance = np.asarray(covariance_um2, dtype=float)
        if covariance.shape != (2, 2) or not np.isfinite(covariance).all() or not np.isfinite(offset).all():
            raise ValueError("offset_um must be 2 finite values and covariance_um2 a finite 2 x 2 matrix")
        if not np.allclose(covariance, covariance.T) or np.linalg.eigvalsh(covariance)[0] <= 0:
            raise ValueError(f"covariance_um2 must be symmetric positive definite, got {covariance.tolist()}")
        self._first.append(first)
        self._second.append(second)
        self._offsets.append(offset)
        self._information.append(np.linalg.inv(covariance))
        self._kinds.append(kind)
        self._weights = np.append(self._weights, 1.0)
        return len(self._first) - 1

    def residuals_sigma(self) -> np.ndarray:
        """Each constraint's Mahalanobis residual (in standard deviations) at the current positions."""
        if not self._first:
            return np.zeros(0)
        first, second = np.asarray(self._first), np.asarray(self._second)
        residual = self._positions[second] - self._positions[first] - np.asarray(self._offsets)
        information = np.asarray(self._information)
        return np.sqrt(np.einsum("ei,eij,ej->e", residual, information, residual))

    def solve(self, window_nodes: int | None = None) -> SolveReport:
        """Move the free nodes (the last window_nodes, or all but node 0) to the robust least-squares positions."""
        n = self.nodes
        free_from = 1 if window_nodes is None else max(1, n - window_nodes)
        free = n - free_from
        if free <= 0 or not self._first:
            return SolveReport(0, 0, 0.0, 0)
        first_all, second_all = np.asarray(self._first), np.asarray(self._second)
        used = np.flatnonzero(np.maximum(first_all, second_all) >= free_from)
        first, second = first_all[used], second_all[used]
        offsets = np.asarray(self._offsets)[used]
        information = np.asarray(self._information)[used]
        before = self._positions[free_from:].copy()
        weights = np.ones(len(used))
        for _ in range(self.iterations):
            residual = self._positions[second] - self._positions[first] - offsets
            squared = np.einsum("ei,eij,ej->e", residual, information, residual)
            weights = 1.0 / (1.0 + squared / self.cauchy_scale**2)
            step = self._step(first - free_from, second - free_from, residual, weights[:, None, None] * information, free)
            self._positions[free_from:] += step
        self._weights[used] = weights
        correction = np.linalg.norm(self._positions[free_from:] - before, axis=1)
        return SolveReport(free, len(used), float(correction.max()), int(np.count_nonzero(weights < 0.5)))

    @staticmethod
    def _step(
        first: np.ndarray, second: np.ndarray, residual: np.ndarray, information: np.ndarray, free: int
    ) -> np.ndarray:
        """The Gauss-Newton step of the free nodes (indices >= 0; fixed ones are negative), one sparse solve."""
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        values: list[np.ndarray] = []
        gradient = np.zeros(2 * free)
        block_r = np.array([0, 0, 1, 1])
        block_c = np.array([0, 1, 0, 1])
        pulls = np.einsum("eij,ej->ei", information, residual)
        for a, b, sign in ((second, second, 1.0), (first, first, 1.0), (first, second, -1.0), (second, first, -1.0)):
            keep = (a >= 0) & (b >= 0)
            rows.append((2 * a[keep, None] + block_r).ravel())
            cols.append((2 * b[keep, None] + block_c).ravel())
            values.append(sign * information[keep].reshape(-1, 4).ravel())
        for nodes, sign in ((second, 1.0), (first, -1.0)):
            keep = nodes >= 0
            np.add.at(gradient, 2 * nodes[keep], sign * pulls[keep, 0])
            np.add.at(gradient, 2 * nodes[keep] + 1, sign * pulls[keep, 1])
        diagonal = np.arange(2 * free)
        hessian = scipy.sparse.csc_matrix(
            (
                np.concatenate([*values, np.full(2 * free, _REGULARISATION)]),
                (np.concatenate([*rows, diagonal]), np.concatenate([*cols, diagonal])),
            ),
            shape=(2 * free, 2 * free),
        )
        step = scipy.sparse.linalg.spsolve(hessian, -gradient)
        return np.asarray(step).reshape(free, 2)
