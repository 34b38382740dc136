"""Controller step timing over >= 10^4 steps: EKF, lookup, feedback, QP; then with recording.

Run: ``python benchmarks/bench_controller.py [--steps N] [--library PATH]
[--estimator ekf] [--model three_link_human] [--push P]``.

The estimator is the controller's default IMM (``PushImm``), or with
``--estimator ekf`` the paper's single EKF; its row is named "EKF step" either way.
The paper's EKF falls at the onset of the 42 N push in every episode (after
about 20 steps, see the README), so its rows time mostly onsets and falls:
proxsuite set up again after each reset, fallback projections at the fall.

The controller runs closed loop on the simulated robot under a constant head
push (the paper's 42 N; 20 N on the three-link model, the push of its
section's timing runs in :mod:`rt_balance.three_link`), in episodes of 500
steps (restarted at a fall), so the steps timed are the ones the controller
really meets: transients, active limits, settled standing. Those episodes'
measurements are then fed to the controller again from a reset, episode by
episode (a replay: the controller is deterministic, and every replayed command
is checked bitwise against the closed loop's), and the replay is what the
goals are read on. In
the closed loop the simulator runs on the same core between two steps (ten RK4
substeps of Python, NumPy and Pinocchio calls) and evicts the controller's
working set: the same steps took 252 us median there against 215 us replayed
(p99 611 against 475 us, one run), and the closed-loop row is reported for
that comparison. A robot's sensors and motors are another process's or another
machine's work, not this one's. Only the controller's own work is timed (and,
in the recorded replay, the recorder's ``log_step``), after 200 untimed
warm-up steps. Beside the wall time, the thread's CPU time of each step is
reported: on a shared machine the wall-time p99 measures the other jobs' time
slices as much as the step. The step less its EKF is reported too (the EKF has
its own benchmark and budget). Every timed run sits inside
:func:`rt_balance.loop.quiet_gc`, as the loop's do; the garbage collections
that still ran while timing are counted, with their longest pause.

``--model`` takes a bundled robot as ``rt-balance run --model`` does. Its
library: ``--library``, else the default library ``rt-balance run`` loads
(the report's three-link section uses that one too), else (three-link model)
a small stand-in built here in seconds: the optimal constant head pushes from rest every 10 N
from -20 to 40 N (:func:`rt_balance.squat.squat_trajectories`), each region
reaching half-way to its neighbours. The step's cost hardly depends on the
library's size (one row of blends is searched), but the table says which
library it timed.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import table

import rt_balance as rb
from rt_balance import three_link
from rt_balance.controllers import BalanceController
from rt_balance.estimator import Ekf
from rt_balance.library.store import TrajectoryLibrary, existing_default
from rt_balance.loop import quiet_gc
from rt_balance.plant import PushProfile, SimulatedRobot, Truth
from rt_balance.recording import Recording
from rt_balance.robot import bundled_urdf

WARMUP = 200
"""Closed-loop steps run before the timed ones."""


def _timed(obj: object, name: str, sink: list[float]) -> None:
    """Wrap obj.name so that each call's wall time goes to sink."""
    inner = getattr(obj, name)

    def wrapper(*args: object, **kwargs: object) -> object:
        t0 = time.perf_counter()
        out = inner(*args, **kwargs)
        sink.append(time.perf_counter() - t0)
        return out

    setattr(obj, name, wrapper)


