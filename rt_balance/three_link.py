"""The three-link section of ``rt-balance reproduce`` (issue 8): beyond the paper's two links.

On ``urdf/three_link_human.urdf`` (ankle, knee, hip, reduced from
example-robot-data's human by :mod:`rt_balance.reduction`) beside
``urdf/two_link_human.urdf`` (the same human with the knee locked straight: the
same chain mass and height), the section measures:

* the bisection limit (:func:`rt_balance.trajopt.limits.max_recoverable_push`):
  the largest constant head push from which any controller can recover, for
  both models;
* the squat strategy (:mod:`rt_balance.squat`): the optimal trajectories for
  growing head pushes, how far they bend the knee, with joint-angle plots and
  stick-figure frames;
* the three-link default library (the model's :meth:`TrajectoryLibrary.default`,
  which ``rt-balance run --model three_link_human`` loads), its build time,
  and the largest constant head push the library controller holds with the EKF
  (and with the true state) on the simulated robot; the same for the two-link
  human with its own default library;
* the controller's step time (p50, p99) on the three-link model.

Nothing here changes the two-link part of the report: it runs after it, on
other models, and adds the key ``three_link`` to the results.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rt_balance.files import atomic_write
from rt_balance.library.build import BuildSettings
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.robot import Robot, bundled_urdf

if TYPE_CHECKING:
    from rt_balance.experiments import _Limits

__all__ = [
    "BUILD_GOAL",
    "MODEL",
    "STEP_GOAL",
    "YARDSTICK",
    "ThreeLinkConfig",
    "build_info",
    "head_limits",
    "three_link_library",
    "three_link_section",
]

log = logging.getLogger(__name__)

MODEL = "three_link_human"
"""The bundled three-link model."""

YARDSTICK = "two_link_human"
"""The bundled two-link robot of the same chain mass and height (the knee locked)."""

STEP_GOAL = 0.5e-3
"""Issue 8's goal for the controller step's 99th percentile [s]."""

BUILD_GOAL = 180.0
"""Issue 8's goal for the default three-link library build on this machine [s]."""

_TIMING_RUNS = 20
"""Most runs a step-timing measurement strings together (see :func:`_step_time`)."""

KNEE_BEND_GOAL = math.radians(8.0)
"""Knee flexion beyond the equilibrium's that counts as a squat [rad] (8 degrees)."""


def _info_path(path: Path) -> Path:
    return path.with_suffix(".build.json")


