"""The trajectory library: its arrays, file format, lookup and closest state.

A library holds M optimal trajectories, each with its neighbouring-optimal gains
(eq. 4-5), the push ``(p, r)`` and start state it was optimised for, and its
*control region*: the rectangle ``[p_lo, p_hi) x [r_lo, r_hi)`` of push estimates
for which it is the one to use (the blocks of the paper's Fig. 2).

Lookup (paper V.A), for an estimate ``(x_hat, p_hat, r_hat)``:

1. the cell of the region table holding ``(p_hat, r_hat)`` (estimates beyond the
   table take the nearest cell): two binary searches;
2. among that cell's trajectories, the knot closest to ``x_hat`` under
   ``D' = diag(1, 1, 0.1, 0.1)`` (angles 1, velocities 0.1): one weighted
   distance over the cell's knots, which are stored contiguously per cell;
3. that knot's ``x_bar``, ``u_bar``, ``K_bar`` for eq. (7).

``TrajectoryLibrary.lookup(..., blend=True)`` (beyond the paper) reads the law the
library holds *between* its pushes. Within the row of the region table holding
``r_hat``, the constant-push trajectories ordered by their push ``p_0 < p_1 <
...`` all start from rest, so knot ``k`` of each is the state ``k T`` after the
push began. For ``p_i <= p_hat < p_{i+1}`` the law is the blend, knot by knot,

    x_bar(k) = (1 - w) x_i(k) + w x_{i+1}(k),   w = (p_hat - p_i) / (p_{i+1} - p_i)

and likewise ``u_bar(k)`` and ``K_bar(k)`` (``w`` clipped to [0, 1] beyond the
row's first and last push), then the closest knot of the blend under D'. It is a
first-order model of how the optimal trajectory moves with the push, where the
nearest trajectory alone is a zeroth-order one: at a push between two of the
library's its state and torque are off by the whole distance to the nearer one,
and so is the cost (Fig. 17). The blend is a trajectory of the robot to second
order in the distance between the two; a pair whose half-way blend is not one
(its one-step residual under eq. (2) at the mid push exceeds
:data:`BLEND_DEFECT_LIMIT`) lies too far apart for a linear model of the
family, and is not blended: its law switches at the region edge between the
two, as in :meth:`lookup`, with a hysteresis the caller may ask for
(``lookup(..., keep=t, band=b)``: the side of the trajectory ``t`` it used last
is kept while ``p_hat`` lies within ``b`` newtons beyond the split and between
the pair's pushes), so that an estimate that wobbles around the edge does not
switch the law between two strategies step by step. (Extrapolating a neighbouring pair's blend up to
that edge was tried: 49.2 N on Fig. 17 went from +8.4 % to +1.4 %, but at the
head the 33.75/40 N blend extrapolated to 42 N let the foot tilt at 1.2 s with
the push estimated, where the 40 N trajectory alone holds.) The cell's
trajectories of other kinds
(instantaneous pushes, recovery) are searched as in :meth:`lookup` beside the
blend. The blend's D'-distance is one matrix-vector product per step: for ``a =
x_i(k)``, ``d = x_{i+1}(k) - x_i(k)`` (scaled by sqrt D') and the scaled
estimate ``y``, ``|a + w d - y|^2 - |y|^2 = |a|^2 + 2 w a.d + w^2 |d|^2 - 2 a.y
- 2 w d.y``, whose knot-only terms are tabulated at load time.

:meth:`TrajectoryLibrary.nearest` ranks trajectories by the paper's IV.B distance
``(x0, p, r)^T D (x0, p, r)`` with weights angles 1, velocities 0.1, p 10, r 1000:
the builder uses it to pick the warm start of a new optimisation.

File format (one ``.npz``, read with ``allow_pickle=False``): the arrays of
:data:`ARRAYS` plus ``manifest``, a JSON string holding the schema version, the
robot model's hash, the build settings and the SHA-256 of the arrays. Files are
written to a temporary file beside the target and moved into place, so a reader
never sees half a file and an interrupted write leaves the old one intact.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import json
import logging
import math
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np

from rt_balance.files import atomic_write
from rt_balance.robot import Robot

__all__ = [
    "ARRAYS",
    "SCHEMA_VERSION",
    "LibraryFileError",
    "Lookup",
    "TrajectoryLibrary",
    "cache_dir",
    "default_path",
    "existing_default",
    "shipped_path",
]

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
"""Version of the file layout; a file of another version is refused."""

ARRAYS = (
    "offsets",
    "xs",
    "us",
    "K",
    "push",
    "x0",
    "kind",
    "region",
    "cost",
)
"""Arrays of a library file, in the order they are hashed.