def bench(
    robot: rb.Robot,
    library: TrajectoryLibrary,
    steps: int,
    record: Path,
    estimator: str,
    push: float,
) -> dict[str, np.ndarray]:
    """Times [s] of every step and of its parts: closed loop, replayed, replayed and recorded.

    Episode by episode, so that the three see the same state of the machine.
    ``estimator``: "imm" (the controller's default, :class:`PushImm`) or "ekf"
    (the paper's single :class:`Ekf`); ``push``: the constant head push [N];
    ``record``: the ``.rrd`` file of the recorded replay.

    Raises:
        SystemExit: A replay did not give the closed loop's commands bitwise.
    """
    est = Ekf(robot) if estimator == "ekf" else None
    ctrl = BalanceController(robot, library, estimator=est)
    parts: dict[str, list[float]] = {"EKF step": [], "library lookup": [], "torque QP": []}
    _timed(ctrl.estimator, "step", parts["EKF step"])
    _timed(library, "lookup", parts["library lookup"])
    _timed(ctrl.qp, "solve", parts["torque QP"])
    # Warm-up, untimed: numba compiles (or loads) its kernels at their first call.
    _episode(robot, ctrl, push, 0, WARMUP)
    runs: dict[str, list[float]] = {
        name: [] for name in ("closed loop", "controller step", "cpu", "recorded", "recorded cpu")
    }
    kept: dict[str, list[float]] = {name: [] for name in parts}
    pauses: dict[str, list[float]] = {"gc": [], "recorded gc": []}
    started = [0.0]
    sink = pauses["gc"]

    def gc_pause(phase: str, _info: dict) -> None:
        if phase == "start":
            started[0] = time.perf_counter()
        else:
            sink.append(time.perf_counter() - started[0])

    rec = Recording(robot, record, info="benchmark")
    gc.callbacks.append(gc_pause)
    try:
        seed = 0
        while len(runs["closed loop"]) < steps:
            with quiet_gc():
                sink = []
                left = steps - len(runs["closed loop"])
                episode, closed = _episode(robot, ctrl, push, seed, left)
                runs["closed loop"] += closed
                for part in parts.values():
                    part.clear()
                sink = pauses["gc"]
                wall, cpu = _replay(robot, ctrl, episode, None)
                runs["controller step"] += wall
                runs["cpu"] += cpu
                for name, part in parts.items():
                    kept[name] += part
                sink = pauses["recorded gc"]
                wall, cpu = _replay(robot, ctrl, episode, rec, seed * 500 * robot.T)
                runs["recorded"] += wall
                runs["recorded cpu"] += cpu
            seed += 1
    finally:
        gc.callbacks.remove(gc_pause)
        rec.close()
    out = {name: np.array(v) for name, v in (runs | kept | pauses).items()}
    return out


Episode = list[tuple[np.ndarray, Truth, np.ndarray]]
"""One closed-loop episode: per step the measurement, the truth and the command."""


def _episode(
    robot: rb.Robot, ctrl: BalanceController, push: float, seed: int, steps: int
) -> tuple[Episode, list[float]]:
    """At most ``steps`` (500) closed-loop steps of the constant head push [N], to a fall.

    Returns the episode and the wall time [s] of each controller step.
    """
    sim = SimulatedRobot(robot, PushProfile.constant(push, robot.head), seed=seed)
    ctrl.reset()
    z = sim.reset()
    episode: Episode = []
    times: list[float] = []
    for _ in range(min(steps, 500)):
        truth = sim.truth
        t0 = time.perf_counter()
        u = ctrl.step(z)
        times.append(time.perf_counter() - t0)
        episode.append((z, truth, u))
        z = sim.apply(u)
        if sim.fallen:
            break
    return episode, times


def _replay(
    robot: rb.Robot,
    ctrl: BalanceController,
    episode: Episode,
    rec: Recording | None,
    t_start: float = 0.0,
) -> tuple[list[float], list[float]]:
    """Wall and thread CPU times [s] of every step of the episode fed again (and recorded).

    The controller is deterministic: from a reset, the same measurements give
    the same commands, checked bitwise. Recorded steps are stamped from
    ``t_start`` [s].

    Raises:
        SystemExit: A command differs from the closed loop's.
    """
    wall, cpu = [], []
    ctrl.reset()
    for j, (z, truth, u_closed) in enumerate(episode):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        u = ctrl.step(z)
        if rec is not None:
            rec.log_step(ctrl.last, truth, t_start + j * robot.T)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        if not np.array_equal(u, u_closed):
            raise SystemExit(f"the replay's command differs at step {j}: not deterministic.")
    return wall, cpu