def build_info(path: Path) -> dict[str, Any] | None:
    """What is known of how a library file was built (seconds, workers, load), or None."""
    info = _info_path(path)
    if not info.is_file():
        return None
    try:
        data = json.loads(info.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def three_link_library(
    robot: Robot,
    *,
    build: bool,
    workers: int | None = None,
    progress: Callable[[int, int, object], None] | None = None,
) -> tuple[TrajectoryLibrary | None, Path]:
    """A bundled model's default library: cached, shipped, or (when ``build``) built into the cache.

    Used for the three-link human and for its yardstick, the knee-locked two-link human.

    The file of :meth:`TrajectoryLibrary.default` (default
    :class:`BuildSettings`). A build here starts from nothing (its own
    temporary checkpoint folder, not the cache's, whose finished tasks a
    build would take as done) and records its wall time, the workers and the
    load average beside the file (``library-<key>.build.json``), for the
    build-time goal.

    Returns:
        ``(library, path)``; the library is None when none exists and ``build``
        is False.
    """
    from rt_balance.library.build import build_library
    from rt_balance.library.store import LibraryFileError, default_path, shipped_path

    settings = BuildSettings()
    path = default_path(robot)
    for found in (path, shipped_path(robot)):
        if found.is_file():
            try:
                return TrajectoryLibrary.load(found, robot), found
            except LibraryFileError as err:
                log.warning("%s", err)
    if not build:
        return None, path
    workers = workers or os.cpu_count() or 1
    load = os.getloadavg()[0]
    log.info("building %s's default library into %s (%d workers)", robot.name, path, workers)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work_dir:
        library = build_library(
            robot, settings, workers=workers, work_dir=Path(work_dir), progress=progress
        )
    seconds = time.perf_counter() - start
    path.parent.mkdir(parents=True, exist_ok=True)
    library.save(path)
    info = {
        "seconds": round(seconds, 1),
        "workers": workers,
        "cpus": os.cpu_count(),
        "load_before": round(load, 2),
        "load_after": round(os.getloadavg()[0], 2),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "settings": settings.record(),
    }
    with atomic_write(_info_path(path), "w") as f:
        f.write(json.dumps(info, indent=1))
    log.info("%s library: %d trajectories in %.0f s", robot.name, library.size, seconds)
    return library, path


@dataclass(frozen=True)
class ThreeLinkConfig:
    """How much of the three-link section runs.

    Attributes:
        squat_fractions: Head pushes of the squat study, as fractions of the
            three-link bisection limit (forward).
        squat_pushes: The pushes [N] used instead when no limit is at hand.
        squat_horizon: Knots of the squat study's trajectories.
        frame_period: Time between stick-figure frames [s].
        frames_until: Last frame time [s].
        bisection_tol: Resolution of the bisection limits [N].
        compute_limits: Find limits missing from the cache (False: cached only).
        build_library: Build the three-link library when none exists.
        hold_duration: A push is held when the robot stands this long under it [s].
        limit_tol: Resolution of the largest-held-push search [N].
        limit_step: Spacing of its upward scan [N] (None: bisection alone; see
            :func:`rt_balance.experiments.largest_held_push`).
        timing_push: Head push of the step-timing runs (EKF, true state) [N].
        timing_duration: Steps timed, as seconds of standing [s]: a run that
            falls is followed by another (next seed) until this many steps are
            timed, as the controller bench restarts its episodes.
    """

    squat_fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 0.95)
    squat_pushes: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
    squat_horizon: int = 300
    frame_period: float = 0.1
    frames_until: float = 1.2
    bisection_tol: float = 2.0
    compute_limits: bool = True
    build_library: bool = True
    hold_duration: float = 5.0
    limit_tol: float = 1.0
    limit_step: float | None = 2.0
    timing_push: float = 20.0
    timing_duration: float = 5.0

    @classmethod
    def for_run(cls, quick: bool) -> ThreeLinkConfig:
        """The full section, or the small one for CI (cached limits and library only)."""
        if not quick:
            return cls()
        return cls(
            squat_fractions=(0.25, 0.5),
            squat_pushes=(10.0, 30.0),
            squat_horizon=100,
            compute_limits=False,
            build_library=False,
            hold_duration=2.5,
            limit_tol=4.0,
            limit_step=None,
            timing_duration=2.0,
        )


def head_limits(cfg: ThreeLinkConfig, horizon: int, use_cache: bool) -> list[_Limits]:
    """The forward head bisection limits of the model and of its yardstick, not yet found.

    One :class:`rt_balance.experiments._Limits` for each (cached like the
    two-link ones); ``limits.prefetch`` or the report's
    :func:`rt_balance.experiments.prefetch_limits` finds them, beside others.
    """
    from rt_balance.experiments import ExperimentConfig, _Limits

    ecfg = replace(
        ExperimentConfig(),
        horizon=horizon,
        bisection_tol=cfg.bisection_tol,
        compute_limits=cfg.compute_limits,
    )
    robots = (Robot.from_urdf(bundled_urdf(MODEL)), Robot.from_urdf(bundled_urdf(YARDSTICK)))
    return [_Limits(robot, ecfg, use_cache=use_cache) for robot in robots]


def _limits(limits: list[_Limits], cfg: ThreeLinkConfig) -> dict[str, dict[str, Any]]:
    """Each model's forward head limit, the ones not found yet found side by side."""
    from rt_balance.experiments import prefetch_limits

    prefetch_limits([(lim, lim.robot.head, 1) for lim in limits], workers=os.cpu_count() or 1)
    return {
        lim.robot.name: {
            "value": lim.get(lim.robot.head, 1),
            "tol": cfg.bisection_tol,
            "cached": lim.cached,
            "computed_seconds": lim.computed,
            "missing": lim.missing,
        }
        for lim in limits
    }


def _model(robot: Robot) -> dict[str, Any]:
    return {
        "name": robot.name,
        "joints": list(robot.joint_names),
        "links": list(robot.link_names),
        "mass": robot.total_mass,
        "height": float(robot.lengths.sum()),
        "head": robot.head,
        "u_max": [float(v) for v in robot.u_max],
    }


