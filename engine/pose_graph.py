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

    DENSE_UNKNOWNS = 256
    """Systems up to this many unknowns are solved dense (faster than a sparse factorisation at that size)."""

    def __init__(self, cauchy_scale: float = 3.0, iterations: int = 3) -> None:
        if not (math.isfinite(cauchy_scale) and cauchy_scale > 0):
            raise ValueError(f"cauchy_scale must be a positive number, got {cauchy_scale!r}")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")
        self.cauchy_scale = float(cauchy_scale)
        self.iterations = iterations
        self._nodes = 0
        self._positions = np.zeros((64, 2))
        self._edges = 0
        self._ends = np.zeros((64, 2), dtype=np.int64)  # (first, second) of each constraint
        self._offsets = np.zeros((64, 2))
        self._information = np.zeros((64, 2, 2))
        self._weights = np.zeros(64)
        self._kinds: list[ConstraintKind] = []
        self._incident: list[list[int]] = []  # per node, the constraints that touch it

    @property
    def nodes(self) -> int:
        return self._nodes

    @property
    def constraints(self) -> int:
        return self._edges

    def kinds(self) -> list[ConstraintKind]:
        return list(self._kinds)

    def position_um(self, node: int) -> np.ndarray:
        if not 0 <= node < self._nodes:
            raise IndexError(f"node {node} not in 0..{self._nodes - 1}")
        return self._positions[node].copy()

    def positions_um(self, first: int = 0) -> np.ndarray:
        """(nodes - first, 2) positions of nodes first.. (all by default), a copy."""
        return self._positions[first : self._nodes].copy()

    def positions_of(self, nodes: list[int]) -> np.ndarray:
        """(len(nodes), 2) positions of the given nodes, a copy."""
        return self._positions[np.asarray(nodes, dtype=np.int64)]

    def weights(self) -> np.ndarray:
        """The robust weight (0..1) of each constraint after the last solve that used it (1 before)."""
        return self._weights[: self._edges].copy()

    def add_node(self, position_um: np.ndarray | tuple[float, float]) -> int:
        """A new node at its initial estimate; returns its index."""
        position = np.asarray(position_um, dtype=float).reshape(2)
        if not np.isfinite(position).all():
            raise ValueError(f"position_um must be finite, got {position_um!r}")
        if self._nodes == len(self._positions):
            self._positions = np.vstack([self._positions, np.zeros_like(self._positions)])
        self._positions[self._nodes] = position
        self._incident.append([])
        self._nodes += 1
        return self._nodes - 1

    def add_constraint(
        self,
        first: int,
        second: int,
        offset_um: np.ndarray | tuple[float, float],
        covariance_um2: np.ndarray,
        kind: ConstraintKind,
    ) -> int:
        """Measured position of `second` minus position of `first` (um) with its 2 x 2 covariance (um^2)."""
        n = self._nodes
        if not (0 <= first < n and 0 <= second < n and first != second):
            raise ValueError(f"constraint nodes must be two different nodes of 0..{n - 1}, got {first}, {second}")
        ox, oy = float(offset_um[0]), float(offset_um[1])
        c = covariance_um2
        cxx, cxy, cyx, cyy = float(c[0][0]), float(c[0][1]), float(c[1][0]), float(c[1][1])
        det = cxx * cyy - cxy * cyx
        if not all(math.isfinite(v) for v in (ox, oy, cxx, cxy, cyx, cyy)):
            raise ValueError(f"offset_um and covariance_um2 must be finite, got {offset_um!r}, {covariance_um2!r}")
        if not (math.isclose(cxy, cyx, rel_tol=1e-9, abs_tol=1e-12) and cxx > 0 and det > 0):
            raise ValueError(f"covariance_um2 must be symmetric positive definite, got {covariance_um2!r}")
        if self._edges == len(self._ends):
            grow = len(self._ends)
            self._ends = np.concatenate([self._ends, np.zeros((grow, 2), dtype=np.int64)])
            self._offsets = np.concatenate([self._offsets, np.zeros((grow, 2))])
            self._information = np.concatenate([self._information, np.zeros((grow, 2, 2))])
            self._weights = np.concatenate([self._weights, np.zeros(grow)])
        e = self._edges
        self._ends[e] = first, second
        self._offsets[e] = ox, oy
        self._information[e] = ((cyy / det, -cxy / det), (-cxy / det, cxx / det))
        self._weights[e] = 1.0
        self._kinds.append(kind)
        self._incident[first].append(e)
        self._incident[second].append(e)
        self._edges += 1
        return e

    def residuals_sigma(self) -> np.ndarray:
        """Each constraint's Mahalanobis residual (in standard deviations) at the current positions."""
        return np.sqrt(self._squared_residuals(np.arange(self._edges)))

    def _squared_residuals(self, edges: np.ndarray) -> np.ndarray:
        ends = self._ends[edges]
        residual = self._positions[ends[:, 1]] - self._positions[ends[:, 0]] - self._offsets[edges]
        return np.einsum("ei,eij,ej->e", residual, self._information[edges], residual)

    def solve(self, window_nodes: int | None = None) -> SolveReport:
        """Move the free nodes (the last window_nodes, or all but node 0) to the robust least-squares positions."""
        n = self._nodes
        free_from = 1 if window_nodes is None else max(1, n - window_nodes)
        free = n - free_from
        if free <= 0 or not self._edges:
            return SolveReport(0, 0, 0.0, 0)
        if window_nodes is None:
            used = np.arange(self._edges)
        else:
            used = np.unique(
                np.concatenate([np.asarray(self._incident[k], dtype=np.int64) for k in range(free_from, n)])
            )
        ends = self._ends[used] - free_from
        offsets, information = self._offsets[used], self._information[used]
        before = self._positions[free_from:n].copy()
        weights = np.ones(len(used))
        for _ in range(self.iterations):
            residual = self._positions[ends[:, 1] + free_from] - self._positions[ends[:, 0] + free_from] - offsets
            squared = np.einsum("ei,eij,ej->e", residual, information, residual)
            weights = 1.0 / (1.0 + squared / self.cauchy_scale**2)
            step = self._step(ends[:, 0], ends[:, 1], residual, weights[:, None, None] * information, free)
            self._positions[free_from:n] += step
        self._weights[used] = weights
        correction = np.linalg.norm(self._positions[free_from:n] - before, axis=1)
        return SolveReport(free, len(used), float(correction.max()), int(np.count_nonzero(weights < 0.5)))

    @classmethod
    def _step(
        cls, first: np.ndarray, second: np.ndarray, residual: np.ndarray, information: np.ndarray, free: int
    ) -> np.ndarray:
        """The Gauss-Newton step of the free nodes (indices >= 0; fixed ones are negative)."""
        unknowns = 2 * free
        block_r = np.array([0, 0, 1, 1])
        block_c = np.array([0, 1, 0, 1])
        pulls = np.einsum("eij,ej->ei", information, residual)
        rows, cols, values = [], [], []
        for a, b, sign in ((second, second, 1.0), (first, first, 1.0), (first, second, -1.0), (second, first, -1.0)):
            keep = (a >= 0) & (b >= 0)
            rows.append((2 * a[keep, None] + block_r).ravel())
            cols.append((2 * b[keep, None] + block_c).ravel())
            values.append(sign * information[keep].reshape(-1, 4).ravel())
        grad_index, grad_values = [], []
        for nodes, sign in ((second, 1.0), (first, -1.0)):
            keep = nodes >= 0
            grad_index.append((2 * nodes[keep, None] + np.array([0, 1])).ravel())
            grad_values.append((sign * pulls[keep]).ravel())
        gradient = np.bincount(np.concatenate(grad_index), np.concatenate(grad_values), minlength=unknowns)
        diagonal = np.arange(unknowns)
        row = np.concatenate([*rows, diagonal])
        col = np.concatenate([*cols, diagonal])
        value = np.concatenate([*values, np.full(unknowns, _REGULARISATION)])
        if unknowns <= cls.DENSE_UNKNOWNS:
            hessian = np.bincount(row * unknowns + col, value, minlength=unknowns * unknowns)
            step = np.linalg.solve(hessian.reshape(unknowns, unknowns), -gradient)
        else:
            sparse = scipy.sparse.csc_matrix((value, (row, col)), shape=(unknowns, unknowns))
            step = scipy.sparse.linalg.spsolve(sparse, -gradient)
        return np.asarray(step).reshape(free, 2)