def stand_in_library(robot: rb.Robot) -> TrajectoryLibrary:
    """Optimal constant head pushes from rest every 10 N from -20 to 40 N (feasible ones).

    Regions reach half-way to the neighbouring pushes (the outer ones 10 N
    beyond); every trajectory is the constant kind, so the library blends.
    """
    from rt_balance.squat import squat_trajectories

    solved = [
        (p, res)
        for p, res in squat_trajectories(robot, tuple(range(-20, 41, 10)))
        if res.status.value == "feasible"
    ]
    pushes = np.array([p for p, _ in solved])
    edges = np.concatenate(
        ([pushes[0] - 10.0], 0.5 * (pushes[1:] + pushes[:-1]), [pushes[-1] + 10.0])
    )
    head = robot.head
    return TrajectoryLibrary.from_trajectories(
        robot,
        [(res.xs, res.us, res.K) for _, res in solved],
        np.array([(p, head) for p in pushes]),
        np.array([(lo, hi, 0.0, head) for lo, hi in itertools.pairwise(edges)]),
    )


def load_library(robot: rb.Robot, model: str, path: str | None) -> tuple[TrajectoryLibrary, str]:
    """The library to time for ``model`` (see the module docstring) and where it came from."""
    if path is not None:
        return TrajectoryLibrary.load(path, robot), path
    found = existing_default(robot)
    if found is not None:
        return TrajectoryLibrary.load(found, robot), str(found)
    if model == three_link.MODEL:
        t0 = time.perf_counter()
        library = stand_in_library(robot)
        return library, f"a stand-in built here in {time.perf_counter() - t0:.1f} s"
    # TrajectoryLibrary.default would build one: about an hour here
    raise SystemExit(
        "no default library for this model and these build settings: "
        "run 'rt-balance library build' or pass --library."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument(
        "--library", help="library file (default: the default library already built or shipped)"
    )
    parser.add_argument(
        "--estimator",
        choices=("imm", "ekf"),
        default="imm",
        help="the controller's default IMM, or the paper's single EKF",
    )
    parser.add_argument(
        "--model",
        default="two_link",
        help="a bundled robot, as for 'rt-balance run' (default two_link, the paper's)",
    )
    parser.add_argument(
        "--push", type=float, help="head push [N] (default 42; 20 on the three-link model)"
    )
    args = parser.parse_args()
    # The paper's EKF falls at the onset of every episode and says so each time.
    logging.getLogger("rt_balance").setLevel(logging.ERROR)
    robot = rb.Robot.from_urdf(bundled_urdf(args.model))
    push = args.push
    if push is None:
        push = three_link.ThreeLinkConfig().timing_push if args.model == three_link.MODEL else 42.0
    library, source = load_library(robot, args.model, args.library)
    with tempfile.TemporaryDirectory() as tmp:
        run = bench(robot, library, args.steps, Path(tmp) / "bench.rrd", args.estimator, push)
    rows = [
        ("EKF step", run["EKF step"]),
        ("library lookup", run["library lookup"]),
        ("torque QP", run["torque QP"]),
        ("controller step (EKF, lookup, eq. 7, QP)", run["controller step"]),
        ("controller step less the EKF", run["controller step"] - run["EKF step"]),
        ("controller step, CPU time", run["cpu"]),
        ("controller step + recording", run["recorded"]),
        ("controller step + recording, CPU time", run["recorded cpu"]),
        ("controller step in the closed loop, beside the simulator", run["closed loop"]),
    ]
    goals = {
        "controller step (EKF, lookup, eq. 7, QP)": "p99 <= 500 us",
        "controller step + recording": "p99 <= 2000 us",
        "controller step, CPU time": "p99 <= 500 us",
        "controller step + recording, CPU time": "p99 <= 2000 us",
    }
    print(
        f"model {args.model}; library: {library.size} trajectories ({source}); "
        f"estimator {args.estimator}; head push {push:g} N; "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(table(rows, unit="us", goals=goals))
    for name, key in (("replay", "gc"), ("recorded replay", "recorded gc")):
        pauses = run[key]
        longest = f", longest {pauses.max() * 1e6:.0f} us" if pauses.size else ""
        print(f"garbage collections while timing ({name}): {pauses.size}{longest}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
