"""Torque QP timings: one ``TorqueQP.solve`` over >= 10^4 solves, on two workloads.

* closed loop: the arguments the library controller (IMM estimator, measured
  ankle force) passed to its QP in closed-loop episodes of 500 steps on the
  simulated robot under constant head pushes of 42 N, 60 N and -35 N in turn
  (restarted at a fall), replayed in order through a fresh QP, so that its
  warm starts see the sequence they saw in the loop. Most of these steps have
  u_des inside every limit.
* moving target: the sweep of tests/test_torque_qp.py's warm-start test (u_des
  swinging across the toe, heel and hip limits while the state drifts, 20 N
  at the head; the drift clipped to the joint and speed limits over the
  longer run): an active limit at most steps, so the closed form and
  proxsuite run often.

Beside each, the part of the solve spent linearising the ankle force and the
accelerations (at the estimate and at the end of the step) on the same inputs.

The closed-loop workload needs the default library (built or shipped); it is
left out without one.

Run: ``python benchmarks/bench_torque_qp.py [--solves N]``.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable

import numpy as np
from _timing import measure, table

import rt_balance as rb
from rt_balance.controllers import BalanceController
from rt_balance.library.store import TrajectoryLibrary, existing_default
from rt_balance.plant import PushProfile, SimulatedRobot
from rt_balance.torque_qp import TorqueQP, _Linearisation

Call = tuple[np.ndarray, np.ndarray, float, float, np.ndarray, np.ndarray | None]


def closed_loop_calls(robot: rb.Robot, library: TrajectoryLibrary, solves: int) -> list[Call]:
    """The arguments of ``solves`` QP solves (u_des, x_hat, p_hat, r_hat, u_prev, f_measured)."""
    ctrl = BalanceController(robot, library)
    calls: list[Call] = []
    inner = ctrl.qp.solve

    def record(*args: object) -> object:
        calls.append(tuple(np.array(a) if isinstance(a, np.ndarray) else a for a in args))
        return inner(*args)

    ctrl.qp.solve = record
    episode = 0
    while len(calls) < solves:
        push = (42.0, 60.0, -35.0)[episode % 3]
        sim = SimulatedRobot(robot, PushProfile.constant(push, robot.head), seed=episode)
        episode += 1
        ctrl.reset()
        z = sim.reset()
        for _ in range(500):
            if len(calls) == solves:
                break
            z = sim.apply(ctrl.step(z))
            if sim.fallen:
                break
    return calls


def moving_target_calls(robot: rb.Robot, solves: int) -> list[Call]:
    """The warm-start test's sweep, ``solves`` steps long, with no measured force."""
    rng = np.random.default_rng(5)
    x = np.array([0.05, 0.2, 0.1, -0.2])
    calls: list[Call] = []
    for k in range(solves):
        u_des = np.array([60.0 * math.sin(0.05 * k), 200.0 * math.cos(0.03 * k)])
        x = x + 0.02 * rng.standard_normal(4) * [0.1, 0.1, 1.0, 1.0]
        x = np.clip(x, np.r_[robot.q_lower, -robot.v_max], np.r_[robot.q_upper, robot.v_max])
        calls.append((u_des, x, 20.0, robot.head, np.zeros(2), None))
    return calls


def replay(fun: Callable[[Call], object], calls: list[Call]) -> Callable[[], None]:
    """A function calling ``fun`` on the next call of ``calls`` (cycling) at each call."""
    state = {"k": 0}

    def step() -> None:
        fun(calls[state["k"] % len(calls)])
        state["k"] += 1

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solves", type=int, default=10_000)
    solves = parser.parse_args().solves
    robot = rb.Robot.paper()
    warmup = 20
    workloads = [("moving target", moving_target_calls(robot, solves + warmup))]
    path = existing_default(robot)
    if path is None:  # TrajectoryLibrary.default would build one: about an hour here
        print("no default library for this model: the closed-loop workload is left out")
    else:
        library = TrajectoryLibrary.load(path, robot)
        workloads.insert(0, ("closed loop", closed_loop_calls(robot, library, solves + warmup)))
    rows = []
    counts = []
    for name, calls in workloads:
        qp = TorqueQP(robot)
        lin = _Linearisation(robot)
        times = measure(replay(lambda c, qp=qp: qp.solve(*c), calls), solves, warmup)
        rows.append((f"TorqueQP.solve, {name}", times))
        counts.append(
            f"{name}: {qp.solves} solves, {qp.closed_forms} closed forms, "
            f"{qp.fallbacks} fallbacks, {qp.stale_warm_starts} stale warm starts"
        )
        rows.append(
            (
                "  of which the linearisation",
                measure(replay(lambda c, lin=lin: linearise(lin, c), calls), solves),
            )
        )
    print(f"load average {os.getloadavg()[0]:.2f}")
    print(table(rows, "us"))
    print("\n".join(counts))


def linearise(lin: _Linearisation, call: Call) -> None:
    """The linearisation ``TorqueQP.solve`` makes for ``call``: at x_hat and at the step's end."""
    robot = lin.robot
    _, x, p, r, u_prev, _ = call
    prev = np.clip(u_prev, -robot.u_max, robot.u_max)
    r = min(max(r, 0.0), robot.head)
    lin.at(np.array(x, dtype=float), prev, float(p), float(r), end=True)


if __name__ == "__main__":
    main()
