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
import json
import logging
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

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


class LibraryFileError(ValueError):
    """A library file that cannot be used, with the reason in one sentence."""


@dataclass(frozen=True)
class Lookup:
    """The result of one lookup: the closest library state and its control law.

    Attributes:
        traj: Index of the trajectory chosen. knot: Index of the knot on it.
        x_bar: (nx,) closest state. u_bar: (nu,) its control [N m].
        K_bar: (nu, nx) its gain: ``u = u_bar - K_bar (x - x_bar)`` (eq. 7).
    """

    traj: int
    knot: int
    x_bar: np.ndarray
    u_bar: np.ndarray
    K_bar: np.ndarray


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
    :meth:`load` or :meth:`default`. Lookup is read-only and allocates little.

    Attributes:
        arrays: The arrays of :data:`ARRAYS` (read-only).
        settings: The build settings (JSON-serialisable).
        model_hash: Hash of the robot model the library was built for.
    """

    def __init__(self, arrays: dict[str, np.ndarray], settings: dict, model_hash: str) -> None:
        missing = [name for name in ARRAYS if name not in arrays]
        if missing:
            raise LibraryFileError(f"library arrays are missing {', '.join(missing)}.")
        self.arrays = {name: np.ascontiguousarray(arrays[name]) for name in ARRAYS}
        for a in self.arrays.values():
            a.flags.writeable = False
        self.settings = dict(settings)
        self.model_hash = model_hash
        self._check_shapes()
        self._index_cells()

    # ---------------------------------------------------------------- building

    @classmethod
    def from_arrays(
        cls, robot: Robot, arrays: dict[str, np.ndarray], settings: dict | None = None
    ) -> TrajectoryLibrary:
        """A library of the given arrays for ``robot``."""
        return cls(arrays, settings or {}, robot.model_hash)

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
        return cls(arrays, settings or {}, robot.model_hash)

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

    def _index_cells(self) -> None:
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
        self._knot_traj = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))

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

    def lookup(self, x_hat: np.ndarray, p_hat: float, r_hat: float) -> Lookup:
        """The control law for an estimate (paper V.A): region, then closest state.

        Args:
            x_hat: (nx,) state estimate. p_hat: push estimate [N]. r_hat: its location [m].
        """
        knots, scaled = self._cell(p_hat, r_hat)
        y = (x_hat * self._sqrt_w).tolist()
        dist = (scaled[0] - y[0]) ** 2
        for j in range(1, len(y)):
            dist += (scaled[j] - y[j]) ** 2
        i = int(knots[dist.argmin()])
        traj = int(self._knot_traj[i])
        a = self.arrays
        return Lookup(traj, i - int(a["offsets"][traj]), a["xs"][i], a["us"][i], a["K"][i])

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
            library = cls(arrays, manifest.get("settings", {}), manifest["model_hash"])
        except (LibraryFileError, ValueError, IndexError) as err:
            raise LibraryFileError(f"library file {path} is damaged: {err}") from err
        if library._digest() != manifest.get("arrays_sha256"):
            raise LibraryFileError(f"library file {path} is damaged: its checksum does not match.")
        return library
