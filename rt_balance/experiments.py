"""The paper's section VI, reproduced and extended: ``rt-balance reproduce``.

One call of :func:`reproduce` runs every experiment of the paper's section VI on
the simulated robot (:class:`rt_balance.plant.SimulatedRobot`: RK4 at 1 kHz, the
paper's sensor noise) and writes, under ``out_dir``:

* ``report.md``: each result beside the paper's own figure in one table, with
  the reason wherever they differ; the goals and whether they are met; the plots;
* ``results.json``: every figure of the report by name, for machines;
* ``fig*.png``: the plots (matplotlib, Agg backend);
* ``*.rrd``: rerun recordings of the three scenarios (library controller, estimator).

The experiments (paper figure numbers):

* Fig. 2: the control regions of the library's constant-torso-push trajectories
  and the library size at its C_limit.
* Figs. 4-8: a constant 42 N push at the head, 5 s: stick-figure frames every
  0.3 s, torques, angles, velocities, push estimates (true, estimated, library).
* Figs. 9-12: 50 N at the head for 0.5 s. Figs. 13-16: the 15/45/25 N sequence.
* Fig. 17: total cost of the library controller against the optimal controller
  for constant pushes at r = 0.353 m on the torso across the survivable range in
  both directions (the range is the bisection limit of
  :func:`rt_balance.trajopt.limits.max_recoverable_push`).
* The largest constant head push each controller holds, forward and backward:
  LQR gain scheduling, the library controller, and the best any controller could
  do (the bisection limit).
* Beyond the paper (:mod:`rt_balance.mismatch`): the library controller on a
  robot that is not its model (force-sensor offsets, mass errors).
* Beyond the paper (issue 8, :mod:`rt_balance.three_link`): the three-link human
  (ankle, knee, hip) beside the two-link human of the same mass and height:
  bisection limits, the squat strategy, its library, held push and step time.

Every closed-loop experiment runs twice: with the controllers' default
estimator (:class:`rt_balance.push_imm.PushImm`, EKFs of section V.B over push
locations; the controller sees only the noisy measurements) and with the true
state and push (``use_truth``), so the price of estimation shows. Result keys
say ``ekf`` for the estimated runs. The cost of a run is eq. (1) summed over its steps
with ``x_d`` the equilibrium of the true push at each step, plus the terminal
LQR value of the last state (the same total as :class:`rt_balance.cost.Cost`);
a run that falls costs infinity.

The bisection limits cost many trajectory optimisations: they are found in
parallel worker processes and cached between reports (see :class:`_Limits`);
the report lists any taken from the cache.

Files are first written into a hidden staging folder inside ``out_dir`` and
moved into place one by one (``os.replace``) at the end, ``report.md`` last, so
a run that is killed leaves the previous report whole.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from rt_balance.cost import Cost, lqr
from rt_balance.files import atomic_write
from rt_balance.plant import PAPER_NOISE_STD, PushProfile, SimulatedRobot
from rt_balance.robot import Robot

__all__ = [
    "PAPER",
    "ExperimentConfig",
    "Trace",
    "held_push_search",
    "held_push_searches",
    "largest_held_push",
    "reproduce",
    "run_cost",
    "simulate",
]

log = logging.getLogger(__name__)

PAPER: dict[str, Any] = {
    "library_size": 30,
    "lqr_forward_fall": 36.0,
    "library_forward_held": 55.0,
    "trajectory_for_42N": 39.5,
    "trajectories_for_sequence": (20.0, 39.5, 26.0),
    "c_limit": 1000.0,
}
"""The figures the paper states in section IV.C and VI, the yardstick of the report."""

TORSO_R = 0.353
"""Push location of Fig. 17 [m] on the torso."""

Progress = Callable[[int, int, str], None]
"""``progress(done, total, message)``: called after each stage of the report."""


@dataclass(frozen=True)
class ExperimentConfig:
    """How long and how finely each experiment runs.

    Attributes:
        quick: The small version for CI.
        constant_duration: Length of the 42 N run [s].
        pulse_duration: Length of the 50 N, 0.5 s run [s].
        sequence_hold: How long each push of the sequence lasts [s] (the last one
            is held to the end). sequence_duration: length of that run [s].
        fig17_points: Pushes per direction on the Fig. 17 grid.
        fig17_fraction: Largest push of the grid as a fraction of the bisection limit.
        horizon: Knots of the optimal controller's trajectories (and of a Fig. 17
            run, T each).
        hold_duration: A push is held when the robot stands this long under it [s].
        limit_tol: Resolution of the largest-held-push search [N].
        limit_step: Spacing of that search's upward scan [N] (None: bisection alone;
            see :func:`largest_held_push`).
        bisection_tol: Resolution of the recoverable-push limit [N].
        limit_controllers: Controllers whose largest held push is searched
            (``library_late``: :class:`rt_balance.controllers.PushToldLate`, the
            push told one step late, the estimator's yardstick).
        compute_limits: Find bisection limits missing from the cache (they cost many
            trajectory optimisations); False (quick) uses the cached ones only and
            goes without the others.
        seed: Seed of the sensor noise.
        frame_period: Time between stick-figure frames [s] (the paper's 0.3 s).
        mismatch_seeds: Seeds of the runs on a robot that is not the model
            (:mod:`rt_balance.mismatch`). mismatch_duration: Their length [s].
    """

    quick: bool = False
    constant_duration: float = 5.0
    pulse_duration: float = 5.0
    sequence_hold: float = 2.0
    sequence_duration: float = 8.0
    fig17_points: int = 6
    fig17_fraction: float = 0.97
    horizon: int = 300
    hold_duration: float = 5.0
    limit_tol: float = 0.5
    limit_step: float | None = 4.0
    bisection_tol: float = 0.5
    limit_controllers: tuple[str, ...] = (
        "lqr_truth",
        "lqr_ekf",
        "library_truth",
        "library_ekf",
        "library_late",
        "optimal_truth",
    )
    compute_limits: bool = True
    seed: int = 0
    frame_period: float = 0.3
    mismatch_seeds: tuple[int, ...] = (0, 1, 2)
    mismatch_duration: float = 3.0

    @classmethod
    def for_run(cls, quick: bool) -> ExperimentConfig:
        """The full report, or the small one for CI."""
        if not quick:
            return cls()
        return cls(
            quick=True,
            constant_duration=3.0,
            pulse_duration=3.0,
            sequence_hold=1.0,
            sequence_duration=3.0,
            fig17_points=1,
            fig17_fraction=0.6,
            hold_duration=2.5,
            mismatch_seeds=(0,),
            mismatch_duration=1.0,
            limit_tol=4.0,
            limit_step=None,
            bisection_tol=2.0,
            limit_controllers=("lqr_truth", "library_truth", "library_ekf"),
            compute_limits=False,
        )


# --------------------------------------------------------------------------- runs


@dataclass
class Trace:
    """Every signal of one closed-loop run, one row per 10 ms step.

    Attributes:
        name: What was run. controller: The controller's name. use_truth: It was
            given the true state and push.
        t: (K,) time of each step [s].
        x: (K+1, nx) true state at each step and after the last one.
        p, r: (K,) true push [N] and its location [m].
        x_hat: (K, nx) estimate. p_hat, r_hat: (K,) push estimate.
        x_bar: (K, nx), u_bar: (K, nu): the library's (or the law's) reference.
        u: (K, nu) the command [N m]. traj: (K,) library trajectory used (-1: none).
        compute: (K,) wall time of each controller step [s].
        fell: Why the robot fell, or None. fall_time: When [s], or None.
        cost: Total cost of eq. (1) plus the terminal value; inf after a fall.
        fallbacks: Steps whose torque came from the QP's fallback.
    """

    name: str
    controller: str
    use_truth: bool
    t: np.ndarray
    x: np.ndarray
    p: np.ndarray
    r: np.ndarray
    x_hat: np.ndarray
    p_hat: np.ndarray
    r_hat: np.ndarray
    x_bar: np.ndarray
    u_bar: np.ndarray
    u: np.ndarray
    traj: np.ndarray
    compute: np.ndarray
    fell: str | None
    fall_time: float | None
    cost: float = math.inf
    fallbacks: int = 0

    @property
    def balanced(self) -> bool:
        """The robot stood to the end."""
        return self.fell is None


class _Targets:
    """Equilibria ``x_d(p, r)`` and terminal LQR values, cached per push."""

    def __init__(self, robot: Robot, cost: Cost) -> None:
        self.robot, self.cost = robot, cost
        self._x: dict[tuple[float, float], np.ndarray] = {}
        self._P: dict[tuple[float, float], np.ndarray] = {}

    def x_d(self, p: float, r: float) -> np.ndarray:
        key = (float(p), float(r) if p else 0.0)
        if key not in self._x:
            self._x[key] = self.robot.equilibrium(key[0], r).x
        return self._x[key]

    def P(self, p: float, r: float) -> np.ndarray:
        key = (float(p), float(r) if p else 0.0)
        if key not in self._P:
            self._P[key] = lqr(self.robot, self.robot.equilibrium(key[0], r), self.cost).P
        return self._P[key]


def run_cost(robot: Robot, trace: Trace, cost: Cost | None = None) -> float:
    """Total cost of a run: eq. (1) over its steps plus the terminal LQR value.

    ``x_d`` at step k is the static equilibrium of the true push at step k; the
    terminal value is ``(x_K - x_d)' P (x_K - x_d)`` with ``P`` of the last push.

    Args:
        robot: The model. trace: The run. cost: The criterion (default: the paper's).

    Returns:
        The cost, or ``inf`` when the robot fell.
    """
    if not trace.balanced:
        return math.inf
    targets = _Targets(robot, cost or Cost.paper(robot))
    return _cost(targets, trace)


def _cost(targets: _Targets, trace: Trace) -> float:
    if not trace.balanced:
        return math.inf
    x_d = np.array([targets.x_d(p, r) for p, r in zip(trace.p, trace.r, strict=True)])
    running = targets.cost.running(trace.x[:-1], trace.u, x_d).sum()
    p_end, r_end = float(trace.p[-1]), float(trace.r[-1])
    d = trace.x[-1] - targets.x_d(p_end, r_end)
    return float(running + d @ targets.P(p_end, r_end) @ d)


class _TraceRecorder:
    """A loop recorder that keeps every step in arrays and passes it on to a rerun recording.

    Args:
        robot: The model. steps: Most steps of the run.
        recording: A :class:`rt_balance.recording.Recording`, or None.
    """

    def __init__(self, robot: Robot, steps: int, recording: Any | None = None) -> None:
        nx, nu = robot.nx, robot.nu
        self.recording = recording
        self.n = 0
        self.x = np.zeros((steps, nx))
        self.pr = np.zeros((steps, 2))
        self.x_hat, self.x_bar = np.zeros((steps, nx)), np.zeros((steps, nx))
        self.pr_hat = np.zeros((steps, 2))
        self.u_bar, self.u = np.zeros((steps, nu)), np.zeros((steps, nu))
        self.traj = np.full(steps, -1, dtype=int)
        self.compute = np.zeros(steps)

    def log_step(
        self, info: Any, truth: Any, t: float, cycle_time: float = math.nan, slack: float = math.nan
    ) -> None:
        """Keep one step (the :class:`rt_balance.loop.Recorder` protocol)."""
        i = self.n
        self.x[i] = truth.x
        self.pr[i] = truth.p, truth.r
        self.x_hat[i], self.pr_hat[i] = info.x_hat, (info.p_hat, info.r_hat)
        self.x_bar[i], self.u_bar[i], self.u[i] = info.x_bar, info.u_bar, info.u
        self.traj[i], self.compute[i] = info.traj, info.compute_time
        self.n += 1
        if self.recording is not None:
            self.recording.log_step(info, truth, t, cycle_time, slack)

    def close(self) -> Path | None:
        """Close the rerun recording, if any; return its file."""
        return None if self.recording is None else self.recording.close()


def simulate(
    robot: Robot,
    controller: Any,
    push: PushProfile,
    duration: float,
    *,
    seed: int = 0,
    noise_std: float = PAPER_NOISE_STD,
    tilt_tolerance: float = 0.0,
    name: str = "",
    recording: Path | None = None,
    targets: _Targets | None = None,
) -> Trace:
    """Run a controller on the simulated robot in the 100 Hz loop (simulated clock).

    The run stops at a fall (:func:`rt_balance.loop.run`).

    Args:
        robot: The model. controller: A :class:`rt_balance.controllers.Controller`.
        push: The push over time. duration: Length of the run [s].
        seed: Seed of the sensor noise. noise_std: Its standard deviation.
        tilt_tolerance: How far [m] the centre of pressure may pass a sole edge
            before the foot counts as tilted (0: :meth:`Robot.fell` exactly).
        name: Label of the run. recording: An ``.rrd`` file for a rerun recording
            of every signal, or None.
        targets: Cache of equilibria for the cost (shared between runs).

    Returns:
        The run's :class:`Trace` with its cost.
    """
    from rt_balance.loop import run

    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"the run's duration must be positive and finite, got {duration}.")
    sim = SimulatedRobot(robot, push, seed=seed, noise_std=noise_std, tilt_tolerance=tilt_tolerance)
    steps = round(duration / robot.T)
    rec = None
    if recording is not None:
        from rt_balance.recording import Recording

        rec = Recording(robot, recording, info=f"{name or push.name}: {controller.name}")
    keep = _TraceRecorder(robot, steps, rec)
    summary = run(sim, controller, steps, robot=robot, recorder=keep)
    n = keep.n
    xs = np.concatenate((keep.x[:n], sim.truth.x[None, :]))
    trace = Trace(
        name or push.name,
        str(getattr(controller, "name", type(controller).__name__)),
        bool(getattr(controller, "use_truth", False)),
        np.arange(n) * robot.T,
        xs,
        keep.pr[:n, 0],
        keep.pr[:n, 1],
        keep.x_hat[:n],
        keep.pr_hat[:n, 0],
        keep.pr_hat[:n, 1],
        keep.x_bar[:n],
        keep.u_bar[:n],
        keep.u[:n],
        keep.traj[:n],
        keep.compute[:n],
        summary.reason,
        summary.fell_at,
        fallbacks=int(summary.qp_fallbacks),
    )
    trace.cost = _cost(targets or _Targets(robot, Cost.paper(robot)), trace)
    return trace


def largest_held_push(
    held: Callable[[float], bool], upper: float, tol: float, step: float | None = None
) -> tuple[float, float, int]:
    """The largest push magnitude in ``[0, upper]`` up to which every push tried is held.

    Scans upward, ``step``, ``2 step``, ... (the last point ``upper``), to the first
    push that falls, then bisects between the last push held and it. A
    controller's verdicts need not be monotone in the push (the three-link
    human's library with the true state falls at 30-34 N and holds 36-42 N):
    the scan finds a fall wherever one lies on its grid, so a push that falls
    below one that is held ends the search there instead of hiding behind a
    bisection that never tries it. Between scan points and inside the final
    bracket the verdicts are assumed monotone. ``step=None`` (or ``step >=
    upper``) is the plain bisection of ``[0, upper]``, tried from ``upper`` down.

    Args:
        held: ``held(p)`` is True when the robot stands under a constant push of
            magnitude ``p`` [N] (the caller chooses the direction).
        upper: Largest magnitude tried [N]. tol: Resolution [N].
        step: Spacing of the upward scan [N]; None for bisection alone.

    Returns:
        ``(held, fell, runs)``: the largest magnitude up to which every push tried
        was held (0 if none), the smallest found to fall (``inf`` when every push
        tried up to ``upper`` was held), ``fell - held <= tol``; and the runs taken.
    """
    if not (upper > 0.0 and tol > 0.0) or (step is not None and not step > 0.0):
        raise ValueError(f"upper ({upper}), tol ({tol}) and step ({step}) must be positive.")
    spacing = upper if step is None else min(step, upper)
    lo, runs = 0.0, 0
    for k in range(1, math.ceil(upper / spacing - 1e-9) + 1):
        p = min(k * spacing, upper)
        runs += 1
        if not held(p):
            hi = p
            break
        lo = p
    else:
        return upper, math.inf, runs
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        runs += 1
        if held(mid):
            lo = mid
        else:
            hi = mid
    return lo, hi, runs


# --------------------------------------------------------------------------- report


@dataclass
class _Stages:
    """Progress of the report: logged, and passed to the caller's callback."""

    total: int
    progress: Progress | None
    done: int = 0
    t0: float = field(default_factory=time.perf_counter)
    seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        log.info("[%d/%d] %s ...", self.done + 1, self.total, name)
        yield
        self.done += 1
        self.seconds[name] = round(time.perf_counter() - start, 2)
        message = (
            f"{name} ({self.seconds[name]:.1f} s, {time.perf_counter() - self.t0:.0f} s in all)"
        )
        log.info("[%d/%d] done: %s", self.done, self.total, message)
        if self.progress is not None:
            self.progress(self.done, self.total, message)


class _Staging:
    """A hidden folder inside ``out_dir`` whose files move into place at the end."""

    def __init__(self, out_dir: Path) -> None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            self.dir = Path(tempfile.mkdtemp(prefix=".reproduce-", dir=out_dir))
        except OSError as err:
            raise ValueError(f"cannot write the report to {out_dir}: {err.strerror}.") from err
        self.out = out_dir
        self.files: list[str] = []

    def path(self, name: str) -> Path:
        self.files.append(name)
        return self.dir / name

    def commit(self) -> None:
        """Move every staged file into ``out_dir``, ``report.md`` last."""
        order = sorted(self.files, key=lambda n: (n == "report.md", n == "results.json", n))
        for name in order:
            src = self.dir / name
            if src.exists():
                os.replace(src, self.out / name)

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def _finite(v: float) -> float | None:
    """A JSON-safe number: None for inf or nan."""
    return float(v) if math.isfinite(v) else None


def _phases(push: PushProfile, duration: float) -> list[tuple[float, float, float, float]]:
    """The intervals of constant push ``(start, end, p, r)`` within ``[0, duration]``."""
    out: list[tuple[float, float, float, float]] = []
    t = 0.0
    for start, end, p, r in sorted(push.pulses):
        if start >= duration:
            break
        if start > t:
            out.append((t, start, 0.0, r))
        out.append((start, min(end, duration), p, r))
        t = min(end, duration)
    if t < duration:
        out.append((t, duration, 0.0, out[-1][3] if out else 0.0))
    return out


def _trace_summary(
    trace: Trace, push: PushProfile, library: Any | None, T: float
) -> dict[str, Any]:
    """The figures of one run: outcome, cost, estimates, trajectories used, timing.

    Per phase of constant push: the estimate at its end, the time after which the
    estimate stays within 2 N and 0.05 m of the truth (issue 5's bounds; None if
    it never settles), and the library trajectory used most in its second half.
    """
    end = len(trace.t) * T
    phases = []
    for start, stop, p, r in _phases(push, end):
        idx = np.flatnonzero((trace.t >= start) & (trace.t < stop))
        if idx.size == 0:
            continue
        ok = np.abs(trace.p_hat[idx] - p) <= 2.0
        if p != 0.0:
            ok &= np.abs(trace.r_hat[idx] - r) <= 0.05
        bad = np.flatnonzero(~ok)
        settle = 0.0 if bad.size == 0 else float(trace.t[idx[bad[-1]]] - start + T)
        settled = bool(bad.size == 0 or bad[-1] < idx.size - 1)
        late = idx[idx.size // 2 :]
        used = trace.traj[late]
        used = used[used >= 0]
        entry: dict[str, Any] = {
            "start": start,
            "end": stop,
            "p": p,
            "r": r,
            "p_hat_end": float(trace.p_hat[idx[-1]]),
            "r_hat_end": float(trace.r_hat[idx[-1]]),
            "estimate_settle_time": settle if settled else None,
        }
        if library is not None and used.size:
            best = int(np.bincount(used).argmax())
            entry["trajectory"] = best
            entry["trajectory_push"] = [float(v) for v in library.arrays["push"][best]]
        phases.append(entry)
    x_err = trace.x_hat - trace.x[:-1]
    return {
        "controller": trace.controller,
        "use_truth": trace.use_truth,
        "balanced": trace.balanced,
        "fell": trace.fell,
        "fall_time": trace.fall_time,
        "duration": end,
        "cost": _finite(trace.cost),
        "max_abs_torque": [float(v) for v in np.abs(trace.u).max(axis=0)],
        "final_state": [float(v) for v in trace.x[-1]],
        "state_error_rms": [float(v) for v in np.sqrt((x_err**2).mean(axis=0))],
        "qp_fallbacks": trace.fallbacks,
        "step_time_p50": float(np.percentile(trace.compute, 50)),
        "step_time_p99": float(np.percentile(trace.compute, 99)),
        "phases": phases,
    }


def _library_summary(library: Any) -> dict[str, Any]:
    """Size and control regions of the library (Fig. 2)."""
    a = library.arrays
    from rt_balance.library.store import KINDS

    kind = np.asarray(a["kind"])
    constant = np.flatnonzero(kind == KINDS.index("constant"))
    build = library.settings.get("build", {})
    regions = [
        {
            "trajectory": int(i),
            "p": float(a["push"][i][0]),
            "r": float(a["push"][i][1]),
            "p_lo": _finite(float(a["region"][i][0])),
            "p_hi": _finite(float(a["region"][i][1])),
            "r_lo": float(a["region"][i][2]),
            "r_hi": float(a["region"][i][3]),
        }
        for i in constant
    ]
    return {
        "size": int(library.size),
        "constant_push_trajectories": int(constant.size),
        "by_kind": {name: int(np.sum(kind == j)) for j, name in enumerate(KINDS)},
        "c_limit": build.get("c_limit"),
        "adaptive": bool(build.get("adaptive", True)),
        "r_grid": build.get("r_grid"),
        "regions": regions,
        "build": build,
        "chains": library.settings.get("chains", []),
    }


def _optimiser_digest() -> str:
    """SHA-256 of the trajectory optimiser's source (a cached limit holds for that code only)."""
    import rt_balance.trajopt as trajopt

    h = hashlib.sha256()
    for path in sorted(Path(trajopt.__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _compute_limit(robot: Robot, r: float, sign: int, tol: float, horizon: int) -> float:
    """One bisection limit [N] (a top-level function, so a worker process can run it)."""
    from rt_balance.trajopt.limits import max_recoverable_push

    return abs(max_recoverable_push(robot, r, direction=sign, tol=tol, horizon=horizon))


class _Limits:
    """The bisection limits of issue 3, computed in parallel and cached between reports.

    A limit costs tens of trajectory optimisations, so each one found is kept in
    ``cache_dir()/limits.json``, like the default library: under a key made of the
    robot model's hash, the push location and direction and the horizon, with the
    tolerance it was found to, the optimiser's source digest and the date. A
    request for a finer tolerance, or from a changed optimiser, computes it again
    (a better solver moves the limits: 59.7 to 69.1 N at the head when the SQP
    learnt to prove its QPs infeasible). The report lists the limits taken from
    the cache.
    """

    def __init__(self, robot: Robot, cfg: ExperimentConfig, use_cache: bool = True) -> None:
        from rt_balance.library.store import cache_dir

        self.robot, self.cfg = robot, cfg
        self.path = cache_dir() / "limits.json" if use_cache else None
        self.code = _optimiser_digest()
        self.values: dict[tuple[float, int], float] = {}
        self.cached: list[dict[str, Any]] = []
        self.computed: dict[str, float] = {}
        self.missing: list[str] = []

    @staticmethod
    def label(r: float, sign: int) -> str:
        """How a limit is named in the report."""
        return f"r = {r:.3f} m {'forward' if sign > 0 else 'backward'}"

    def _key(self, r: float, sign: int) -> str:
        text = f"{self.robot.model_hash}|{r:.6f}|{sign:+d}|{self.cfg.horizon}"
        return hashlib.sha256(text.encode()).hexdigest()[:24]

    def _read(self) -> dict[str, Any]:
        if self.path is None or not self.path.is_file():
            return {}
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def _from_cache(self, r: float, sign: int) -> float | None:
        known = self._read().get(self._key(r, sign))
        if not (
            isinstance(known, dict)
            and isinstance(known.get("value"), int | float)
            and isinstance(known.get("tol"), int | float)
            and known["tol"] <= self.cfg.bisection_tol
            and known.get("code") == self.code
        ):
            return None
        self.cached.append(
            {
                "limit": self.label(r, sign),
                "value": float(known["value"]),
                "tol": float(known["tol"]),
                "computed": known.get("date"),
            }
        )
        log.info("bisection limit %s: %.2f N (cached)", self.label(r, sign), known["value"])
        return float(known["value"])

    def prefetch(self, pushes: list[tuple[float, int]], workers: int) -> None:
        """Find every limit of ``pushes`` ``(r, sign)`` not cached, ``workers`` at a time."""
        prefetch_limits([(self, r, sign) for r, sign in pushes], workers)

    def _fail(self, r: float, sign: int, err: Exception) -> None:
        self.missing.append(self.label(r, sign))
        log.warning("bisection limit %s could not be found: %s", self.label(r, sign), err)

    def _store(self, r: float, sign: int, value: float, start: float) -> None:
        label = self.label(r, sign)
        self.values[(r, sign)] = value
        self.computed[label] = round(time.perf_counter() - start, 1)
        log.info("bisection limit %s: %.2f N (%.0f s)", label, value, self.computed[label])
        if self.path is not None:
            data = self._read()
            data[self._key(r, sign)] = {
                "value": value,
                "tol": self.cfg.bisection_tol,
                "code": self.code,
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            }
            self.path.parent.mkdir(parents=True, exist_ok=True)
            _write_text(self.path, json.dumps(data, indent=1))

    def get(self, r: float, sign: int) -> float | None:
        """The largest recoverable constant push magnitude [N] at r in direction sign.

        None when it is neither cached nor computed (``compute_limits`` off).
        """
        if (r, sign) not in self.values and self.label(r, sign) not in self.missing:
            self.prefetch([(r, sign)], 1)
        return self.values.get((r, sign))


def prefetch_limits(requests: list[tuple[_Limits, float, int]], workers: int) -> None:
    """Find every limit of ``requests`` ``(limits, r, sign)`` not cached, ``workers`` at a time.

    The requests may belong to different models (each :class:`_Limits` its own);
    the limits are computed in worker processes and stored, in the cache too, by
    this one, in the order given (put the slowest first). A limit already
    found, or already given up, is left as it is.
    """
    todo = []
    for limits, r, sign in requests:
        if (r, sign) in limits.values or limits.label(r, sign) in limits.missing:
            continue
        cached = limits._from_cache(r, sign)
        if cached is None:
            todo.append((limits, r, sign))
        else:
            limits.values[(r, sign)] = cached
    for limits, r, sign in [t for t in todo if not t[0].cfg.compute_limits]:
        limits.missing.append(limits.label(r, sign))
        log.info("bisection limit %s: not cached, not computed", limits.label(r, sign))
    todo = [t for t in todo if t[0].cfg.compute_limits]
    if not todo:
        return
    log.info(
        "finding %d bisection limits (trajectory optimisation, %d at a time)",
        len(todo),
        workers,
    )
    start = time.perf_counter()

    def arguments(limits: _Limits, r: float, sign: int) -> tuple:
        return limits.robot, r, sign, limits.cfg.bisection_tol, limits.cfg.horizon

    if workers > 1 and len(todo) > 1:
        import concurrent.futures as cf

        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo))) as pool:
            futures = {pool.submit(_compute_limit, *arguments(*t)): t for t in todo}
            for fut in cf.as_completed(futures):
                limits, r, sign = futures[fut]
                try:
                    limits._store(r, sign, fut.result(), start)
                except (ValueError, ArithmeticError) as err:
                    limits._fail(r, sign, err)
    else:
        for limits, r, sign in todo:
            try:
                value = _compute_limit(*arguments(limits, r, sign))
            except (ValueError, ArithmeticError) as err:
                limits._fail(r, sign, err)
            else:
                limits._store(r, sign, value, start)


def reproduce(
    out_dir: Path = Path("reports"),
    *,
    quick: bool = False,
    progress: Progress | None = None,
    library: Any | None = None,
    robot: Robot | None = None,
    cache_limits: bool = True,
    three_link: bool = True,
) -> dict:
    """Run the paper's section VI and beyond; write the report; return its results.

    Args:
        out_dir: Folder of ``report.md``, ``results.json``, the plots and recordings.
        quick: The small version for CI (fewer and shorter runs, coarser limits).
        progress: Called as ``progress(done, total, message)`` after each stage
            (progress is logged at INFO in any case).
        library: The trajectory library (default: ``TrajectoryLibrary.default(robot)``).
        robot: The model (default: ``Robot.paper()``).
        cache_limits: Keep the bisection limits (issue 3) between reports in the
            cache folder, keyed by the model and the horizon (see :class:`_Limits`);
            False computes them every time.
        three_link: Add the section of issue 8 (:mod:`rt_balance.three_link`): the
            three-link human beside the two-link human of its mass and height.

    Returns:
        The results, exactly as written to ``results.json``.

    Raises:
        ValueError: ``out_dir`` cannot be written.
    """
    from rt_balance.controllers import (
        BalanceController,
        LqrGainScheduling,
        OptimalController,
        PushToldLate,
    )

    t_start = time.perf_counter()
    cfg = ExperimentConfig.for_run(bool(quick))
    staging = _Staging(Path(out_dir))
    stages = _Stages(11 if three_link else 10, progress)
    try:
        robot = robot or Robot.paper()
        targets = _Targets(robot, Cost.paper(robot))
        limits = _Limits(robot, cfg, use_cache=cache_limits)
        results: dict[str, Any] = {
            "quick": cfg.quick,
            "config": cfg.__dict__.copy(),
            "machine": {
                "cpus": os.cpu_count(),
                "platform": platform.platform(),
                "python": platform.python_version(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            },
        }
        plots = _Plots(robot, staging)
        three_link_cfg = None
        three_link_limits: list[_Limits] = []
        if three_link:
            from rt_balance import three_link as tl

            three_link_cfg = tl.ThreeLinkConfig.for_run(cfg.quick)
            three_link_limits = tl.head_limits(three_link_cfg, cfg.horizon, cache_limits)
        with stages.stage("library"):
            if library is None:
                from rt_balance.library.store import TrajectoryLibrary

                library = TrajectoryLibrary.default(robot)
            results["fig2"] = _library_summary(library)
            plots.regions(library, "fig02_regions.png")

        def library_ctrl(use_truth: bool) -> Any:
            return BalanceController(robot, library, use_truth=use_truth)

        scenarios = {
            "fig4_8": (PushProfile.constant(42.0, robot.head), cfg.constant_duration),
            "fig9_12": (PushProfile.pulse(50.0, robot.head, 0.5), cfg.pulse_duration),
            "fig13_16": (
                PushProfile.sequence((15.0, 45.0, 25.0), robot.head, hold=cfg.sequence_hold),
                cfg.sequence_duration,
            ),
        }
        for key, (push, duration) in scenarios.items():
            with stages.stage(f"scenario {key}: {push.name}"):
                entry: dict[str, Any] = {"push": push.name, "duration": duration}
                for mode, use_truth in (("ekf", False), ("truth", True)):
                    rrd = None if use_truth else f"{key}.rrd"
                    trace = simulate(
                        robot,
                        library_ctrl(use_truth),
                        push,
                        duration,
                        seed=cfg.seed,
                        name=f"{key} {mode}",
                        recording=None if rrd is None else staging.path(rrd),
                        targets=targets,
                    )
                    entry[mode] = _trace_summary(trace, push, library, robot.T)
                    if rrd is not None:
                        entry[mode]["recording"] = rrd
                        entry["plots"] = plots.scenario(key, trace, push, cfg.frame_period)
                results[key] = entry

        with stages.stage("bisection limits: the largest recoverable pushes"):
            pairs = ((robot.head, -1), (robot.head, 1), (TORSO_R, -1), (TORSO_R, 1))
            ours = [(limits, r, sign) for r, sign in pairs]
            theirs = [(lim, lim.robot.head, 1) for lim in three_link_limits]
            # With the three-link section's, side by side, the slowest first
            # (measured: 110, 110, 72, 68, 57 and 40 s).
            requests = ours[:1] + theirs[:1] + ours[1:3] + theirs[1:] + ours[3:]
            prefetch_limits(requests, workers=os.cpu_count() or 1)
            results["bisection_cache"] = {
                "cached": limits.cached,
                "computed_seconds": limits.computed,
                "missing": limits.missing,
            }
        with stages.stage("limits: largest constant head push held, both directions"):
            results["limits"] = _limits(
                robot,
                library,
                cfg,
                limits,
                targets,
                (BalanceController, LqrGainScheduling, OptimalController, PushToldLate),
            )
        with stages.stage("fig17: library against optimal at r = 0.353 m"):
            results["fig17"] = _fig17(
                robot, library, cfg, limits, targets, OptimalController, BalanceController
            )
            plots.fig17(results["fig17"], "fig17_cost.png")
        with stages.stage("a robot that is not its model: sensor offsets, mass errors"):
            from rt_balance.mismatch import mismatch_section

            results["mismatch"] = mismatch_section(
                robot, library, seeds=cfg.mismatch_seeds, duration=cfg.mismatch_duration
            )
        if three_link_cfg is not None:
            with stages.stage("three-link human: limits, squat, library (issue 8)"):
                section = tl.three_link_section(
                    three_link_cfg,
                    plots,
                    horizon=cfg.horizon,
                    seed=cfg.seed,
                    use_cache=cache_limits,
                    limits=three_link_limits,
                )
                section["goals"] = tl.goals(section)
                results["three_link"] = section
        with stages.stage("goals and comparison"):
            results["goals"] = _goals(results)
            results["comparison"] = _comparison(results)
        with stages.stage("write report"):
            results["stage_seconds"] = dict(stages.seconds)
            results["total_seconds"] = round(time.perf_counter() - t_start, 1)
            results["goals"]["report_time"] = _time_goal(results)
            results["plots"] = sorted(n for n in staging.files if n.endswith(".png"))
            _write_json(staging.path("results.json"), results)
            _write_text(staging.path("report.md"), _markdown(results))
        staging.commit()
    finally:
        staging.discard()
    log.info("report written to %s in %.0f s", out_dir, time.perf_counter() - t_start)
    return results


def held_push_search(
    robot: Robot,
    make: Callable[[], Any],
    r: float,
    upper: float,
    tol: float,
    step: float | None,
    hold_duration: float,
    seed: int,
    targets: _Targets | None = None,
) -> tuple[float, float, int]:
    """One largest-held-push search (:func:`largest_held_push`) for one controller.

    A top-level function, so that a worker process can run it. ``make()``
    builds the controller once (its warm starts carry over between runs, as
    when searched in one process); the push is constant at ``r`` on the push
    link, ``upper``'s sign its direction.

    Returns:
        ``(held, fell, runs)`` with the magnitudes [N] as :func:`largest_held_push`'s.
    """
    ctrl, sign = make(), math.copysign(1.0, upper)

    def held(p: float) -> bool:
        push = PushProfile.constant(sign * p, r)
        return simulate(robot, ctrl, push, hold_duration, seed=seed, targets=targets).balanced

    return largest_held_push(held, abs(upper), tol, step)


def held_push_searches(
    jobs: dict[Any, tuple], workers: int | None = None
) -> dict[Any, tuple[float, float, int]]:
    """:func:`held_push_search` for each of ``jobs`` (name: its arguments), side by side.

    ``workers`` processes (default: the machine's cores); the searches are
    independent and each gives what it gives in one process. Submitted in the
    order given, so put the slowest first.
    """
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        return {name: held_push_search(*args) for name, args in jobs.items()}
    import concurrent.futures as cf

    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {name: pool.submit(held_push_search, *args) for name, args in jobs.items()}
        return {name: fut.result() for name, fut in futures.items()}


def _limits(
    robot: Robot,
    library: Any,
    cfg: ExperimentConfig,
    limits: _Limits,
    targets: _Targets,
    controllers: tuple[Any, Any, Any, Any],
    workers: int | None = None,
) -> dict[str, Any]:
    """Largest constant head push held by each controller, forward and backward.

    ``controllers``: the library controller's, LQR gain scheduling's, the
    optimal controller's and :class:`rt_balance.controllers.PushToldLate`'s
    classes (``library_late``: the true state with the push told one step
    late, the estimator's yardstick). The optimal
    controller (``optimal_truth``: the optimal trajectory for the true push
    from the true state, followed with its gains) keeps the library's
    execution margins, so that it stands for the best the library could be on
    the simulated robot. The searches run
    side by side (:func:`held_push_searches`, ``workers`` processes), the
    optimal controller's first (each of its runs solves a trajectory).
    """
    balance, lqr_gs, optimal, told_late = controllers
    build = library.settings.get("build", {})
    margins = {"cop_margin": build.get("cop_margin"), "angle_margin": build.get("angle_margin")}
    out: dict[str, Any] = {"r": robot.head, "hold_duration": cfg.hold_duration}
    if "optimal_truth" in cfg.limit_controllers:
        out["optimal_truth_margins"] = margins  # None: the optimiser's own
    makers = {
        "optimal_truth": partial(optimal, robot, horizon=cfg.horizon, **margins),
        "lqr_truth": partial(lqr_gs, robot, use_truth=True),
        "lqr_ekf": partial(lqr_gs, robot, use_truth=False),
        "library_truth": partial(balance, robot, library, use_truth=True),
        "library_ekf": partial(balance, robot, library, use_truth=False),
        "library_late": partial(told_late, robot, library, 1),
    }
    directions = (("forward", 1), ("backward", -1))
    bounds = {direction: limits.get(robot.head, sign) for direction, sign in directions}
    jobs = {}
    for name, make in makers.items():
        if name not in cfg.limit_controllers:
            continue
        for direction, sign in directions:
            bound = bounds[direction]
            upper = max(1.2 * bound, 10.0) if bound is not None else _SEARCH_WITHOUT_LIMIT
            jobs[name, direction] = (
                robot,
                make,
                robot.head,
                sign * upper,
                cfg.limit_tol,
                cfg.limit_step,
                cfg.hold_duration,
                cfg.seed,
                targets,
            )
    found = held_push_searches(jobs, workers)
    for direction, _ in directions:
        bound = bounds[direction]
        entry: dict[str, Any] = {"bisection": bound}
        for name in cfg.limit_controllers:
            value, fell, runs = found[name, direction]
            entry[name] = value
            entry[f"{name}_falls_at"] = _finite(fell)
            entry[f"{name}_beyond_search"] = not math.isfinite(fell)
            entry[f"{name}_runs"] = runs
            entry[f"{name}_fraction_of_bisection"] = value / bound if bound else None
            log.info("%s %s: holds %.1f N (bisection limit %s N)", direction, name, value, bound)
        out[direction] = entry
    return out


def _fig17(
    robot: Robot,
    library: Any,
    cfg: ExperimentConfig,
    limits: _Limits,
    targets: _Targets,
    optimal: Any,
    balance: Any,
    workers: int | None = None,
) -> dict[str, Any]:
    """Costs of the library controller and of the optimal controller over a push grid.

    ``optimal``, ``balance``: the optimal and the library controllers'
    classes. The two directions run side by side (:func:`_fig17_chain`,
    ``workers`` processes, default the machine's cores).
    """
    pushes: list[float] = []
    bounds: dict[str, float | None] = {}
    ranges: dict[str, str] = {}
    for direction, sign in (("forward", 1), ("backward", -1)):
        bound = limits.get(TORSO_R, sign)
        bounds[direction] = bound
        if bound is None:
            bound = _library_reach(library, TORSO_R, sign)
            ranges[direction] = "library"
        else:
            ranges[direction] = "bisection"
        n = cfg.fig17_points
        pushes += [sign * bound * cfg.fig17_fraction * (i + 1) / n for i in range(n)]
    chains = [sorted((p for p in pushes if p * sign > 0), key=abs) for sign in (-1, 1)]
    jobs = [(robot, library, cfg, targets, chain, optimal, balance) for chain in chains if chain]
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers > 1:
        import concurrent.futures as cf

        with cf.ProcessPoolExecutor(max_workers=workers) as pool:
            found = list(pool.map(_fig17_chain, *zip(*jobs, strict=True)))
    else:
        found = [_fig17_chain(*job) for job in jobs]
    rows = sorted((row for chain in found for row in chain), key=lambda row: row["p"])
    out: dict[str, Any] = {"r": TORSO_R, "bisection": bounds, "range_from": ranges, "rows": rows}
    held = [row for row in rows if row["optimal"] is not None]
    out["optimal_falls"] = len(rows) - len(held)
    for name in ("library_truth", "library_nearest_truth", "library_ekf"):
        excess = [
            math.inf if row[name] is None else row[name] / row["optimal"] - 1.0 for row in held
        ]
        out[f"{name}_falls"] = sum(row[name] is None for row in rows)
        out[f"{name}_mean_excess"] = _finite(float(np.mean(excess))) if excess else None
        out[f"{name}_max_excess"] = _finite(float(np.max(excess))) if excess else None
    return out


def _fig17_chain(
    robot: Robot,
    library: Any,
    cfg: ExperimentConfig,
    targets: _Targets,
    pushes: list[float],
    optimal: Any,
    balance: Any,
) -> list[dict[str, Any]]:
    """The rows of Fig. 17 (:func:`_fig17_row`) for ``pushes`` [N] of one sign, smallest first.

    Each push's optimum is warm-started from the last feasible one. A
    top-level function, so that a worker process can run it.
    """
    from rt_balance.trajopt.optimal import optimal_trajectory

    rows = []
    x0 = np.zeros(robot.nx)
    warm = None
    for p in pushes:
        model = None
        if warm is not None:
            model = optimal_trajectory(robot, x0, (p, TORSO_R), cfg.horizon, warm_start=warm)
        if model is None or not model.feasible:
            model = optimal_trajectory(robot, x0, (p, TORSO_R), cfg.horizon)
        if model.feasible:
            warm = model
        rows.append(_fig17_row(robot, library, cfg, targets, p, model, optimal, balance))
    return rows


_SEARCH_WITHOUT_LIMIT = 100.0
"""Largest push [N] a held-push search tries when no bisection limit is at hand."""


def _library_reach(library: Any, r: float, sign: int) -> float:
    """The furthest push [N] in direction sign that the library's regions cover at r.

    The stand-in for the bisection limit in a quick report without one: the
    adaptive build stops where no feasible optimum exists, near the limit.
    """
    from rt_balance.library.store import KINDS

    a = library.arrays
    reg = np.asarray(a["region"])
    rows = (np.asarray(a["kind"]) == KINDS.index("constant")) & (reg[:, 2] <= r) & (r <= reg[:, 3])
    edges = reg[rows][:, :2].ravel() * sign
    edges = edges[np.isfinite(edges) & (edges > 0.0)]
    pushes = np.asarray(a["push"])[rows][:, 0] * sign
    reach = max(edges.max(initial=0.0), pushes.max(initial=0.0))
    return float(reach) if reach > 0.0 else 10.0


def _fig17_row(
    robot: Robot,
    library: Any,
    cfg: ExperimentConfig,
    targets: _Targets,
    p: float,
    model: Any,
    optimal: Any,
    balance: Any,
) -> dict[str, Any]:
    """One push of Fig. 17: the optimal and the library controllers on the simulated robot.

    The library controller runs with its default law (the blend) on the true
    state and on the estimate, and with the paper's nearest-trajectory law on
    the true state.
    """
    push = PushProfile.constant(p, TORSO_R)
    row: dict[str, Any] = {
        "p": p,
        "optimal_model": _finite(model.cost) if model.feasible else None,
        "optimal_status": str(model.status),
    }
    runs = {
        "optimal": optimal(robot, horizon=cfg.horizon),
        "library_truth": balance(robot, library, use_truth=True),
        "library_nearest_truth": balance(robot, library, use_truth=True, law="nearest"),
        "library_ekf": balance(robot, library, use_truth=False),
    }
    for name, ctrl in runs.items():
        trace = simulate(robot, ctrl, push, cfg.horizon * robot.T, seed=cfg.seed, targets=targets)
        row[name] = _finite(trace.cost)
        row[f"{name}_fell"] = trace.fell
    for name in ("library_truth", "library_nearest_truth", "library_ekf"):
        c, c_opt = row[name], row["optimal"]
        row[f"{name}_ratio"] = c / c_opt if c is not None and c_opt else None
    log.info(
        "fig17 p = %+.1f N: optimal %s, library %s (true state), %s (estimator)",
        p,
        row["optimal"],
        row["library_truth"],
        row["library_ekf"],
    )
    return row


def _goals(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's goals, each with its measured value and whether it is met."""
    f17 = results["fig17"]
    goals: dict[str, Any] = {}
    for mode in ("truth", "ekf"):
        mean, worst = f17[f"library_{mode}_mean_excess"], f17[f"library_{mode}_max_excess"]
        goals[f"fig17_mean_within_5pct_{mode}"] = {
            "value": mean,
            "target": 0.05,
            "met": mean is not None and mean <= 0.05,
        }
        goals[f"fig17_worst_within_20pct_{mode}"] = {
            "value": worst,
            "target": 0.20,
            "met": worst is not None and worst <= 0.20,
        }
    for direction in ("forward", "backward"):
        entry = results["limits"][direction]
        frac = entry["library_ekf_fraction_of_bisection"]
        goals[f"library_ekf_limit_within_5pct_{direction}"] = {
            "value": frac,
            "target": 0.95,
            "met": frac is not None and frac >= 0.95,
        }
    return goals


def _time_goal(results: dict[str, Any]) -> dict[str, Any]:
    """The report's own time goal: the full report within 10 minutes (quick: 60 s)."""
    target = 60.0 if results["quick"] else 600.0
    return {
        "value": results["total_seconds"],
        "target": target,
        "met": results["total_seconds"] <= target,
    }


def _comparison(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows of the paper-versus-ours table, each with the reason where they differ."""
    lib = results["fig2"]
    fwd = results["limits"]["forward"]
    fwd_hold = results["limits"]["hold_duration"]
    rows: list[dict[str, Any]] = []

    def add(what: str, paper: Any, ours: Any, same: bool, why: str) -> None:
        rows.append({"what": what, "paper": paper, "ours": ours, "agree": same, "why": why})

    size = lib["constant_push_trajectories"]
    add(
        f"Library size, constant torso pushes, C_limit {lib['c_limit']}",
        PAPER["library_size"],
        size,
        size == PAPER["library_size"],
        "The paper gives neither its grid of push locations nor its push step; ours "
        + (
            f"grows along r = {lib['r_grid']} m by the rule of IV.C (C_limit {lib['c_limit']}). "
            "The count depends on both and on where the search stops (a region narrower than "
            "min_region, or no feasible optimum)."
            if lib["adaptive"]
            else f"is a uniform grid (IV.A) over r = {lib['r_grid']} m, not the adaptive one."
        ),
    )
    lqr_fall = fwd["lqr_truth_falls_at"]
    close = lqr_fall is not None and abs(lqr_fall - PAPER["lqr_forward_fall"]) <= 2.0
    add(
        "LQR gain scheduling, given the true state: smallest forward head push it falls at [N]",
        PAPER["lqr_forward_fall"],
        lqr_fall,
        close,
        "The fall depends on the foot (its length and the ankle at sole height, not given "
        "in the paper), on the torque QP's centre-of-pressure margin, on the fall test "
        f"(joint limits, CoP off the sole) and on the hold time ({fwd_hold:g} s here); the "
        f"the search resolves it to {results['config']['limit_tol']:g} N.",
    )
    held = fwd["library_ekf"]
    add(
        "Library controller with the estimator: largest forward head push held [N]",
        PAPER["library_forward_held"],
        round(held, 1),
        held >= PAPER["library_forward_held"],
        f"The paper's controller held 'up to 55 N'. Here the optimiser certifies recovery "
        f"only up to {_fmt(fwd['bisection'])} N (the bisection limit) and the library controller "
        f"holds {fwd.get('library_truth', math.nan):.1f} N given the true state: the paper's "
        "figure needs a foot or fall rule it does not state (ours: a 0.2 m sole, the ankle at "
        "sole height, any CoP excursion past an edge is a fall). The gap between the true "
        "state and the estimator is the price of estimation"
        + (
            f"; told the push one step late the true state holds {fwd['library_late']:.1f} N "
            "(no estimator can know where a push lands at its first measurement: the section "
            "on the largest push held)."
            if "library_late" in fwd
            else "."
        ),
    )

    def used(mode: str) -> float | None:
        phases = [ph for ph in results["fig4_8"][mode]["phases"] if ph["p"] != 0.0]
        push = phases[0].get("trajectory_push") if phases else None
        return None if push is None else push[0]

    used_p, used_truth = used("ekf"), used("truth")
    add(
        "Trajectory used for the 42 N head push, estimator [N]",
        PAPER["trajectory_for_42N"],
        used_p,
        used_p is not None and abs(used_p - PAPER["trajectory_for_42N"]) <= 1.0,
        "The trajectory chosen is the one whose control region (Fig. 2) holds the estimate; "
        "our regions come from our library build, so their boundaries differ from the "
        f"paper's (with the true state: {_fmt(used_truth)} N).",
    )
    seq = [
        ph.get("trajectory_push", [None])[0]
        for ph in results["fig13_16"]["ekf"]["phases"]
        if ph["p"] != 0.0
    ]
    add(
        "Trajectories used for the 15/45/25 N sequence [N]",
        list(PAPER["trajectories_for_sequence"]),
        seq,
        len(seq) == 3
        and all(
            s is not None and abs(s - t) <= 1.0
            for s, t in zip(seq, PAPER["trajectories_for_sequence"], strict=True)
        ),
        "As for the 42 N push: the regions of our library decide.",
    )
    for key, label in (
        ("fig4_8", "42 N constant head push"),
        ("fig9_12", "50 N head push for 0.5 s"),
        ("fig13_16", "15/45/25 N sequence"),
    ):
        ok = results[key]["ekf"]["balanced"]
        add(
            f"{label}: keeps balance (estimator)",
            "yes",
            "yes" if ok else f"no ({results[key]['ekf']['fell']})",
            ok,
            "" if ok else "See the scenario's plots and recording.",
        )
    f17 = results["fig17"]
    worst = f17["library_truth_max_excess"]
    nearest = _pct_pair(
        f17["library_nearest_truth_mean_excess"], f17["library_nearest_truth_max_excess"]
    )
    add(
        "Fig. 17: library cost above optimal, mean / worst (true state)",
        "close to optimal near library pushes, worse far from them",
        _pct_pair(f17["library_truth_mean_excess"], worst),
        worst is not None and worst <= 0.20,
        "The paper gives the comparison as a plot only. Its law follows the nearest "
        "library trajectory, made for another push, and the cost grows with the distance "
        "to it (here, with the paper's law: mean / worst "
        f"{nearest}). "
        "The default law blends the two trajectories around the push, which follows the "
        "optimal family to first order (the library controller fell under "
        f"{f17['library_truth_falls']} of the {len(f17['rows'])} pushes).",
    )
    return rows


def _search_words(cfg: dict[str, Any]) -> str:
    """How a largest-held-push search went (:func:`largest_held_push`), as a sentence."""
    tol, step = cfg["limit_tol"], cfg.get("limit_step")
    if step is None:
        return f"found by bisection to {tol:g} N."
    return (
        f"found by an upward scan in {step:g} N steps to the first push that falls, then "
        f"bisection to {tol:g} N, so every push tried up to the value held (the verdicts "
        "need not be monotone in the push)."
    )


def _limits_markdown(results: dict[str, Any]) -> list[str]:
    """The report's section on the largest constant head push held, as Markdown lines."""
    lim = results["limits"]
    lines = [
        "",
        "## Largest constant head push held",
        "",
        f"Constant push at the head (r = {lim['r']:.3f} m), held when the robot stands for "
        f"{lim['hold_duration']:g} s; {_search_words(results['config'])} "
        "The bisection limit is the largest push from which any controller can recover "
        "(trajectory optimisation on the model)."
        + (
            " The optimal controller follows the optimum itself, planned on that model "
            "(the semi-implicit Euler step of eq. 2) from the true state for the true push, "
            "on the simulated robot (RK4, finer): what it holds measures how much of the "
            "bisection limit survives the difference between the two. (The optimiser keeps "
            "the centre of pressure on the sole at the start of each held interval; the "
            "simulated robot's fall test also looks along the interval and at its end.)"
            if "optimal_truth" in lim["forward"]
            else ""
        ),
        "",
        "| controller | forward held [N] | forward falls at [N] | backward held [N] | "
        "backward falls at [N] | forward / limit | backward / limit |",
        "|---|---|---|---|---|---|---|",
    ]
    fwd, bwd = lim["forward"], lim["backward"]
    lines.append(
        f"| any (bisection limit) | {_fmt(fwd['bisection'])} | | {_fmt(bwd['bisection'])} | | | |"
    )
    for name, label in (
        ("lqr_truth", "LQR gain scheduling, true state"),
        ("lqr_ekf", "LQR gain scheduling, estimator"),
        ("library_truth", "library controller, true state"),
        ("library_ekf", "library controller, estimator"),
        ("library_late", "library controller, true state, push told one step late"),
        ("optimal_truth", _optimal_label(lim.get("optimal_truth_margins", {}))),
    ):
        if name not in fwd:
            continue
        cells = []
        for entry in (fwd, bwd):
            falls = entry[f"{name}_falls_at"]
            cells += [
                f"{entry[name]:.1f}",
                "beyond the search" if falls is None else f"{falls:.1f}",
            ]
        fracs = [_share(e[f"{name}_fraction_of_bisection"]) for e in (fwd, bwd)]
        lines.append(f"| {label} | {' | '.join(cells)} | {fracs[0]} | {fracs[1]} |")
    beyond = [
        f"{label} {direction} ({entry[name]:.1f} N)"
        for direction, entry in (("forward", fwd), ("backward", bwd))
        for name, label in (
            ("lqr_truth", "LQR, true state"),
            ("lqr_ekf", "LQR, estimator"),
            ("library_truth", "library, true state"),
            ("library_ekf", "library, estimator"),
            ("library_late", "library, push told late"),
            ("optimal_truth", "optimal, true state"),
        )
        if name in entry and entry["bisection"] is not None and entry[name] > entry["bisection"]
    ]
    if beyond:
        lines += [
            "",
            "Held beyond the bisection limit: " + "; ".join(beyond) + ". The bisection limit "
            "is the largest push for which the optimiser certifies a trajectory meeting every "
            "limit over its horizon; just above it the optimiser reported no feasible "
            "trajectory, yet a controller held the push on the simulated robot (RK4, not the "
            "optimiser's semi-implicit Euler step, and judged by the fall test rather than the "
            "optimiser's tolerances). The limit is then a lower bound on what can be "
            "recovered, not an upper one.",
        ]
    if "library_late" in fwd and "library_ekf" in fwd:
        shares = [
            _share(e["library_ekf"] / e["library_late"] if e["library_late"] else None)
            for e in (fwd, bwd)
        ]
        lines += [
            "",
            "Told the push one step late, the library controller on the true state holds "
            f"{fwd['library_late']:.1f} N forward and {bwd['library_late']:.1f} N backward; "
            f"with the estimator it holds {shares[0]} and {shares[1]} of that. That row is "
            "the estimator's yardstick: at a push's first measurement only the ankle's f_x has "
            "moved (upright at rest f_z sees the accelerations only through the velocities, "
            "squared, and the angles have not moved), one number for the push's size and "
            "place, and a forward push at the head moves it as a backward one low on the torso "
            "does, which asks for an ankle torque of the other sign. No estimator can give the "
            "first step's torque, only hedge it. The row is not a strict bound: what the "
            "controller holds after a zero first step also depends on how it meets the next "
            "step's torque (see the README).",
        ]
    return lines


def _optimal_label(margins: dict[str, float | None]) -> str:
    """The optimal controller's row label, with the margins its plans kept."""
    if margins.get("cop_margin") is None and margins.get("angle_margin") is None:
        return "optimal controller, true state (the optimiser's margins)"
    cop, angle = margins.get("cop_margin") or 0.0, margins.get("angle_margin") or 0.0
    return (
        f"optimal controller, true state (the library's margins: CoP {1000 * cop:g} mm, "
        f"joints {angle:g} rad)"
    )


def _pct(v: float | None) -> str:
    """A cost excess as a percentage; None (a fall where the optimal held) as 'fell'."""
    return "fell" if v is None else f"{100.0 * v:+.1f}%"


def _share(v: float | None) -> str:
    """A fraction as a whole percentage, or a dash."""
    return "—" if v is None else f"{100.0 * v:.0f}%"


def _pct_pair(a: float | None, b: float | None) -> str:
    return f"{_pct(a)} / {_pct(b)}"


# --------------------------------------------------------------------------- files


def _write_text(path: Path, text: str) -> None:
    """Write a text file atomically."""
    with atomic_write(path, "w") as f:
        f.write(text)


def _write_json(path: Path, results: dict[str, Any]) -> None:
    _write_text(path, json.dumps(results, indent=2, default=_json_default, allow_nan=False) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    if isinstance(v, list):
        return ", ".join(_fmt(a, digits) for a in v)
    return str(v)


def _markdown(results: dict[str, Any]) -> str:
    """The report: comparison table, goals, limits, Fig. 17, scenarios, timing."""
    lines = [
        "# Standing balance with a trajectory library: the paper's section VI, reproduced",
        "",
        f"Generated by `rt-balance reproduce{' --quick' if results['quick'] else ''}` in "
        f"{results['total_seconds']:.0f} s. Every number below is measured in this run; "
        "`results.json` holds them all by name.",
        "",
        "Every run is the 100 Hz loop on the simulated robot (RK4 at 1 kHz, the paper's sensor "
        "noise, seed {seed}). A run falls when a joint leaves its limits, the centre of "
        "pressure passes a sole edge by any amount or the foot lifts. 'estimator': the "
        "controller sees only the noisy measurements, through the IMM of EKFs over push "
        "locations; 'true state': it is given the true state and push. "
        "Cost: eq. (1) with x_d the equilibrium of the true push at each step, plus the "
        "terminal LQR value; a fall costs infinity.".format(seed=results["config"]["seed"]),
        "",
    ]
    if results["quick"]:
        lines += [
            "**Quick version** (CI): shorter runs, a coarse search for the largest held push, "
            "no LQR-with-estimator search, a Fig. 17 grid of one push each way and only the "
            "bisection limits already cached. Run without `--quick` for the full report.",
            "",
        ]
    lines += ["## The paper beside this implementation", ""]
    lines += ["| result | paper | ours | agree | why they differ |", "|---|---|---|---|---|"]
    for row in results["comparison"]:
        why = "" if row["agree"] else row["why"]
        lines.append(
            f"| {row['what']} | {_fmt(row['paper'])} | {_fmt(row['ours'])} | "
            f"{_fmt(row['agree'])} | {why} |"
        )
    lines += ["", "## Goals", "", "| goal | measured | met |", "|---|---|---|"]
    names = {
        "fig17_mean_within_5pct_truth": "Fig. 17 mean cost above optimal ≤ 5% (true state)",
        "fig17_worst_within_20pct_truth": "Fig. 17 worst cost above optimal ≤ 20% (true state)",
        "fig17_mean_within_5pct_ekf": "Fig. 17 mean cost above optimal ≤ 5% (estimator)",
        "fig17_worst_within_20pct_ekf": "Fig. 17 worst cost above optimal ≤ 20% (estimator)",
        "library_ekf_limit_within_5pct_forward": "estimated-state limit ≥ 95% of bisection, fwd",
        "library_ekf_limit_within_5pct_backward": "estimated-state limit ≥ 95% of bisection, back",
        "report_time": "the whole report within 10 min (quick: 60 s) [s]",
    }
    for key, goal in results["goals"].items():
        v = goal["value"]
        if key.startswith("fig17"):
            shown = _pct(v)
        elif key == "report_time":
            shown = f"{v:.0f}"
        else:
            shown = "—" if v is None else f"{100 * v:.1f}%"
        lines.append(f"| {names.get(key, key)} | {shown} | {_fmt(goal['met'])} |")

    lines += _limits_markdown(results)
    fwd = results["limits"]["forward"]
    cache = results["bisection_cache"]
    if cache["cached"]:
        items = []
        for c in cache["cached"]:
            items.append(f"{c['limit']} ({c['value']:.1f} N to {c['tol']:g} N, {c['computed']})")
        lines += [
            "",
            "Bisection limits taken from the cache of an earlier report for the same robot "
            f"model and horizon: {'; '.join(items)}.",
        ]
    if cache["missing"]:
        lines += [
            "",
            "Bisection limits not at hand (the quick report computes none): "
            f"{', '.join(cache['missing'])}; run the full report once to find them.",
        ]
    if cache["computed_seconds"]:
        spent = ", ".join(f"{k} {v:.0f} s" for k, v in cache["computed_seconds"].items())
        lines += ["", f"Bisection limits computed in this run: {spent}."]

    f17 = results["fig17"]
    lines += [
        "",
        "## Fig. 17: library controller against the optimal controller",
        "",
        f"Constant pushes at r = {f17['r']} m on the torso, up to "
        f"{100 * results['config']['fig17_fraction']:.0f}% of the bisection limit in each "
        f"direction (forward {_fmt(f17['bisection']['forward'])} N, backward "
        f"{_fmt(f17['bisection']['backward'])} N"
        + (
            "; where no bisection limit was at hand, the reach of the library's regions "
            "stands in for it"
            if "library" in f17["range_from"].values()
            else ""
        )
        + "). Total cost over "
        f"{results['config']['horizon'] / 100:g} s plus the terminal value, every controller "
        "on the same simulated robot; 'optimal (model)' is the optimiser's own cost on the "
        "discrete model. Falls in this grid: optimal controller "
        f"{f17['optimal_falls']}, library with the true state {f17['library_truth_falls']}, "
        f"library with the estimator {f17['library_ekf_falls']} (a library fall where the optimal "
        "controller held counts as an infinite excess).",
        "",
        "![Fig. 17](fig17_cost.png)",
        "",
        "| p [N] | optimal (model) | optimal | library, true state | ratio "
        "| paper's nearest law, true state | ratio | library, estimator | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in f17["rows"]:
        lines.append(
            f"| {row['p']:+.1f} | {_fmt(row['optimal_model'], 2)} | {_fmt(row['optimal'], 2)} | "
            f"{_fmt(row['library_truth'], 2)} | {_fmt(row['library_truth_ratio'], 3)} | "
            f"{_fmt(row['library_nearest_truth'], 2)} | "
            f"{_fmt(row['library_nearest_truth_ratio'], 3)} | "
            f"{_fmt(row['library_ekf'], 2)} | {_fmt(row['library_ekf_ratio'], 3)} |"
        )
    lines += [
        "",
        "## The price of estimation",
        "",
        "| experiment | cost, true state | cost, estimator | estimator / true |",
        "|---|---|---|---|",
    ]
    for key, label in (
        ("fig4_8", "42 N constant head push"),
        ("fig9_12", "50 N head push for 0.5 s"),
        ("fig13_16", "15/45/25 N sequence"),
    ):
        a, b = results[key]["truth"]["cost"], results[key]["ekf"]["cost"]
        ratio = _fmt(b / a, 3) if a and b else "—"
        shown = ["fell" if c is None else _fmt(c, 2) for c in (a, b)]
        lines.append(f"| {label} | {shown[0]} | {shown[1]} | {ratio} |")
    lines.append(
        f"| Fig. 17 mean excess over optimal | {_pct(f17['library_truth_mean_excess'])} | "
        f"{_pct(f17['library_ekf_mean_excess'])} | |"
    )
    lines.append(
        f"| largest forward head push held [N] | {fwd['library_truth']:.1f} | "
        f"{fwd['library_ekf']:.1f} | |"
    )

    lib = results["fig2"]
    kinds = ", ".join(f"{v} {k}" for k, v in lib["by_kind"].items())
    lines += [
        "",
        "## Fig. 2: control regions of the library",
        "",
        f"{lib['size']} trajectories in all ({kinds}), "
        f"{lib['constant_push_trajectories']} of them for constant torso pushes at C_limit "
        f"{lib['c_limit']} (the paper: {PAPER['library_size']}).",
        "",
        "![Fig. 2](fig02_regions.png)",
    ]
    for key, title, figs in (
        ("fig4_8", "Figs. 4-8: constant 42 N push at the head", (4, 5, 6, 7, 8)),
        ("fig9_12", "Figs. 9-12: 50 N at the head for 0.5 s", (None, 9, 10, 11, 12)),
        ("fig13_16", "Figs. 13-16: the 15/45/25 N sequence at the head", (None, 15, 13, 14, 16)),
    ):
        entry = results[key]
        ekf = entry["ekf"]
        lines += ["", f"## {title}", ""]
        outcome = "keeps balance" if ekf["balanced"] else f"falls at {ekf['fall_time']:.2f} s"
        lines.append(
            f"{entry['push']}, {entry['duration']:g} s, library controller with the estimator: "
            f"{outcome}; cost {_fmt(ekf['cost'], 2)}; QP fallbacks {ekf['qp_fallbacks']}; "
            f"controller step p50 {1e3 * ekf['step_time_p50']:.2f} ms, "
            f"p99 {1e3 * ekf['step_time_p99']:.2f} ms."
            + (f" Recording: `{ekf['recording']}`." if "recording" in ekf else "")
        )
        lines += [
            "",
            "| from [s] | to [s] | p [N] | r [m] | p̂ at end [N] | r̂ at end [m] | "
            "estimate settles in [s] | trajectory used (p, r) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for ph in ekf["phases"]:
            lines.append(
                f"| {ph['start']:.2f} | {ph['end']:.2f} | {ph['p']:.1f} | {ph['r']:.3f} | "
                f"{ph['p_hat_end']:.1f} | {ph['r_hat_end']:.3f} | "
                f"{_fmt(ph['estimate_settle_time'], 2)} | "
                f"{_fmt(ph.get('trajectory_push'), 3)} |"
            )
        lines.append("")
        for fig, (kind, plot) in zip(figs, entry["plots"].items(), strict=True):
            label = f"Fig. {fig}: {kind}" if fig else kind
            lines.append(f"![{label}]({plot})")
    if "mismatch" in results:
        from rt_balance import mismatch

        lines += mismatch.markdown(results["mismatch"])
    if "three_link" in results:
        from rt_balance.three_link import markdown

        lines += markdown(results["three_link"], fwd["bisection"])
    lines += ["", "## Time taken", "", "| stage | seconds |", "|---|---|"]
    for name, sec in results["stage_seconds"].items():
        lines.append(f"| {name} | {sec:.1f} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- plots


class _Plots:
    """The report's PNG figures (matplotlib, Agg), saved into the staging folder."""

    def __init__(self, robot: Robot, staging: _Staging) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.plt = plt
        self.robot = robot
        self.staging = staging

    def _save(self, fig: Any, name: str) -> str:
        path = self.staging.path(name)
        tmp = path.with_name(f".{name}.tmp.png")
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
        self.plt.close(fig)
        os.replace(tmp, path)
        return name

    def regions(self, library: Any, name: str) -> str:
        """Fig. 2: each constant-push trajectory's control region as a rectangle."""
        from rt_balance.library.plot import plot_regions

        plot_regions(library, self.staging.path(name))
        return name

    def scenario(
        self, key: str, trace: Trace, push: PushProfile, frame_period: float
    ) -> dict[str, str]:
        """The paper's figures of one scenario: frames, torques, angles, velocities, push."""
        out = {"stick-figure frames": self.frames(trace, f"{key}_frames.png", frame_period)}
        nq = self.robot.nq
        names = self.robot.joint_names
        series = (
            ("torques", "torque [N m]", trace.u, None, trace.u_bar),
            ("angles", "angle [rad]", trace.x[:-1, :nq], trace.x_hat[:, :nq], trace.x_bar[:, :nq]),
            (
                "velocities",
                "velocity [rad/s]",
                trace.x[:-1, nq:],
                trace.x_hat[:, nq:],
                trace.x_bar[:, nq:],
            ),
        )
        for kind, unit, true, est, ref in series:
            fig, axes = self.plt.subplots(
                true.shape[1], 1, figsize=(8, 2.2 * true.shape[1]), sharex=True
            )
            for j, ax in enumerate(np.atleast_1d(axes)):
                label = "applied" if kind == "torques" else "true"
                ax.plot(trace.t, true[:, j], "b-", label=label)
                if est is not None:
                    ax.plot(trace.t, est[:, j], "r--", label="estimate")
                ax.plot(trace.t, ref[:, j], "g:", label="library (bar)")
                ax.set_ylabel(f"{names[j]} {unit}")
                ax.grid(alpha=0.3)
            np.atleast_1d(axes)[0].legend(loc="best", fontsize=8)
            np.atleast_1d(axes)[-1].set_xlabel("time [s]")
            fig.suptitle(f"{push.name}: {kind}")
            out[kind] = self._save(fig, f"{key}_{kind}.png")
        fig, (ax_p, ax_r) = self.plt.subplots(2, 1, figsize=(8, 4.4), sharex=True)
        ax_p.plot(trace.t, trace.p, "b-", label="true")
        ax_p.plot(trace.t, trace.p_hat, "r--", label="estimate")
        ax_p.set_ylabel("push p [N]")
        ax_p.legend(loc="best", fontsize=8)
        ax_r.plot(trace.t, trace.r, "b-")
        ax_r.plot(trace.t, trace.r_hat, "r--")
        ax_r.set_ylabel("location r [m]")
        ax_r.set_xlabel("time [s]")
        for ax in (ax_p, ax_r):
            ax.grid(alpha=0.3)
        fig.suptitle(f"{push.name}: push estimates")
        out["push estimates"] = self._save(fig, f"{key}_push.png")
        return out

    def frames(self, trace: Trace, name: str, period: float) -> str:
        """Stick figures of the true state every ``period`` seconds, side by side."""
        robot = self.robot
        step = max(1, round(period / robot.T))
        ks = list(range(0, len(trace.t), step))
        gap = 0.5
        fig, ax = self.plt.subplots(figsize=(max(6.0, 0.6 * len(ks)), 3.2))
        foot = robot.foot
        for j, k in enumerate(ks):
            q = trace.x[k, : robot.nq]
            pts = robot.points(q)
            chain = [pts[n] for n in robot.joint_names] + [pts["head"]]
            xy = np.array(chain) + np.array([j * gap, 0.0])
            ax.plot(xy[:, 0], xy[:, 1], "k-o", ms=2, lw=1.5)
            ankle = xy[0]
            ax.plot(
                [ankle[0] + foot.heel, ankle[0] + foot.toe],
                [ankle[1] - foot.ankle_height] * 2,
                "k-",
                lw=2,
            )
            p, r = trace.p[k], trace.r[k]
            if p:
                at = robot.push_point(q, r) + np.array([j * gap, 0.0])
                length = 0.15 * p / 50.0
                ax.annotate(
                    "",
                    xy=(at[0], at[1]),
                    xytext=(at[0] - length, at[1]),
                    arrowprops={"arrowstyle": "->", "color": "r"},
                )
            ax.text(j * gap, -0.12, f"{trace.t[k]:.1f}", ha="center", fontsize=7)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(f"{trace.name}: frames every {period:g} s (red: the push)")
        return self._save(fig, name)

    def fig17(self, f17: dict[str, Any], name: str) -> str:
        """Fig. 17: total cost against push, optimal dots and library circles."""
        rows = f17["rows"]
        p = np.array([row["p"] for row in rows])

        def col(key: str) -> np.ndarray:
            return np.array([np.nan if row[key] is None else row[key] for row in rows])

        fig, ax = self.plt.subplots(figsize=(8, 4))
        ax.plot(p, col("optimal"), "b.", ms=9, label="optimal controller")
        ax.plot(
            p, col("library_truth"), "o", mfc="none", mec="r", ms=9, label="library, true state"
        )
        ax.plot(
            p,
            col("library_nearest_truth"),
            "s",
            mfc="none",
            mec="g",
            ms=7,
            label="paper's nearest law, true state",
        )
        ax.plot(p, col("library_ekf"), "x", color="m", ms=7, label="library, estimator")
        shown = ("optimal", "library_truth", "library_nearest_truth", "library_ekf")
        top = np.nanmax(np.concatenate([col(k) for k in shown]))
        for key, color in (
            ("library_truth", "r"),
            ("library_nearest_truth", "g"),
            ("library_ekf", "m"),
        ):
            fell = np.isnan(col(key))
            if fell.any() and np.isfinite(top):
                ax.plot(p[fell], np.full(fell.sum(), 1.05 * top), "v", color=color, ms=7)
        ax.set_title("Fig. 17: total cost (triangles at the top: the library controller fell)")
        ax.set_xlabel("push p [N] at r = 0.353 m on the torso")
        ax.set_ylabel("total cost")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        return self._save(fig, name)