def three_link_section(
    cfg: ThreeLinkConfig,
    plots: Any,
    *,
    horizon: int = 300,
    seed: int = 0,
    use_cache: bool = True,
    library: TrajectoryLibrary | None = None,
    limits: list[_Limits] | None = None,
) -> dict[str, Any]:
    """Run the three-link section; return its results (plots saved through ``plots``).

    Args:
        cfg: What to run. plots: The report's plot writer (``plt``, ``_save``).
        horizon: Knots of the bisection limits' problems.
        seed: Seed of the sensor noise. use_cache: Cache the bisection limits.
        library: The three-link library (default: :func:`three_link_library`).
        limits: :func:`head_limits` (default: made here), perhaps found already.
    """
    from rt_balance import squat

    limits = limits or head_limits(cfg, horizon, use_cache)
    robot, twin = (lim.robot for lim in limits)
    out: dict[str, Any] = {"model": _model(robot), "yardstick": _model(twin)}
    found = _limits(limits, cfg)
    out["bisection"] = {MODEL: found[robot.name], YARDSTICK: found[twin.name]}
    bound = out["bisection"][MODEL]["value"]

    pushes = (
        [round(f * bound, 1) for f in cfg.squat_fractions]
        if bound is not None
        else list(cfg.squat_pushes)
    )
    solved = squat.squat_trajectories(robot, pushes, horizon=cfg.squat_horizon)
    rows = [asdict(squat.measure(robot, res, p, robot.head)) for p, res in solved]
    for row in rows:
        row["knee_bend"] = row["knee_peak"] - row["knee_rest"]
    out["squat"] = {
        "pushes_from": "bisection" if bound is not None else "fixed",
        "horizon": cfg.squat_horizon,
        "rows": rows,
    }
    feasible = [(p, res) for p, res in solved if res.feasible]
    out["plots"] = {}
    if feasible:
        out["plots"]["angles"] = _angle_plot(plots, robot, feasible, "three_link_angles.png")
        p_big, res_big = feasible[-1]
        out["plots"]["frames"] = _frame_plot(
            plots, robot, res_big, p_big, cfg, "three_link_frames.png"
        )

    if library is None:
        library, path = three_link_library(robot, build=cfg.build_library)
    else:
        path = None
    if library is None:
        out["library"] = None
        out["library_path"] = str(path)
        return out
    info = build_info(path) if path is not None else None
    out["library"] = {
        "size": int(library.size),
        "settings": library.settings.get("build", {}),
        "chains": library.settings.get("chains", []),
        "build": info,
        "file": None if path is None else path.name,
    }
    out["held"] = _held(robot, library, bound, cfg, seed)
    out["step_time"], out["step_time_truth"] = (
        _step_time(robot, library, cfg, seed, use_truth) for use_truth in (False, True)
    )
    # The yardstick's own default library and held pushes, when it has one.
    twin_library, twin_path = three_link_library(twin, build=cfg.build_library)
    out["yardstick_library"] = None
    out["held_yardstick"] = None
    if twin_library is not None:
        out["yardstick_library"] = {
            "size": int(twin_library.size),
            "build": build_info(twin_path),
            "file": twin_path.name,
        }
        twin_bound = out["bisection"][YARDSTICK]["value"]
        out["held_yardstick"] = _held(twin, twin_library, twin_bound, cfg, seed)
    return out


def _held(
    robot: Robot, library: TrajectoryLibrary, bound: float | None, cfg: ThreeLinkConfig, seed: int
) -> dict[str, Any]:
    """The largest constant head push the library controller holds, with the EKF and the truth.

    The two searches run side by side
    (:func:`rt_balance.experiments.held_push_searches`).
    """
    from functools import partial

    from rt_balance.controllers import BalanceController
    from rt_balance.experiments import _finite, held_push_searches

    held: dict[str, Any] = {
        "r": robot.head,
        "hold_duration": cfg.hold_duration,
        "limit_tol": cfg.limit_tol,
        "limit_step": cfg.limit_step,
    }
    upper = max(1.2 * bound, 10.0) if bound is not None else 100.0
    names = {"library_ekf": False, "library_truth": True}
    jobs = {
        name: (
            robot,
            partial(BalanceController, robot, library, use_truth=use_truth),
            robot.head,
            upper,
            cfg.limit_tol,
            cfg.limit_step,
            cfg.hold_duration,
            seed,
        )
        for name, use_truth in names.items()
    }
    for name, (value, fell, runs) in held_push_searches(jobs).items():
        held[name] = value
        held[f"{name}_falls_at"] = _finite(fell)
        held[f"{name}_runs"] = runs
        held[f"{name}_fraction_of_bisection"] = value / bound if bound else None
        log.info("%s: %s holds %.1f N at the head (limit %s N)", robot.name, name, value, bound)
    return held


