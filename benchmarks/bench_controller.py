"""Controller step timing over >= 10^4 steps: EKF, lookup, feedback, QP; then with recording.

Run: ``python benchmarks/bench_controller.py [--steps N] [--library PATH] [--estimator ekf]``.

The estimator is the controller's default IMM (``PushImm``), or with
``--estimator ekf`` the paper's single EKF; its row is named "EKF step" either way.

The controller runs closed loop on the simulated robot under the paper's 42 N
constant head push, in episodes of 500 steps (restarted at a fall), so the
steps timed are the ones the controller really meets: transients, active
limits, settled standing. Only the controller's own work is timed (and, in the
second run, the recorder's ``log_step``); the simulator is not. Beside the wall
time, the thread's CPU time of each step is reported: on a shared machine the
wall-time p99 measures the other jobs' time slices as much as the step. The
step less its EKF is reported too (the EKF has its own benchmark and budget).
Both runs sit inside :func:`rt_balance.loop.quiet_gc`, as the loop's do; the
garbage collections that still ran while timing are counted, with their
longest pause.
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import table

import rt_balance as rb
from rt_balance.controllers import BalanceController
from rt_balance.estimator import Ekf
from rt_balance.library.store import TrajectoryLibrary, existing_default
from rt_balance.loop import quiet_gc
from rt_balance.plant import PushProfile, SimulatedRobot
from rt_balance.recording import Recording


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
    robot: rb.Robot, library: TrajectoryLibrary, steps: int, record: Path | None, estimator: str
) -> dict[str, np.ndarray]:
    """Times [s] of every step (and of its parts) over ``steps`` closed-loop steps.

    ``estimator``: "imm" (the controller's default, :class:`PushImm`) or "ekf"
    (the paper's single :class:`Ekf`).
    """
    est = Ekf(robot) if estimator == "ekf" else None
    ctrl = BalanceController(robot, library, estimator=est)
    parts: dict[str, list[float]] = {"EKF step": [], "library lookup": [], "torque QP": []}
    _timed(ctrl.estimator, "step", parts["EKF step"])
    _timed(library, "lookup", parts["library lookup"])
    _timed(ctrl.qp, "solve", parts["torque QP"])
    rec = Recording(robot, record, info="benchmark") if record is not None else None
    times = np.empty(steps)
    cpu = np.empty(steps)
    pauses: list[float] = []
    started = [0.0]

    def gc_pause(phase: str, _info: dict) -> None:
        if phase == "start":
            started[0] = time.perf_counter()
        else:
            pauses.append(time.perf_counter() - started[0])

    with quiet_gc():
        gc.callbacks.append(gc_pause)
        _closed_loop(robot, ctrl, rec, times, cpu)
        gc.callbacks.remove(gc_pause)
    if rec is not None:
        rec.close()
    out = {name: np.array(v) for name, v in parts.items()}
    out["controller step"] = times
    out["cpu"] = cpu
    out["gc"] = np.array(pauses)
    return out


def _closed_loop(
    robot: rb.Robot,
    ctrl: BalanceController,
    rec: Recording | None,
    times: np.ndarray,
    cpu: np.ndarray,
) -> None:
    """Fill times and cpu [s] (steps,) with episodes of the 42 N head push."""
    steps = times.size
    k = 0
    seed = 0
    while k < steps:
        sim = SimulatedRobot(robot, PushProfile.constant(42.0, robot.head), seed=seed)
        seed += 1
        ctrl.reset()
        z = sim.reset()
        for j in range(500):
            if k == steps:
                break
            truth = sim.truth
            c0 = time.thread_time()
            t0 = time.perf_counter()
            u = ctrl.step(z)
            if rec is not None:
                rec.log_step(ctrl.last, truth, j * robot.T)
            times[k] = time.perf_counter() - t0
            cpu[k] = time.thread_time() - c0
            k += 1
            z = sim.apply(u)
            if sim.fallen:
                break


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
    args = parser.parse_args()
    robot = rb.Robot.paper()
    path = args.library or existing_default(robot)
    if path is None:  # TrajectoryLibrary.default would build one: about an hour here
        parser.error(
            "no default library for this model and these build settings: "
            "run 'rt-balance library build' or pass --library."
        )
    library = TrajectoryLibrary.load(path, robot)
    plain = bench(robot, library, args.steps, None, args.estimator)
    with tempfile.TemporaryDirectory() as tmp:
        recorded = bench(robot, library, args.steps, Path(tmp) / "bench.rrd", args.estimator)
    rows = [
        ("EKF step", plain["EKF step"]),
        ("library lookup", plain["library lookup"]),
        ("torque QP", plain["torque QP"]),
        ("controller step (EKF, lookup, eq. 7, QP)", plain["controller step"]),
        ("controller step less the EKF", plain["controller step"] - plain["EKF step"]),
        ("controller step + recording", recorded["controller step"]),
        ("controller step, CPU time", plain["cpu"]),
        ("controller step + recording, CPU time", recorded["cpu"]),
    ]
    goals = {
        "controller step (EKF, lookup, eq. 7, QP)": "p99 <= 500 us",
        "controller step + recording": "p99 <= 2000 us",
        "controller step, CPU time": "p99 <= 500 us",
        "controller step + recording, CPU time": "p99 <= 2000 us",
    }
    print(
        f"library: {library.size} trajectories; estimator {args.estimator}; "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    print(table(rows, unit="us", goals=goals))
    for name, run in (("plain", plain), ("with recording", recorded)):
        pauses = run["gc"]
        longest = f", longest {pauses.max() * 1e6:.0f} us" if pauses.size else ""
        print(f"garbage collections while timing ({name}): {pauses.size}{longest}")


if __name__ == "__main__":
    main()