``offsets`` (M+1,) start of each trajectory's knots in the knot arrays;
``xs`` (n_knots, nx), ``us`` (n_knots, nu), ``K`` (n_knots, nu, nx) the knots of
all trajectories one after the other (the final state of each is dropped: a
knot is a state with its control); ``push`` (M, 2) ``(p, r)``; ``x0`` (M, nx);
``kind`` (M,) :data:`KINDS` index; ``region`` (M, 4) ``p_lo, p_hi, r_lo, r_hi``;
``cost`` (M,) total cost of each trajectory.
"""

KINDS = ("constant", "impulse", "recovery")
"""Push types of the uniform grid (IV.A): constant pushes from rest, instantaneous
pushes (initial velocities), recovery after a push ends (initial angles)."""

STATE_WEIGHTS_ANGLE, STATE_WEIGHTS_VELOCITY = 1.0, 0.1
"""The paper's D' = diag(1, 1, 0.1, 0.1) of V.A (angles, velocities)."""

PUSH_WEIGHTS = (10.0, 1000.0)
"""The paper's IV.B weights of p and r in the distance D."""


BLEND_DEFECT_LIMIT = 0.01
"""Largest one-step residual (D'-norm: 0.01 rad, or 0.03 rad/s, in 10 ms) of a blend
that ``TrajectoryLibrary.lookup(..., blend=True)`` blends. In the default library the
blends of neighbouring pushes stay below 0.0065 but two, 0.029 (40 to 46.25 N at
the head) and 0.033 (46.25 to 55 N at 0.353 m), where a hip bend of 1.7-2 rad
appears between the two; blending the latter costs 40 % above the optimum at
49.2 N (Fig. 17, true state), switching 8 %."""

DEFECT_KNOTS = 16
"""How many knots of a pair :meth:`TrajectoryLibrary._blend_defect` checks at load
time: those where the two trajectories lie furthest apart, where the residual peaks
(over every knot the default library's figures differ by at most 0.001)."""


@dataclass(frozen=True)
class _Segment:
    """Two neighbouring constant-push trajectories of a row, ready for blending.

    Attributes:
        pair: Trajectories ``(i, j)``, ``p_i < p_j`` (``(i, i)`` alone in its row).
        knots_a, knots_b: (n,) global knot indices of time steps ``0 .. n - 1`` on
            i and j (each clipped to its last knot); n covers both searched ranges.
        table: (n, 3 + 2 nx) ``[|a|^2, 2 a.d, |d|^2, -2 a, -2 d]`` of the knots
            scaled by sqrt D', ``a = x_i``, ``d = x_j - x_i``: the D'-distance less
            ``|y|^2`` of the blend with weight w to a scaled state y is
            ``table @ (1, w, w^2, y, w y)``.
        start, delta: (n, nx + nu + nu nx) knot ``k`` of i, ``(x, u, K.ravel())``, and
            j's less i's: the blend with weight w is ``start[k] + w delta[k]``.
        split: None to blend; else the push [N] where the law switches from i to j.
    """

    pair: tuple[int, int]
    knots_a: np.ndarray
    knots_b: np.ndarray
    table: np.ndarray
    start: np.ndarray
    delta: np.ndarray
    split: float | None


class LibraryFileError(ValueError):
    """A library file that cannot be used, with the reason in one sentence."""


class Lookup(NamedTuple):
    """The result of one lookup: the closest library state and its control law.

    A named tuple (a third of a frozen dataclass's construction time, at 100 Hz).

    Attributes:
        traj: Index of the trajectory chosen (of a blend: the one weighted more).
        knot: Index of the knot on it (time since the push began, in steps).
        x_bar: (nx,) closest state. u_bar: (nu,) its control [N m].
        K_bar: (nu, nx) its gain: ``u = u_bar - K_bar (x - x_bar)`` (eq. 7).
        pair: The two trajectories ``(i, j)`` blended, ``(traj, traj)`` for one.
        weight: Weight ``w`` of ``pair[1]``: the law is ``(1 - w)`` times that of
            ``pair[0]`` plus ``w`` times that of ``pair[1]`` at ``knot``.
    """

    traj: int
    knot: int
    x_bar: np.ndarray
    u_bar: np.ndarray
    K_bar: np.ndarray
    pair: tuple[int, int]
    weight: float