def _step_time(
    robot: Robot, library: TrajectoryLibrary, cfg: ThreeLinkConfig, seed: int, use_truth: bool
) -> dict[str, Any]:
    """Wall time of the controller's steps [s] under the timing push, with the load.

    Runs of ``timing_duration`` from seeds ``seed``, ``seed + 1``, ... until that
    many steps are timed (a run that falls is cut short; at most
    :data:`_TIMING_RUNS` runs).
    """
    from rt_balance.controllers import BalanceController
    from rt_balance.experiments import simulate
    from rt_balance.plant import PushProfile

    ctrl = BalanceController(robot, library, use_truth=use_truth)
    push = PushProfile.constant(cfg.timing_push, robot.head)
    wanted = round(cfg.timing_duration / robot.T)
    times: list[np.ndarray] = []
    falls = 0
    while sum(t.size for t in times) < wanted and len(times) < _TIMING_RUNS:
        trace = simulate(robot, ctrl, push, cfg.timing_duration, seed=seed + len(times))
        times.append(trace.compute)
        falls += not trace.balanced
    compute = np.concatenate(times)
    return {
        "push": cfg.timing_push,
        "duration": cfg.timing_duration,
        "use_truth": use_truth,
        "runs": len(times),
        "falls": falls,
        "steps": int(compute.size),
        "complete": bool(compute.size >= wanted),
        "p50": float(np.percentile(compute, 50)),
        "p99": float(np.percentile(compute, 99)),
        "max": float(compute.max()),
        "load": round(os.getloadavg()[0], 2),
    }


def goals(section: dict[str, Any]) -> dict[str, Any]:
    """Issue 8's goals on the section's figures, each with its value and whether it is met."""
    out: dict[str, Any] = {}
    rows = [r for r in section["squat"]["rows"] if r["status"] == "feasible"]
    bend = max((r["knee_bend"] for r in rows), default=None)
    out["squat_knee_bend"] = {"value": bend, "met": bend is not None and bend > KNEE_BEND_GOAL}
    step = section.get("step_time")
    p99 = None if step is None else step["p99"]
    out["step_p99"] = {
        "value": p99,
        "met": p99 is not None and step["complete"] and p99 <= STEP_GOAL,
    }
    lib = section.get("library")
    seconds = None if not lib or not lib["build"] else lib["build"]["seconds"]
    out["library_build"] = {"value": seconds, "met": seconds is not None and seconds <= BUILD_GOAL}
    return out


def _angle_plot(plots: Any, robot: Robot, solved: list[tuple[float, Any]], name: str) -> str:
    """Joint angles over time of each squat-study trajectory, one panel per joint."""
    fig, axes = plots.plt.subplots(robot.nq, 1, figsize=(8, 2.2 * robot.nq), sharex=True)
    t = np.arange(solved[0][1].xs.shape[0]) * robot.T
    for p, res in solved:
        for j, ax in enumerate(axes):
            ax.plot(t, res.xs[:, j], label=f"{p:+.1f} N")
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"{robot.joint_names[j]} [rad]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8, title="head push")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(
        f"{robot.name}: optimal trajectories for constant head pushes "
        "(knee +: flexed; ankle, hip -: forward)"
    )
    return plots._save(fig, name)


