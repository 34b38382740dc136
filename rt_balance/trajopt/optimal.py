"""The optimal trajectory of one balance problem: ``rb.optimal_trajectory`` of DESIGN.md.

Cold start (paper IV.A): the constrained initializer (SQP on the multiple-shooting
transcription, the role SNOPT plays) from standing still, run to a loose tolerance
(``_INIT_TOL``), then DDP from its solution for the refined trajectory and the
neighbouring-optimal gains of eq. (5). Should the DDP fail, the SQP is finished to
its own tolerance and returned without gains.

Warm start (paper IV.B): the neighbouring-optimal control of a nearby trajectory,
``u = us[k] - K[k] (x - xs[k])`` (eq. 4, clipped to the torque box), rolled out
from the new x0 under the new push, then refined by DDP.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np

from rt_balance.cost import Cost, lqr
from rt_balance.robot import Equilibrium, Robot
from rt_balance.trajopt.ddp import gains_at, solve_ddp
from rt_balance.trajopt.problem import (
    COP_MARGIN,
    DEFAULT_HORIZON,
    Problem,
    Status,
    TrajectoryResult,
)
from rt_balance.trajopt.transcription import MIN_INCREMENT, solve_sqp

__all__ = ["held_plan", "held_solve", "optimal_trajectory"]

log = logging.getLogger(__name__)

_INIT_TOL = 3e-3
"""Violation [state and torque units] at which the initializer hands over to the DDP.

The DDP's rollouts meet the dynamics exactly and its augmented Lagrangian the
limits, so it needs a good start, not a feasible one: from 3e-3 instead of 1e-4
the SQP stops five iterations earlier on the 42 N head push (cold solve 638 ->
490 ms), and the optima of the 50, 55, -38 N head pushes and of the library's
margin problems (47, -35 N, an instantaneous push) are the same."""
_HELD_TOL = 1e-6
"""Largest violation [state, torque and foot-row units] of an SQP solution with the
held rows judged to meet them (:func:`held_solve`): the DDP's ``foot_tol``, here on
every family (the DDP accepts 1e-5 on the state box)."""
_INIT_RTOL = 1e-3
"""Relative cost decrease per SQP step below which the initializer hands over.