def cache_dir() -> Path:
    """Where default libraries are cached: ``$RT_BALANCE_CACHE`` or ``~/.cache/rt_balance``."""
    env = os.environ.get("RT_BALANCE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "rt_balance"


def default_path(robot: Robot) -> Path:
    """Cache file of the default library of ``robot`` (keyed by model, settings, schema)."""
    from .build import BuildSettings

    return cache_dir() / f"library-{BuildSettings().key(robot)[:16]}.npz"


def shipped_path(robot: Robot) -> Path:
    """Where the package keeps a prebuilt default library for ``robot``, if it has one.

    The wheel ships the default library of each bundled robot, built by
    ``rt-balance library build`` with the default settings and named by the same
    key as the cache (model, settings, schema), so a change to any of them makes
    it not match and a new one is built instead.
    """
    from .build import BuildSettings

    name = f"library-{BuildSettings().key(robot)[:16]}.npz"
    return Path(str(resources.files("rt_balance.library").joinpath("default", name)))


def existing_default(robot: Robot) -> Path | None:
    """The default library file already there for ``robot``: the cache's, else the wheel's."""
    for path in (default_path(robot), shipped_path(robot)):
        if path.is_file():
            return path
    return None


class TrajectoryLibrary:
    """M optimal trajectories with their gains and control regions.

    Build one with :meth:`from_arrays` or :meth:`from_trajectories`, load one with
    :meth:`load` or :meth:`default`. Lookup leaves the library as it is and
    allocates little (the blended lookup writes two small vectors of its own:
    one lookup at a time).

    Attributes:
        arrays: The arrays of :data:`ARRAYS` (read-only).
        settings: The build settings (JSON-serialisable).
        model_hash: Hash of the robot model the library was built for.

    Args:
        arrays, settings, model_hash: As the attributes.
        robot: The model, for the check of each blend of :meth:`lookup`
            against its dynamics (without one, every neighbouring pair is blended).
    """

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        settings: dict,
        model_hash: str,
        robot: Robot | None = None,
    ) -> None:
        missing = [name for name in ARRAYS if name not in arrays]
        if missing:
            raise LibraryFileError(f"library arrays are missing {', '.join(missing)}.")
        self.arrays = {name: np.ascontiguousarray(arrays[name]) for name in ARRAYS}
        for a in self.arrays.values():
            a.flags.writeable = False
        self.settings = dict(settings)
        self.model_hash = model_hash
        self._check_shapes()
        self._index_cells(robot)

    # ---------------------------------------------------------------- building

    @classmethod
    def from_arrays(
        cls, robot: Robot, arrays: dict[str, np.ndarray], settings: dict | None = None
    ) -> TrajectoryLibrary:
        """A library of the given arrays for ``robot``."""
        return cls(arrays, settings or {}, robot.model_hash, robot)

    @classmethod
    def from_trajectories(
        cls,
        robot: Robot,
        trajectories: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
        pushes: np.ndarray,
        regions: np.ndarray,
        kinds: Sequence[str] | None = None,
        costs: np.ndarray | None = None,
        settings: dict | None = None,
    ) -> TrajectoryLibrary:
        """A library from trajectories.

        Args:
            robot: The model they were optimised for.
            trajectories: M tuples ``(xs (N_i+1, nx), us (N_i, nu), K (N_i, nu, nx))``.
            pushes: (M, 2) push ``(p, r)`` of each. regions: (M, 4) ``p_lo, p_hi, r_lo, r_hi``.
            kinds: M names from :data:`KINDS` (default: all "constant").
            costs: (M,) total costs (default: nan).
            settings: Build settings kept in the manifest.
        """
        m = len(trajectories)
        lengths = [len(us) for _, us, _ in trajectories]
        kinds = kinds or ["constant"] * m
        arrays = {
            "offsets": np.concatenate(([0], np.cumsum(lengths))).astype(np.int64),
            "xs": np.concatenate([xs[:-1] for xs, _, _ in trajectories]),
            "us": np.concatenate([us for _, us, _ in trajectories]),
            "K": np.concatenate([K for _, _, K in trajectories]),
            "push": np.asarray(pushes, dtype=float).reshape(m, 2),
            "x0": np.array([xs[0] for xs, _, _ in trajectories]),
            "kind": np.array([KINDS.index(k) for k in kinds], dtype=np.int64),
            "region": np.asarray(regions, dtype=float).reshape(m, 4),
            "cost": np.full(m, np.nan) if costs is None else np.asarray(costs, dtype=float),
        }
        return cls(arrays, settings or {}, robot.model_hash, robot)

    def _check_shapes(self) -> None:
        a = self.arrays
        m = a["push"].shape[0]
        n = a["xs"].shape[0]
        if m == 0 or n == 0:
            raise LibraryFileError("the library holds no trajectory.")
        nx, nu = a["xs"].shape[1], a["us"].shape[1]
        expected = {
            "offsets": (m + 1,),
            "us": (n, nu),
            "K": (n, nu, nx),
            "x0": (m, nx),
            "kind": (m,),
            "region": (m, 4),
            "cost": (m,),
        }
        for name, shape in expected.items():
            if a[name].shape != shape:
                raise LibraryFileError(
                    f"library array '{name}' has shape {a[name].shape}, expected {shape}."
                )
        offsets = a["offsets"]
        if offsets[0] != 0 or offsets[-1] != n or np.any(np.diff(offsets) <= 0):
            raise LibraryFileError("library offsets do not partition its knots.")
        for name in ("xs", "us", "K", "push", "x0", "region"):
            if not np.all(np.isfinite(a[name])):
                raise LibraryFileError(f"library array '{name}' holds non-finite values.")
        self.nx, self.nu = nx, nu

    def _index_cells(self, robot: Robot | None) -> None:
        """Cut push space into cells of the region table; store each cell's knots contiguously."""
        region = self.arrays["region"]
        self._r_edges = np.unique(region[:, 2:].ravel())
        r_mid = 0.5 * (self._r_edges[:-1] + self._r_edges[1:])
        if r_mid.size == 0:
            r_mid = self._r_edges[:1]
        weights = np.concatenate(
            (
                np.full(self.nx // 2, STATE_WEIGHTS_ANGLE),
                np.full(self.nx - self.nx // 2, STATE_WEIGHTS_VELOCITY),
            )
        )
        sqrt_w = np.sqrt(weights)
        offsets = self.arrays["offsets"]
        xs = self.arrays["xs"]
        self._p_edges: list[list[float]] = []
        self._cells: list[list[tuple[np.ndarray, np.ndarray]]] = []
        for r in r_mid:
            in_row = (region[:, 2] <= r) & (r <= region[:, 3])
            p_edges = np.unique(region[in_row][:, :2].ravel())
            p_mid = 0.5 * (p_edges[:-1] + p_edges[1:]) if p_edges.size > 1 else p_edges
            cells = []
            for p in p_mid:
                members = np.flatnonzero(in_row & (region[:, 0] <= p) & (p <= region[:, 1]))
                if members.size == 0:
                    members = np.flatnonzero(in_row)[
                        [np.argmin(np.abs(self.arrays["push"][in_row, 0] - p))]
                    ]
                knots = np.concatenate([self._search_knots(t) for t in members])
                # (nx, n) scaled knots, one row per state component: the distance
                # is then nx vector operations over the cell's knots.
                cells.append((knots, np.ascontiguousarray((xs[knots] * sqrt_w).T)))
            self._p_edges.append(p_edges.tolist())
            self._cells.append(cells)
        self._r_edges_list = self._r_edges.tolist()
        self._sqrt_w = sqrt_w
        # The blended lookup's vectors (see _blend_vectors), rewritten by each lookup.
        self._vec, self._vec_other = np.empty(3 + 2 * self.nx), np.empty(1 + self.nx)
        self._knot_traj = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
        self._index_blends(r_mid, robot)

    def _index_blends(self, r_mid: np.ndarray, robot: Robot | None) -> None:
        """Tables of the blended lookup: rows' pushes and pairs, cells' other knots.

        A row's constant-push trajectories are ordered by push (one per push value);
        each neighbouring pair ``(i, j)`` is a :class:`_Segment` (the single
        trajectory ``(i, i)`` in a row of one). With a robot, a pair whose blend
        is not a trajectory of the model (:meth:`_blend_defect` above
        :data:`BLEND_DEFECT_LIMIT`) is not blended but split at the region edge
        between the two, as :meth:`lookup` does.
        """
        a = self.arrays
        region, kind, offsets, push = a["region"], a["kind"], a["offsets"], a["push"]
        constant = kind == KINDS.index("constant")
        sqrt_w = self._sqrt_w
        self._rows: list[tuple[list[float], list[_Segment]]] = []
        self._segments: dict[tuple[int, int], _Segment] = {}
        self._others: list[list[tuple[np.ndarray, np.ndarray]]] = []
        for row, r in enumerate(r_mid):
            in_row = (region[:, 2] <= r) & (r <= region[:, 3])
            members = np.flatnonzero(in_row & constant)
            if members.size == 0:
                members = np.flatnonzero(in_row)[:1]
            by_push: dict[float, int] = {}
            for t in members[np.argsort(push[members, 0], kind="stable")]:
                by_push.setdefault(float(push[t, 0]), int(t))
            trajs = list(by_push.values())
            segments = []
            for i, j in list(itertools.pairwise(trajs)) or [(trajs[0], trajs[0])]:
                n = max(len(self._search_knots(i)), len(self._search_knots(j)))
                steps = np.arange(n)
                knots_a = offsets[i] + np.minimum(steps, offsets[i + 1] - offsets[i] - 1)
                knots_b = offsets[j] + np.minimum(steps, offsets[j + 1] - offsets[j] - 1)
                xa = a["xs"][knots_a] * sqrt_w
                d = a["xs"][knots_b] * sqrt_w - xa
                table = np.column_stack(
                    (
                        (xa * xa).sum(axis=1),
                        2.0 * (xa * d).sum(axis=1),
                        (d * d).sum(axis=1),
                        -2.0 * xa,
                        -2.0 * d,
                    )
                )
                start = self._knot_rows(knots_a)
                split = None
                if i != j and robot is not None:
                    defect = self._blend_defect(robot, knots_a, knots_b, table[:, 2], i, j)
                    if defect > BLEND_DEFECT_LIMIT:
                        edge = float(region[i, 1])
                        lo, hi = float(push[i, 0]), float(push[j, 0])
                        split = edge if lo <= edge <= hi else 0.5 * (lo + hi)
                        log.debug(
                            "pushes %.2f and %.2f N at r = %.3f m: blend defect %.3g, "
                            "switched at %.2f N",
                            lo,
                            hi,
                            push[i, 1],
                            defect,
                            split,
                        )
                segment = _Segment(
                    (i, j),
                    knots_a,
                    knots_b,
                    table,
                    start,
                    self._knot_rows(knots_b) - start,
                    split,
                )
                segments.append(segment)
                self._segments[(i, j)] = segment
            self._rows.append((list(by_push), segments))
            cells = []
            for knots, _ in self._cells[row]:
                other = knots[~constant[self._knot_traj[knots]]]
                xo = a["xs"][other] * sqrt_w
                cells.append((other, np.column_stack(((xo * xo).sum(axis=1), -2.0 * xo))))
            self._others.append(cells)

    def _knot_rows(self, knots: np.ndarray) -> np.ndarray:
        """(n, nx + nu + nu nx) the knots' ``(x, u, K.ravel())`` side by side."""
        a = self.arrays
        return np.column_stack(
            (a["xs"][knots], a["us"][knots], a["K"][knots].reshape(len(knots), -1))
        )

    def _blend_defect(
        self,
        robot: Robot,
        knots_a: np.ndarray,
        knots_b: np.ndarray,
        apart: np.ndarray,
        i: int,
        j: int,
    ) -> float:
        """How far the half-way blend of trajectories i and j is from a trajectory of the model.

        The largest one-step residual ``|x_b(k+1) - f(x_b(k), u_b(k), p_m, r_m)|``
        under D' (eq. 2) of the blend ``x_b = (x_i + x_j) / 2``, ``u_b = (u_i +
        u_j) / 2`` at the mid push ``(p_m, r_m)``, over the :data:`DEFECT_KNOTS`
        knots where the two lie furthest apart. Were f linear the blend would be
        a trajectory exactly; the residual is f's curvature times the squared
        distance between the two (a deep hip bend on one and not the other makes
        it large).

        Args:
            robot: The model. knots_a, knots_b: (n,) the pair's knots at each time step.
            apart: (n,) squared D'-distance between the two at each time step.
            i, j: The trajectories.

        Returns:
            The residual [D'-norm of a state: rad, with velocities scaled by sqrt 0.1].
        """
        a = self.arrays
        xs, us = a["xs"], a["us"]
        p_m, r_m = 0.5 * (a["push"][i] + a["push"][j])
        steps = len(knots_a) - 1
        worst = 0.0
        for k in np.argsort(apart[:steps])[-DEFECT_KNOTS:]:
            ka, kb = int(knots_a[k]), int(knots_b[k])
            x = 0.5 * (xs[ka] + xs[kb])
            x_next = 0.5 * (xs[knots_a[k + 1]] + xs[knots_b[k + 1]])
            step = robot.step(x, 0.5 * (us[ka] + us[kb]), float(p_m), float(r_m))
            worst = max(worst, float(np.sqrt((((x_next - step) * self._sqrt_w) ** 2).sum())))
        return worst

    def _search_knots(self, t: int) -> np.ndarray:
        """Knots of trajectory t worth searching: its settled tail collapses to one knot.

        Once a trajectory has settled (every later knot within 1e-6 of its last
        in state and torque), the later knots are the same law; searching one of
        them gives the same answer at a fraction of the cost.
        """
        a = self.arrays
        start, stop = int(a["offsets"][t]), int(a["offsets"][t + 1])
        xs, us = a["xs"][start:stop], a["us"][start:stop]
        moving = (np.abs(xs - xs[-1]).max(axis=1) > 1e-6) | (np.abs(us - us[-1]).max(axis=1) > 1e-6)
        last = int(np.flatnonzero(moving)[-1]) + 1 if moving.any() else 0
        return np.arange(start, start + last + 1)

    # ------------------------------------------------------------------ lookup

    @property
    def size(self) -> int:
        """Number of trajectories M."""
        return int(self.arrays["push"].shape[0])

    def _cell(self, p_hat: float, r_hat: float) -> tuple[np.ndarray, np.ndarray]:
        """The cell holding the push: its knot indices (n,) and scaled knots (nx, n)."""
        row = bisect.bisect_right(self._r_edges_list, r_hat) - 1
        row = min(max(row, 0), len(self._cells) - 1)
        cell = bisect.bisect_right(self._p_edges[row], p_hat) - 1
        cell = min(max(cell, 0), len(self._cells[row]) - 1)
        return self._cells[row][cell]

    def trajectory_for(self, p_hat: float, r_hat: float) -> np.ndarray:
        """Indices of the trajectories whose control region holds the estimate."""
        knots, _ = self._cell(p_hat, r_hat)
        return np.unique(self._knot_traj[knots])

    def lookup(
        self,
        x_hat: np.ndarray,
        p_hat: float,
        r_hat: float,
        blend: bool = False,
        keep: int = -1,
        band: float = 0.0,
    ) -> Lookup:
        """The control law for an estimate (paper V.A): region, then closest state.

        Args:
            x_hat: (nx,) state estimate. p_hat: push estimate [N]. r_hat: its location [m].
            blend: Blend the row's two constant-push trajectories around ``p_hat``
                (:meth:`_lookup_blended`) instead of taking the region's trajectory.
            keep: The trajectory the caller's last lookup chose (-1: none). With
                ``blend``, at a pair split at its region edge the lookup keeps it
                while ``p_hat`` lies within ``band`` [N] of the split on the other
                side and between the pair's pushes (hysteresis; the module
                docstring). Without ``blend``,
                unused (the paper's regions switch at their edges).
            band: Half-width [N] of that hysteresis (0: none).
        """
        if blend:
            return self._lookup_blended(x_hat, p_hat, r_hat, keep, band)
        knots, scaled = self._cell(p_hat, r_hat)
        i = int(knots[_closest_knot(scaled, np.asarray(x_hat, dtype=float), self._sqrt_w)])
        traj = int(self._knot_traj[i])
        a = self.arrays
        knot = i - int(a["offsets"][traj])
        return Lookup(traj, knot, a["xs"][i], a["us"][i], a["K"][i], (traj, traj), 0.0)

    def _lookup_blended(
        self, x_hat: np.ndarray, p_hat: float, r_hat: float, keep: int, band: float
    ) -> Lookup:
        """The law blended between the row's two pushes around ``p_hat`` (see the module).

        The row of the region table holding ``r_hat`` (the nearest beyond it), the
        constant-push pair ``p_i <= p_hat < p_{i+1}`` and ``w`` (0 or 1 on a pair
        split at its region edge, see :meth:`_index_blends`, the side of ``keep``
        while ``p_hat`` is within ``band`` of the split); then the knot of the
        blend closest to ``x_hat`` under D', or a knot of the cell's other kinds of
        trajectory when one is closer.

        Args:
            x_hat: (nx,) state estimate. p_hat: push estimate [N]. r_hat: its location [m].
            keep, band: The hysteresis at a split, as in :meth:`lookup`.

        Returns:
            The blended ``x_bar``, ``u_bar``, ``K_bar`` at the knot (eq. 7's terms);
            ``pair`` is ``(t, t)`` where a single trajectory t holds the law.
        """
        row = bisect.bisect_right(self._r_edges_list, r_hat) - 1
        row = min(max(row, 0), len(self._cells) - 1)
        pushes, segments = self._rows[row]
        s = min(max(bisect.bisect_right(pushes, p_hat) - 1, 0), len(segments) - 1)
        seg = segments[s]
        p_a, p_b = pushes[s], pushes[min(s + 1, len(pushes) - 1)]
        if seg.split is not None:
            side = 0 if p_hat < seg.split else 1
            if seg.pair[side] != keep and keep in seg.pair and abs(p_hat - seg.split) < band:
                side = 1 - side
            w = float(side)
        else:
            w = float((p_hat - p_a) / (p_b - p_a)) if p_b > p_a else 0.0
            w = 0.0 if math.isnan(w) else min(max(w, 0.0), 1.0)
        vec, vec_other = self._vec, self._vec_other
        _blend_vectors(np.asarray(x_hat, dtype=float), self._sqrt_w, w, vec, vec_other)
        dist = seg.table @ vec
        k = int(dist.argmin())
        a = self.arrays
        cell = bisect.bisect_right(self._p_edges[row], p_hat) - 1
        others, other_table = self._others[row][min(max(cell, 0), len(self._cells[row]) - 1)]
        if others.size:
            d_other = other_table @ vec_other
            j = int(d_other.argmin())
            if d_other[j] < dist[k]:
                i = int(others[j])
                traj = int(self._knot_traj[i])
                knot = i - int(a["offsets"][traj])
                return Lookup(traj, knot, a["xs"][i], a["us"][i], a["K"][i], (traj, traj), 0.0)
        if w == 0.0 or w == 1.0:
            i = int((seg.knots_a if w == 0.0 else seg.knots_b)[k])
            traj = seg.pair[int(w)]
            knot = i - int(a["offsets"][traj])
            return Lookup(traj, knot, a["xs"][i], a["us"][i], a["K"][i], (traj, traj), 0.0)
        x_bar, u_bar, K_bar = self._unstack(_blend_row(seg.start, seg.delta, k, w))
        return Lookup(seg.pair[int(w > 0.5)], k, x_bar, u_bar, K_bar, seg.pair, w)

    def blended_knot(
        self, pair: tuple[int, int], weight: float, knot: int
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """Knot ``knot`` of the blend ``(1 - weight) pair[0] + weight pair[1]``.

        The knot is clipped to the longer trajectory's last, and on the shorter
        one to its own last (a settled end holds its last law).

        Returns:
            ``(knot, x (nx,), u (nu,) [N m], K (nu, nx))`` with the knot as clipped.
        """
        offsets = self.arrays["offsets"]
        i, j = pair
        n_i, n_j = int(offsets[i + 1] - offsets[i]), int(offsets[j + 1] - offsets[j])
        knot = min(max(knot, 0), max(n_i, n_j) - 1)
        seg = self._segments.get((i, j))
        if i != j and weight != 0.0 and seg is not None and knot < len(seg.start):
            return (knot, *self._unstack(_blend_row(seg.start, seg.delta, knot, weight)))
        ka = int(offsets[i]) + min(knot, n_i - 1)
        kb = int(offsets[j]) + min(knot, n_j - 1)
        return (knot, *self._blend(ka, kb, weight))

    def _unstack(self, row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The x (nx,), u (nu,), K (nu, nx) of a row ``(x, u, K.ravel())`` of a segment."""
        nx, nu = self.nx, self.nu
        return row[:nx], row[nx : nx + nu], row[nx + nu :].reshape(nu, nx)

    def _blend(self, ka: int, kb: int, w: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(1 - w)`` times knot ``ka`` plus ``w`` times knot ``kb`` (global indices): x, u, K."""
        xs, us, gains = self.arrays["xs"], self.arrays["us"], self.arrays["K"]
        if w == 0.0 or ka == kb:
            return xs[ka], us[ka], gains[ka]
        return (
            xs[ka] + w * (xs[kb] - xs[ka]),
            us[ka] + w * (us[kb] - us[ka]),
            gains[ka] + w * (gains[kb] - gains[ka]),
        )

    def nearest(self, x0: np.ndarray, p: float, r: float) -> int:
        """The trajectory whose start ``(x0, p, r)`` is nearest under the paper's D (IV.B)."""
        a = self.arrays
        d = np.concatenate((self._sqrt_w**2, PUSH_WEIGHTS))
        start = np.concatenate((a["x0"], a["push"]), axis=1)
        diff = start - np.concatenate((x0, [p, r]))
        return int(np.argmin(diff**2 @ d))

    def trajectory(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Knots of trajectory i: xs (N_i, nx), us (N_i, nu), K (N_i, nu, nx)."""
        a = self.arrays
        s = slice(int(a["offsets"][i]), int(a["offsets"][i + 1]))
        return a["xs"][s], a["us"][s], a["K"][s]

    # ------------------------------------------------------------------ default

    @classmethod
    def default(
        cls,
        robot: Robot,
        workers: int | None = None,
        progress: Callable[[int, int, object], None] | None = None,
    ) -> TrajectoryLibrary:
        """The default library for ``robot``: cached, shipped, or built once into the cache.

        Constant torso pushes in both directions on the adaptive grid plus
        instantaneous pushes (:class:`rt_balance.library.build.BuildSettings`
        defaults). The cache file is keyed by the robot model, the settings and
        the schema, so a change to any of them builds a new one. Building (the
        only time this imports the optimiser) logs its progress.

        Args:
            robot: The model.
            workers: Processes for a build (default: every core).
            progress: Called as ``progress(done, total, chain)`` after each build task.
        """
        from .build import BuildSettings, build_library

        settings = BuildSettings()
        found = existing_default(robot)
        if found is not None:
            try:
                return cls.load(found, robot)
            except LibraryFileError as err:
                log.warning("%s: building it again", err)
        path = default_path(robot)
        log.info("building the default library into %s (done once)", path)
        library = build_library(
            robot, settings, workers=workers or os.cpu_count() or 1, progress=progress
        )
        library.save(path)
        return library

    # --------------------------------------------------------------------- files

    def _digest(self) -> str:
        h = hashlib.sha256()
        for name in ARRAYS:
            a = self.arrays[name]
            h.update(f"{name}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def manifest(self) -> dict:
        """The manifest written beside the arrays."""
        return {
            "schema": SCHEMA_VERSION,
            "model_hash": self.model_hash,
            "settings": self.settings,
            "arrays_sha256": self._digest(),
            "trajectories": self.size,
        }

    def save(self, path: str | Path) -> Path:
        """Write the library atomically (temporary file, then rename) to ``path``."""
        path = Path(path)
        with atomic_write(path) as f:
            np.savez(f, manifest=np.array(json.dumps(self.manifest())), **self.arrays)
        log.info("saved a library of %d trajectories to %s", self.size, path)
        return path

    @classmethod
    def load(cls, path: str | Path, robot: Robot) -> TrajectoryLibrary:
        """Read a library file made for ``robot``.

        Raises:
            LibraryFileError: The file is missing, damaged, of another schema or
                made for another robot model; the message names which.
        """
        path = Path(path)
        if not path.is_file():
            raise LibraryFileError(f"library file not found: {path}.")
        try:
            with np.load(path, allow_pickle=False) as data:
                if "manifest" not in data.files:
                    raise LibraryFileError(
                        f"{path} is not a trajectory library (it has no manifest)."
                    )
                manifest = json.loads(str(data["manifest"]))
                arrays = {name: data[name] for name in ARRAYS if name in data.files}
        except LibraryFileError:
            raise
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
            raise LibraryFileError(
                f"library file {path} is damaged and cannot be read ({err})."
            ) from err
        if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA_VERSION:
            found = manifest.get("schema") if isinstance(manifest, dict) else None
            raise LibraryFileError(
                f"library file {path} has schema version {found}; this rt_balance reads "
                f"version {SCHEMA_VERSION}: rebuild it."
            )
        if manifest.get("model_hash") != robot.model_hash:
            raise LibraryFileError(
                f"library file {path} was built for another robot model: rebuild it for this one."
            )
        try:
            library = cls(arrays, manifest.get("settings", {}), manifest["model_hash"], robot)
        except (LibraryFileError, ValueError, IndexError) as err:
            raise LibraryFileError(f"library file {path} is damaged: {err}") from err
        if library._digest() != manifest.get("arrays_sha256"):
            raise LibraryFileError(f"library file {path} is damaged: its checksum does not match.")
        return library


# The blended lookup's arithmetic around its two matrix-vector products (left to
# NumPy: its BLAS sums in another order than a loop, and the argmin must not move).


@numba.njit(cache=True)
def _blend_vectors(
    x: np.ndarray, sqrt_w: np.ndarray, w: float, vec: np.ndarray, vec_other: np.ndarray
) -> None:
    """The vectors the blended lookup's tables multiply, for the estimate x (nx,).

    With ``y = sqrt(D') x``: ``vec`` (3 + 2 nx,) ``= (1, w, w^2, y, w y)`` for a
    segment's ``table`` and ``vec_other`` (1 + nx,) ``= (1, y)`` for a cell's
    other knots (see :class:`_Segment` and :meth:`TrajectoryLibrary._index_blends`).
    """
    n = x.shape[0]
    vec[0], vec[1], vec[2] = 1.0, w, w * w
    vec_other[0] = 1.0
    for i in range(n):
        y = x[i] * sqrt_w[i]
        vec[3 + i] = y
        vec[3 + n + i] = w * y
        vec_other[1 + i] = y


@numba.njit(cache=True)
def _closest_knot(scaled: np.ndarray, x: np.ndarray, sqrt_w: np.ndarray) -> int:
    """The column of ``scaled`` (nx, n), knots times ``sqrt(D')``, nearest ``sqrt(D') x``.

    The paper's closest state under ``D' = diag(1, 1, 0.1, 0.1)`` (V.A): the squared
    distance summed over the state's components in order, the first of equal ones.
    """
    nx, n = scaled.shape
    y = np.empty(nx)
    for j in range(nx):
        y[j] = x[j] * sqrt_w[j]
    best, arg = math.inf, 0
    for k in range(n):
        e = scaled[0, k] - y[0]
        d = e * e
        for j in range(1, nx):
            e = scaled[j, k] - y[j]
            d += e * e
        if d < best:
            best, arg = d, k
    return arg


@numba.njit(cache=True)
def _blend_row(start: np.ndarray, delta: np.ndarray, k: int, w: float) -> np.ndarray:
    """``start[k] + w delta[k]``: a segment's blended knot k, a new (nx + nu + nu nx,) row."""
    out = np.empty(start.shape[1])
    for i in range(start.shape[1]):
        out[i] = start[k, i] + w * delta[k, i]
    return out