def _frame_plot(
    plots: Any, robot: Robot, res: Any, p: float, cfg: ThreeLinkConfig, name: str
) -> str:
    """Stick figures of one optimal trajectory every ``frame_period`` seconds, side by side."""
    step = max(1, round(cfg.frame_period / robot.T))
    last = min(res.xs.shape[0] - 1, round(cfg.frames_until / robot.T))
    ks = list(range(0, last + 1, step))
    gap = 0.45
    fig, ax = plots.plt.subplots(figsize=(max(6.0, 0.55 * len(ks)), 3.4))
    foot = robot.foot
    for i, k in enumerate(ks):
        q = res.xs[k, : robot.nq]
        pts = robot.points(q)
        chain = np.array([pts[n] for n in robot.joint_names] + [pts["head"]])
        xy = chain + np.array([i * gap, 0.0])
        ax.plot(xy[:, 0], xy[:, 1], "k-o", ms=2, lw=1.5)
        knee = xy[robot.joint_names.index("knee")]
        ax.plot(knee[0], knee[1], "o", color="tab:orange", ms=4)
        ax.plot([xy[0, 0] + foot.heel, xy[0, 0] + foot.toe], [xy[0, 1]] * 2, "k-", lw=2)
        head = xy[-1]
        ax.annotate(
            "",
            xy=(head[0], head[1]),
            xytext=(head[0] - 0.12 * p / 40.0, head[1]),
            arrowprops={"arrowstyle": "->", "color": "r"},
        )
        ax.text(i * gap, -0.12, f"{k * robot.T:.1f}", ha="center", fontsize=7)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(
        f"{robot.name}, optimal trajectory for {p:+.1f} N at the head: frames every "
        f"{cfg.frame_period:g} s (orange: the knee, red: the push)"
    )
    return plots._save(fig, name)


