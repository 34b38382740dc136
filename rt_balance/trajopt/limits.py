"""The largest recoverable push: the yardstick every controller is compared with.

For a push profile (constant, or a pulse of a given duration) at location r, the
largest magnitude from which the robot can recover at all, i.e. for which an
optimal trajectory meeting every limit exists (:func:`optimal_trajectory` reports
FEASIBLE). Found by bracketing (doubling) and then bisection on the magnitude.

With ``held_rows`` the question is the simulated robot's: the foot must stay
flat at the end of each held 10 ms step as well (:attr:`Problem.held_rows`).
The DDP does not enforce those rows, so each magnitude is judged by the SQP
with them, started from the knot rows' optimum of the same push and from the
nearest trajectory already found to meet them: a magnitude is held-feasible
when one of those solves meets every limit. Every such verdict is a
trajectory, so the result is a lower bound of the held limit (the SQP can fail
where a trajectory exists), and the knot rows' limit an upper bound.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from rt_balance.robot import Robot
from rt_balance.trajopt.optimal import held_solve, optimal_trajectory
from rt_balance.trajopt.problem import DEFAULT_HORIZON, Problem, TrajectoryResult

__all__ = ["max_recoverable_push", "push_profile"]

log = logging.getLogger(__name__)

_FIRST_GUESS = 20.0
"""First push magnitude tried when bracketing [N]."""

_MAX_PUSH = 2000.0
"""Magnitude beyond which the bracketing gives up [N]."""


def push_profile(
    robot: Robot, p: float, r: float, duration: float | None, horizon: int
) -> np.ndarray:
    """The (horizon, 2) push profile: p held throughout, or for ``duration`` seconds."""
    profile = np.zeros((horizon, 2))
    profile[:, 1] = r
    steps = horizon if duration is None else min(horizon, round(duration / robot.T))
    profile[:steps, 0] = p
    return profile


def max_recoverable_push(
    robot: Robot,
    r: float,
    *,
    direction: int = 1,
    duration: float | None = None,
    tol: float = 0.5,
    horizon: int = DEFAULT_HORIZON,
    held_rows: bool = False,
) -> float:
    """Largest push magnitude [N] at r from which an optimal trajectory recovers.

    The robot starts upright and still; the push is held for the whole horizon
    (``duration=None``) or for ``duration`` seconds and then released. Each
    magnitude is judged by :func:`optimal_trajectory`: warm-started from the
    nearest feasible solution found so far, and from the cold SQP start when the
    warm start fails, so "infeasible" means both failed.

    Args:
        robot: The model.
        r: Push location on the pushed link [m].
        direction: +1 forward (+x), -1 backward.
        duration: Pulse length [s], or None for a constant push.
        tol: Width of the final bracket [N].
        horizon: Knots of each optimal-control problem.
        held_rows: Judge by the foot rows at the end of each held step too
            (module docstring): the result is then a lower bound.

    Returns:
        The largest feasible magnitude found, signed by ``direction`` [N] (the
        true limit lies within ``tol`` above it; with ``held_rows``, at or
        above it).

    Raises:
        ValueError: Bad direction, duration, tolerance or location, or no
            trajectory at all for the zero push.
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}.")
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration must be a positive number of seconds or None, got {duration}.")
    if not (math.isfinite(tol) and tol > 0.0):
        raise ValueError(f"tol must be a positive force [N], got {tol}.")
    robot.check_push(0.0, r)
    return _largest_recoverable(robot, r, direction, duration, tol, horizon, held_rows)[0]


def _largest_recoverable(
    robot: Robot,
    r: float,
    direction: int,
    duration: float | None,
    tol: float,
    horizon: int,
    held_rows: bool,
) -> tuple[float, TrajectoryResult]:
    """:func:`max_recoverable_push` on checked arguments, and its witness.

    Returns:
        The signed limit [N] and the trajectory found feasible there (with
        ``held_rows``, the held SQP's: it meets the held rows).
    """
    x0 = np.zeros(robot.nx)
    solved: dict[float, TrajectoryResult] = {}
    held: dict[float, TrajectoryResult] = {}

    def feasible(p: float) -> bool:
        profile = push_profile(robot, direction * p, r, duration, horizon)
        res = None
        if solved:
            res = optimal_trajectory(robot, x0, profile, warm_start=_nearest(solved, p))
        if res is None or not res.feasible:
            res = optimal_trajectory(robot, x0, profile)
        log.info("push %+.3f N at r = %.3f m: %s (%s)", direction * p, r, res.status, res.message)
        if res.feasible:
            solved[p] = res
        if not (held_rows and res.feasible):
            return res.feasible
        problem = Problem.build(robot, x0, profile, held_rows=True)
        for start in (res, *([_nearest(held, p)] if held else [])):
            sqp = held_solve(problem, start)
            if sqp is not None:
                held[p] = sqp
                return True
        return False

    if not feasible(0.0):
        rows = " with the held rows" if held_rows else ""
        raise ValueError(f"not even the zero push has a feasible trajectory{rows}.")
    found = held if held_rows else solved
    lo, hi = 0.0, _FIRST_GUESS
    while feasible(hi):
        lo, hi = hi, 2.0 * hi
        if hi > _MAX_PUSH:
            log.warning("every push up to %.0f N is recoverable; stopping there.", lo)
            return direction * lo, found[lo]
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            lo = mid
        else:
            hi = mid
        log.info("largest recoverable push in [%.3f, %.3f] N", lo, hi)
    return direction * lo, found[lo]


def _nearest(solved: dict[float, TrajectoryResult], p: float) -> TrajectoryResult:
    """The solution in ``solved`` (keyed by push magnitude [N]) whose push is nearest p."""
    return solved[min(solved, key=lambda q: abs(q - p))]