The SQP is Gauss-Newton and converges linearly; the DDP, exact near the
solution, finishes in a few iterations from here (42 N head push: 12 SQP
iterations instead of 28, the DDP 5 either way)."""


def optimal_trajectory(
    robot: Robot,
    x0: np.ndarray,
    push: tuple[float, float] | np.ndarray = (0.0, 0.0),
    horizon: int = DEFAULT_HORIZON,
    *,
    warm_start: TrajectoryResult | None = None,
    cost: Cost | None = None,
    max_iter: int = 100,
    cop_margin: float = COP_MARGIN,
    angle_margin: float = 0.0,
    min_increment: float = MIN_INCREMENT,
) -> TrajectoryResult:
    """The optimal trajectory from x0 under a push, with its feedback gains.

    Args:
        robot: The model.
        x0: (nx,) initial state [rad, rad/s].
        push: ``(p, r)`` [N, m] held constant, or an (N, 2) profile over time.
        horizon: Number of knots N for a constant push (T seconds each).
        warm_start: A solution of a nearby problem with the same number of knots;
            its eq. (4) control starts the DDP instead of the SQP initializer.
        cost: The criterion of eq. (1) (default: the paper's).
        max_iter: Most DDP iterations.
        cop_margin: Margin [m] the trajectory keeps between the centre of pressure
            and the sole's edges (the run-time torque QP keeps a smaller one, so
            the feedback has room).
        angle_margin: Margin [rad] it keeps from the joint-angle limits, which
            no torque limit protects at run time.
        min_increment: Smallest step of the SQP initializer's continuation
            (:data:`rt_balance.trajopt.transcription.MIN_INCREMENT`; finer gives
            up later: from rest, 56.0 N at the head with the library's margins is
            judged infeasible at 1/8 and solved at 1/16, 55.5 and 56.5 N at both).

    Returns:
        xs (N+1, nx), us (N, nu), K (N, nu, nx) with ``u = us[k] - K[k] (x - xs[k])``,
        cost, status, iterations, solve time (the whole call) and a message. An
        SQP verdict of INFEASIBLE is returned as it is. When the DDP fails but
        the SQP solution is feasible, that solution is returned (solver "sqp",
        K all zero) and the message says so.

    Raises:
        ValueError: Bad x0, push, horizon or a warm start of the wrong size.
    """
    start = time.perf_counter()
    problem = Problem.build(robot, x0, push, horizon, cost, cop_margin, angle_margin)
    if warm_start is not None:
        _check_warm_start(problem, warm_start)
        res = solve_ddp(
            problem,
            warm_start.us,
            warm_start.xs,
            warm_start.K,
            max_iter=max_iter,
            multipliers=warm_start.multipliers,
        )
        message = f"warm-started {res.message}"
        return replace(res, solve_time=time.perf_counter() - start, message=message)
    sqp = solve_sqp(problem, tol=_INIT_TOL, rtol=_INIT_RTOL, min_increment=min_increment)
    log.info("SQP %s in %.2f s: %s", sqp.status, sqp.solve_time, sqp.message)
    if sqp.status is Status.INFEASIBLE:
        # The initializer's verdict: its QP found no trajectory meeting the limits.
        return replace(sqp, solve_time=time.perf_counter() - start)
    gain = _lqr_gain(problem)
    ddp = solve_ddp(
        problem,
        sqp.us,
        sqp.xs,
        np.broadcast_to(gain, problem.push.shape[:1] + gain.shape),
        max_iter=max_iter,
    )
    elapsed = time.perf_counter() - start
    if ddp.feasible:
        message = f"SQP ({sqp.status}, cost {sqp.cost:.6g}) then {ddp.message}"
        return replace(
            ddp, solve_time=elapsed, iterations=sqp.iterations + ddp.iterations, message=message
        )
    if sqp.feasible:
        # The initializer stopped early; finished, it is the answer (without gains).
        sqp = solve_sqp(problem, sqp.xs, sqp.us, min_increment=min_increment)
        elapsed = time.perf_counter() - start
    if sqp.feasible:
        message = (
            f"DDP refinement failed ({ddp.status}: {ddp.message}); this is the feasible SQP "
            "solution, which carries no feedback gains (K = 0)."
        )
        return replace(sqp, solve_time=elapsed, message=message)
    status = Status.INFEASIBLE if Status.INFEASIBLE in (sqp.status, ddp.status) else ddp.status
    best = ddp if max(ddp.violation.values()) <= max(sqp.violation.values()) else sqp
    message = (
        f"no feasible trajectory: SQP {sqp.status} ({sqp.message}), "
        f"then DDP {ddp.status} ({ddp.message})"
    )
    return replace(best, status=status, solve_time=elapsed, message=message)


def held_solve(problem: Problem, start: TrajectoryResult) -> TrajectoryResult | None:
    """The SQP of ``problem`` (with :attr:`Problem.held_rows`) from ``start``'s trajectory.

    Without the continuation: from a guess near the answer its cold stages,
    minutes of proxsuite near the limit, find nothing the guess does not.

    Returns:
        The SQP's trajectory, or None when it does not meet every limit to
        ``_HELD_TOL`` (a statement about the SQP from this start).
    """
    sqp = solve_sqp(problem, start.xs, start.us, tol=_HELD_TOL, continuation=False)
    log.info("held rows from the %s: %s (%s)", start.solver, sqp.status, sqp.message)
    return sqp if max(sqp.violation.values()) <= _HELD_TOL else None


def held_plan(result: TrajectoryResult, problem: Problem) -> TrajectoryResult | None:
    """A DDP optimum of ``problem`` made to meet the foot rows at each held step's end too.

    The SQP with :attr:`Problem.held_rows` from the optimum
    (:func:`held_solve`), then the DDP's gains made again along its trajectory
    (:func:`rt_balance.trajopt.ddp.gains_at`, the optimum's multipliers on the
    rows at their bound). A
    plan the robot can follow holding each torque for T: the knot optima put
    the centre of pressure past the toe by a step's end (the paper's robot's
    for 42 N at the head by 1.7 N m of ankle moment), and the simulated robot
    following one tilts its foot there. The DDP does not enforce the held rows
    itself, so the gains are its knot problem's along the held trajectory.

    Args:
        result: A feasible DDP solution of ``problem`` (with its multipliers).
        problem: Its problem, without held rows.

    Returns:
        The held trajectory (solver ``"held"``, its cost and violations under
        the held rows, the recomputed gains; the optimum's multipliers, for a
        DDP warm-started from it, its iterations and solve time), or None when
        the SQP does not meet every row to 1e-6 or the gains fail.
    """
    if problem.held_rows or result.multipliers is None:
        raise ValueError("held_plan needs a DDP solution of a problem without held rows.")
    sqp = held_solve(replace(problem, held_rows=True), result)
    if sqp is None:
        return None
    K = gains_at(problem, sqp.xs, sqp.us, result.multipliers)
    if K is None:
        return None
    return replace(
        result,
        xs=sqp.xs,
        us=sqp.us,
        K=K,
        cost=sqp.cost,
        violation=sqp.violation,
        solver="held",
        message=f"{result.message[:-1]}; held by the SQP: {sqp.message}",
    )


def _lqr_gain(problem: Problem) -> np.ndarray:
    """LQR gain (nu, nx) at the last target: it keeps the first DDP rollout near the SQP's."""
    p, r = problem.push[-1]
    eq = Equilibrium(problem.x_d[-1], problem.u_d[-1], float(p), float(r))
    return lqr(problem.robot, eq, problem.cost).K


def _check_warm_start(problem: Problem, warm: TrajectoryResult) -> None:
    """Raise ValueError unless the warm start fits the problem and is finite."""
    N, nx, nu = problem.N, problem.robot.nx, problem.robot.nu
    if warm.xs.shape != (N + 1, nx) or warm.us.shape != (N, nu) or warm.K.shape != (N, nu, nx):
        raise ValueError(
            f"warm_start has {warm.us.shape[0]} knots of shape {warm.xs.shape[1:]}/"
            f"{warm.us.shape[1:]}, the problem needs {N} knots of ({nx},)/({nu},)."
        )
    if not all(np.all(np.isfinite(a)) for a in (warm.xs, warm.us, warm.K)):
        raise ValueError("warm_start holds non-finite values.")