def markdown(section: dict[str, Any], two_link_forward: float | None) -> list[str]:
    """The report's lines for the section.

    Args:
        section: :func:`three_link_section`'s results, with ``goals``.
        two_link_forward: The paper's two-link robot's forward head bisection limit [N].
    """
    from rt_balance.experiments import _search_words

    def num(v: float | None, digits: int = 1) -> str:
        return "—" if v is None else f"{v:.{digits}f}"

    m, y = section["model"], section["yardstick"]
    bis = section["bisection"]
    lines = [
        "",
        "## Beyond two links: the three-link human (issue 8)",
        "",
        f"`{m['name']}`: {', '.join(m['joints'])}; {m['mass']:.1f} kg, {m['height']:.3f} m "
        f"from the ankle to the top of the head (example-robot-data's human reduced by "
        f"`rt-balance model reduce`). Beside it `{y['name']}`: the same human with the knee "
        f"locked straight ({y['mass']:.1f} kg, {y['height']:.3f} m). Pushes at the head, "
        f"r = {m['head']:.3f} m on the trunk.",
        "",
        "### Largest constant head push, forward",
        "",
        "| | bisection limit [N] | library controller, EKF [N] | library, true state [N] |",
        "|---|---|---|---|",
    ]
    held = section.get("held")
    rows = (
        (MODEL, "three-link human", held),
        (YARDSTICK, "two-link human (knee locked)", section.get("held_yardstick")),
    )
    for key, label, found in rows:
        cells = [num(bis[key]["value"])]
        if found is not None:
            cells += [num(found["library_ekf"]), num(found["library_truth"])]
        else:
            cells += ["—", "—"]
        lines.append(f"| {label} | {' | '.join(cells)} |")
    lines.append(f"| the paper's two-link robot (Table I) | {num(two_link_forward)} | | |")
    lines += [
        "",
        f"Bisection limits to {bis[MODEL]['tol']:g} N: the largest push for which the "
        "optimiser finds a trajectory meeting every limit (any controller can do no better "
        "on the model).",
    ]
    for key in (MODEL, YARDSTICK):
        entry = bis[key]
        for c in entry["cached"]:
            lines.append(f"`{key}` limit from the cache ({c['computed']}, same optimiser code).")
        if entry["missing"]:
            lines.append(f"`{key}` limit not at hand (not cached; the quick report computes none).")
        for label, sec in entry["computed_seconds"].items():
            lines.append(f"`{key}` limit {label} computed in this run in {sec:.0f} s.")
    if held is not None:
        lines += [
            "",
            f"Held: the robot stands {held['hold_duration']:g} s under the constant push, "
            f"each model with its own default library; {_search_words(held)} (Three-link, "
            f"EKF: falls at {num(held['library_ekf_falls_at'])} N; true state: falls at "
            f"{num(held['library_truth_falls_at'])} N.)",
        ]
    twin_lib = section.get("yardstick_library")
    if twin_lib is not None:
        b = twin_lib["build"]
        built = "not built by this code" if not b else f"built in {b['seconds']:.0f} s"
        lines.append(
            f"The two-link human's default library: {twin_lib['size']} trajectories, {built}."
        )
    else:
        lines.append(
            "The two-link human has no default library at hand (the quick report builds none)."
        )
    sq = section["squat"]
    lines += [
        "",
        "### The squat strategy",
        "",
        "Optimal trajectories from standing still for constant forward head pushes "
        f"({sq['horizon']} knots; pushes "
        + (
            "as fractions of the bisection limit"
            if sq["pushes_from"] == "bisection"
            else "fixed, no bisection limit at hand"
        )
        + "). Knee peak: the largest knee flexion on the way; at rest: the knee of the "
        "equilibrium the trajectory ends at; the ankle and hip at the knee's peak "
        "(negative: the shank leans forward, the hip flexes); CoM drop: how far the "
        "whole-body CoM falls below standing.",
        "",
        "| push [N] | status | knee peak [deg] | at [s] | knee at rest [deg] | "
        "ankle then [deg] | hip then [deg] | CoM drop [mm] | cost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sq["rows"]:
        lines.append(
            f"| {r['p']:+.1f} | {r['status']} | {math.degrees(r['knee_peak']):.1f} | "
            f"{r['knee_peak_time']:.2f} | {math.degrees(r['knee_rest']):.2f} | "
            f"{math.degrees(r['ankle_at_peak']):.1f} | {math.degrees(r['hip_at_peak']):.1f} | "
            f"{1000 * r['com_drop']:.0f} | {r['cost']:.0f} |"
        )
    for label, plot in section["plots"].items():
        lines += ["", f"![three-link {label}]({plot})"]
    lib = section.get("library")
    lines += ["", "### The three-link library and controller", ""]
    if lib is None:
        lines.append(
            f"No three-link library at hand (`{section['library_path']}`): the quick report "
            "builds none; the full report builds it once."
        )
    else:
        b = lib["build"]
        built = (
            "build time unknown (not built by this code)"
            if not b
            else f"built in {b['seconds']:.0f} s with {b['workers']} workers on {b['cpus']} "
            f"cores (load average {b['load_before']:g} before, {b['load_after']:g} after, "
            f"{b['date']})"
        )
        s = lib["settings"]
        lines.append(
            f"{lib['size']} trajectories, {built}: constant pushes on the rows r = "
            f"{', '.join(str(v) for v in s.get('r_grid', []))} m up to {s.get('p_max')} N "
            f"each way, C_limit {s.get('c_limit')}, and "
            f"{len(s.get('impulse_velocities', []))} instantaneous pushes tried."
        )
        for key, mode in (("step_time", "the EKF"), ("step_time_truth", "the true state")):
            st = section[key]
            lines.append(
                f"Controller step with {mode} under {st['push']:g} N at the head, "
                f"{st['steps']} steps ({st['runs']} run{'s' * (st['runs'] != 1)} of up to "
                f"{st['duration']:g} s, "
                f"{st['falls']} fell): p50 {1e3 * st['p50']:.3f} ms, p99 "
                f"{1e3 * st['p99']:.3f} ms, max {1e3 * st['max']:.2f} ms (load average "
                f"{st['load']:g} on {os.cpu_count()} cores)."
            )
    g = section["goals"]
    lines += ["", "| goal (issue 8) | measured | met |", "|---|---|---|"]
    bend = g["squat_knee_bend"]["value"]
    lines.append(
        f"| a large push bends the knee > {math.degrees(KNEE_BEND_GOAL):.0f} deg beyond rest | "
        f"{'—' if bend is None else f'{math.degrees(bend):.1f} deg'} | "
        f"{'yes' if g['squat_knee_bend']['met'] else 'no'} |"
    )
    p99 = g["step_p99"]["value"]
    lines.append(
        f"| controller step p99 ≤ {1e3 * STEP_GOAL:g} ms | "
        f"{'—' if p99 is None else f'{1e3 * p99:.3f} ms'} | "
        f"{'yes' if g['step_p99']['met'] else 'no'} |"
    )
    sec = g["library_build"]["value"]
    lines.append(
        f"| default library built in ≤ {BUILD_GOAL:.0f} s | "
        f"{'—' if sec is None else f'{sec:.0f} s'} | "
        f"{'yes' if g['library_build']['met'] else 'no'} |"
    )
    return lines
