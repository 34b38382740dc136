"""The torque QP: the feedback torque brought inside the torque and foot limits.

Notation (``nu`` torques, the robot's foot with heel ``heel`` < 0 < ``toe`` and
ankle height ``h``, all at the current estimate ``(x_hat, p_hat, r_hat)``)::

    minimise    ||u - u_des||^2                                   u (nu,) [N m]
    subject to  -u_max <= u <= u_max                              torque box
                (heel + m) f_z(u) <= tau_a - h f_x(u) <= (toe - m) f_z(u)   foot flat
                f_z(u) >= F_Z_MIN                                  foot loaded
                a_min(x_hat) <= a(u) <= a_max(x_hat)               joint can stop

with ``f(u) = f(x_hat, u_prev, p_hat, r_hat) + df/du (u - u_prev)`` the ankle
force, exactly affine in ``u`` (shifted to pass through the measured ankle force
when the controller has a trustworthy one: z(k) is the force at this very state
with u_prev applied), and ``m`` a centre-of-pressure margin [m] for the
remaining error. The torque is held for 10 ms while the state moves, and
the centre of pressure drifts with it (by several millimetres near the toe in
a hard recovery): the same three foot rows are imposed at the end of the step
too, on the state the held torque reaches, the Taylor step of
:meth:`Robot.predict_derivatives` (``q + T v + T^2/2 a + T^3/6 j``, ``v + T a
+ T^2/2 j``, the jerk ``j`` from the ABA derivatives at hand), with the ankle
force there linearised in ``u`` about ``u_prev`` (``_end`` rows; the state's
slopes ``T^2/2 M^-1`` and ``T M^-1``). Not on the optimiser's semi-implicit
Euler step of eq. (2), whose ``q + T v + T^2 a`` moves the angles twice as
far. At the library's first torque under the 62.5 N head push, the end
state's centre of pressure against the 1 kHz plant's: 0.003 mm off (Euler
1.09 mm) from standing, 0.05 mm (Euler 4.0 mm) from ``(0.02, -0.3)`` rad
moving at ``(0.4, -2.0)`` rad/s, 1.1 mm (Euler 33 mm) from ``(0.05, -0.8)``
rad at ``(0.2, -3.0)`` rad/s. When the answer moves the torque far from
``u_prev`` the end rows are linearised again at it and the QP solved once
more (``relinearise``), and given the estimate's covariance they keep
``end_sigmas`` standard deviations of its error (:func:`_end_spread_kernel`).
The QP is proxsuite's
dense solver, warm-started from the previous step; the box sits in the ``C``
rows (proxsuite's box mode breaks warm starts). proxsuite's warm start has one
more trap: when a limit loosens, the previous point and its multipliers pass
its stopping test at iteration 0 although the limit is no longer tight, so
every warm answer is checked for complementarity and, if stale, solved again
from the previous point with zero duals; a warm start proxsuite does not
solve (it has called a feasible QP primal infeasible) is solved again from
cold. Most solves need no proxsuite at
all: u_des already inside every limit is its own answer, and a minimiser with
a single active row (the toe or the heel: about nine in ten of the steps with
an active limit in the benchmark's recoveries) is the projection onto that
row, checked against the KKT conditions.

The joint rows (beyond the paper) keep every joint able to stop inside its
range: with ``a(u) = a(u_prev) + M^-1 (u - u_prev)`` exactly affine in u and
the step's semi-implicit Euler ``v+ = v + T a``, ``q+ = q + T v+``, the
velocity after the step must be one the joint can brake from at ``brake``
[rad/s^2] before ``margin`` short of its limit::

    v+ >= beta T - sqrt(beta^2 T^2 + 2 beta (q - q_lower - margin))   (and <= mirrored)

(the larger root of ``v+^2 = 2 beta (q + T v+ - q_lower - margin)``; at or past
the margin, ``v+`` must not point further out). The library's deepest
recoveries plan the hip to within 0.03 rad of its flexion limit; under
estimation error the feedback of eq. (7) overshoots it by tenths of a radian
(the 42 N head push with the IMM estimator fell so at 0.45 s), and these rows
brake the joint in time instead.

When proxsuite does not return a finite point that meets every row, the
exact projection of ``u_des`` onto the polytope is computed instead by
enumerating the active sets of at most ``nu`` rows (``sum_k C(2 nu + 6 + 2 nq, k)``
small solves: 105 for two joints, batched by size), and the fallback is
counted. If the limits admit no torque, the joint rows are dropped first
(status ``"joint_infeasible"``), then the end-of-step rows
(``"end_infeasible"``); if even the rows at the estimate admit none, the
command keeps the torque box and puts the centre of pressure as near the sole
as the box allows (``"infeasible"``).

Cost (the step's budget is 0.5 ms p99): two Pinocchio calls (ABA derivatives,
at the estimate and at the end of the step; the centre of mass's acceleration
in closed form from them), two more when the rows are linearised again, and
the glue around them. The glue, the rows, the checks and the closed
form run in numba kernels: for a handful of torques each NumPy operation or
list comprehension costs its Python overhead rather than its arithmetic, and a
solve made dozens of them. The linearisation fills preallocated arrays
(:class:`_Linearisation`: two Pinocchio calls, three compiled ones) and the
rows are built into the QP's own; the names of the active limits are kept per
set of limits.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass

import numba
import numpy as np
import pinocchio as pin
import proxsuite

from rt_balance.robot import (
    Foot,
    Robot,
    _com_force_kernel,
    _taylor_state_kernel,
    _torque_terms_kernel,
)
from rt_balance.trajopt.problem import F_Z_MIN

__all__ = ["QpResult", "TorqueQP", "foot_rows", "foot_rows_end", "joint_rows", "limit_names"]

log = logging.getLogger(__name__)

_INF = 1e20
RELINEARISE_MOVE = 5.0
"""How far [N m] an answer must move a torque from ``u_prev`` for ``relinearise``.

The end rows' error is second order in the move: 0.28 N m of row (10.9 mm of
centre of pressure, ``f_z`` 26 N) for the 170 N m hip jump of the 52 N head
push, so about 2.5e-4 N m (0.01 mm there) for 5 N m. At 0.5 N m the
three-link human's feedback relinearised 78 % of its steps under a 20 N head
push (its torque QP 139-145 us median against 64-67), at 5 N m 4 %.
"""
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_STATUS = {
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED: "solved",
    proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: "max_iter",
    proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxsuite.proxqp.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
}


@dataclass(frozen=True)
class QpResult:
    """The command the QP chose and how it got there.

    Attributes:
        u: (nu,) the command [N m], finite and inside the torque box always,
            inside the foot limits whenever they admit a torque.
        status: ``"solved"`` (proxsuite), or why it fell back: ``"max_iter"``,
            ``"primal_infeasible"``, ``"dual_infeasible"``, ``"non_finite"``,
            ``"violated"`` (proxsuite's point broke a row), ``"bad_input"``
            (a non-finite estimate or u_des), ``"end_infeasible"`` (only the rows
            at the estimate could be met), ``"infeasible"`` (no torque meets the
            limits at the estimate: best effort).
        fallback: True when the command comes from the fallback projection, not
            from the QP (u_des itself, the one-active-row closed form or proxsuite).
        active: Names of the limits the command sits on (``"<joint>_max"``,
            ``"<joint>_min"``, ``"toe"``, ``"heel"``, ``"lift"``, and the same three
            with ``_end`` at the end of the step).
        solve_time: Wall time of the whole solve [s].
    """

    u: np.ndarray
    status: str
    fallback: bool
    active: tuple[str, ...]
    solve_time: float


def foot_rows(
    robot: Robot,
    x: np.ndarray,
    u_prev: np.ndarray,
    p: float,
    r: float,
    cop_margin: float = 0.0,
    f_offset: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The foot limits as rows ``A u <= b`` at a state, from the affine ankle force.

    Rows: toe ``tau_a - h f_x - (toe - m) f_z <= 0``, heel
    ``(heel + m) f_z - tau_a + h f_x <= 0``, lift ``F_Z_MIN - f_z <= 0``.

    Args:
        robot: The model. x: (nx,) state. u_prev: (nu,) the torque the force is
            linearised at (exact: f is affine in u). p, r: push [N], location [m].
        cop_margin: Margin m [m] kept between the centre of pressure and the sole's edges.
        f_offset: (2,) added to the model's force at ``u_prev`` [N] (the measured
            minus the modelled force: the rows then pass through the measurement).

    Returns:
        A (3, nu) and b (3,).

    Raises:
        ValueError: A shape, a non-finite value or a push off the link.
    """
    lin = _Linearisation(robot)
    prev = np.array(u_prev, dtype=float)
    lin.at(np.array(x, dtype=float), prev, float(p), float(r), end=False)
    return _foot_arrays(robot, lin.f0, lin.du0, prev, cop_margin, f_offset)


def foot_rows_end(
    robot: Robot,
    x: np.ndarray,
    u_prev: np.ndarray,
    p: float,
    r: float,
    cop_margin: float = 0.0,
    f_offset: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The foot rows at the end of the step, ``x(k+1) = f(x, u)`` (eq. 2), linearised in u.

    ``f_end(u) = f(x1, u_prev) + (df/dx dx1/du + df/du) (u - u_prev)`` with
    ``x1 = f(x, u_prev)``: first order in ``u - u_prev`` (the state moves by
    O(T) with the torque), exact in the ankle force's own dependence on u.
    ``f_offset`` as in :func:`foot_rows` (the model error at the start, carried over).

    Returns:
        A (3, nu) and b (3,), rows as in :func:`foot_rows`.

    Raises:
        ValueError: A shape, a non-finite value or a push off the link.
    """
    lin = _Linearisation(robot)
    prev = np.array(u_prev, dtype=float)
    lin.at(np.array(x, dtype=float), prev, float(p), float(r), end=True)
    return _foot_arrays(robot, lin.f1, lin.du1, prev, cop_margin, f_offset)


def _foot_arrays(
    robot: Robot,
    f: np.ndarray,
    du: np.ndarray,
    u_prev: np.ndarray,
    cop_margin: float,
    f_offset: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The foot rows A (3, nu), b (3,) of the force ``f + du (u - u_prev)`` shifted by f_offset."""
    if f_offset is not None:
        f = f + np.array(f_offset, dtype=float)
    A, b = np.empty((3, robot.nu)), np.empty(3)
    _foot_kernel(f, du, u_prev, _foot_constants(robot.foot, cop_margin), A, b)
    return A, b


def _foot_constants(foot: Foot, cop_margin: float) -> np.ndarray:
    """``(h, toe - m, heel + m, F_Z_MIN)`` [m, m, m, N] for :func:`_foot_kernel`."""
    return np.array([foot.ankle_height, foot.toe - cop_margin, foot.heel + cop_margin, F_Z_MIN])


class _Linearisation:
    """The ankle force and the accelerations, affine in u, at a state and at the step's end.

    Preallocated arrays, filled by :meth:`at` (one solve's two Pinocchio calls
    and three compiled calls, no NumPy array of its own made). After ``at(x,
    u_prev, p, r, end)``:

    Attributes:
        f0: (2,) ankle force (f_x, f_z) [N] at x with ``u_prev`` applied.
        du0: (2, nu) its slope df/du [N per N m], ``m J_com M^-1`` (rows x, z).
        a0: (nv,) joint accelerations [rad/s^2] at x with ``u_prev`` applied.
        minv0: (nv, nu) their slope ``M^-1``.
        f1, du1: (2,), (2, nu) the ankle force at the end of the step, at
            ``x1``, the Taylor step with ``u_prev`` held
            (:func:`rt_balance.robot._taylor_state_kernel`), and its total
            derivative in u, ``df/dq dq1/du + df/dv dv1/du + df/du`` with
            ``dv1/du = T M^-1`` and ``dq1/du = T^2/2 M^-1`` (the jerk's own
            slope left out: what :meth:`Robot.ankle_force_derivatives` at x1
            chained with those slopes gives). Only with ``end``.
        jac0, jac_a0: (2, width), (nv, width) the Jacobians of the force and of
            the accelerations at x in ``(q, v, u, p, r)``, ``width = nx + nu + 2``
            (:func:`rt_balance.robot._com_force_kernel`'s), and jac1 (2, width)
            the force's at x1. Only with ``end``.

    The force and its slopes are what :meth:`Robot.ankle_force_derivatives`
    gives (to about 1e-13 of each row's largest entry), from Pinocchio's ABA
    derivatives and the centre of mass's acceleration in closed form, as the
    filters' (:func:`rt_balance.robot._com_force_kernel`).

    Args:
        robot: The model.
    """

    def __init__(self, robot: Robot) -> None:
        nq, nu = robot.nq, robot.nu
        self.robot = robot
        self._model, self._data, self._ddq = robot.model, robot.data, robot._ddq
        self._chain, self._k, self._r_limit = robot._chain, robot.push_link, robot._r_limit
        self._segments = robot._segments
        self._nx, self._nu = robot.nx, nu
        self._T = robot.T
        self._weight = robot.total_mass * robot.g
        self._q, self._v, self._tau = np.empty(nq), np.empty(nq), np.empty(nq)
        self._w = np.empty((nq, nq + 2))
        self._x1 = np.empty(robot.nx)
        width = robot.nx + nu + 2
        self._jac_a, self._jac = np.empty((nq, width)), np.empty((2, width))
        self.f0, self.du0 = np.empty(2), np.empty((2, nu))
        self.a0, self.minv0 = np.empty(nq), np.empty((nq, nu))
        self.f1, self.du1 = np.empty(2), np.empty((2, nu))
        self.jac0, self.jac_a0 = np.empty((2, width)), np.empty((nq, width))
        self.jac1 = self._jac  # the end kernel's scratch: the force's Jacobian at x1

    def at(self, x: np.ndarray, u_prev: np.ndarray, p: float, r: float, end: bool) -> None:
        """Fill the attributes at ``(x, u_prev, p, r)`` (the ``_1`` ones only with ``end``).

        Args:
            x: (nx,) state. u_prev: (nu,) torque [N m], finite. p, r: Push [N]
                and its location on the pushed link [m], Python floats.
            end: Linearise at the end of the step too.

        Raises:
            ValueError: A shape, a non-finite value, a push off the link, or
                (with ``end``) a state at the end of the step that is not finite.
        """
        nx = self._nx
        if x.shape != (nx,) or u_prev.shape != (self._nu,):
            raise ValueError(f"state must have shape ({nx},) and control ({self._nu},).")
        model, data, ddq = self._model, self._data, self._ddq
        q, v, tau, w = self._q, self._v, self._tau, self._w
        chain, k, r_limit = self._chain, self._k, self._r_limit
        if not _torque_terms_kernel(x, u_prev, p, r, chain, k, r_limit, q, v, tau, w):
            raise ValueError("state, control or push not finite, or the push is off the link.")
        a_q, a_v, minv = pin.computeABADerivatives(model, data, q, v, tau)
        if not _start_kernel(
            x, u_prev, q, v, tau, w, ddq, a_q, a_v, minv, self._segments, p, r, self._weight,
            self._T, chain, k, r_limit, self._jac_a, self._jac, self.a0, self.minv0, self.f0,
            self.du0, self._x1, end,
        ):  # fmt: skip
            raise ValueError("the state at the end of the step is not finite.")
        if not end:
            return
        self.jac0[:] = self._jac
        self.jac_a0[:] = self._jac_a
        a_q, a_v, minv = pin.computeABADerivatives(model, data, q, v, tau)
        _end_kernel(
            q, v, ddq, a_q, a_v, minv, w, self._segments, p, self._weight, self.minv0, self._T,
            self._jac_a, self._jac, self.f1, self.du1,
        )  # fmt: skip


def _finite(v: object, n: int) -> np.ndarray | None:
    """``v`` as a new (n,) array, or None if it has another shape or a non-finite value."""
    a = np.array(v, dtype=float)
    if a.shape != (n,):
        return None
    return a if math.isfinite(sum(a.tolist())) else None


def _square(M: object, n: int) -> np.ndarray | None:
    """``M`` as an (n, n) float array (itself when it is one), or None for another shape.

    Its values are checked where they are used (:func:`_end_spread_kernel`).
    """
    if isinstance(M, np.ndarray) and M.dtype == np.float64 and M.shape == (n, n):
        return M
    try:
        a = np.array(M, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (n, n) else None


def joint_rows(
    robot: Robot,
    x: np.ndarray,
    u_prev: np.ndarray,
    a: np.ndarray,
    minv: np.ndarray,
    brake: float,
    margin: float,
) -> tuple[list[list[float]], list[float]]:
    """The joint rows ``A u <= b`` (lower, then upper, per joint) of the module docstring.

    Args:
        robot: The model. x: (nx,) state. u_prev: (nu,) the torque [N m] at
            which ``a`` (nv,) [rad/s^2] and its slope ``minv`` (nv, nu) were
            taken (exact: the accelerations are affine in u, see
            :class:`~rt_balance.robot.AnkleForceDerivatives`). brake:
            Deceleration a joint can count on [rad/s^2]. margin: Distance
            kept from each joint limit [rad].

    Returns:
        A as 2 nq lists of nu floats, b as 2 nq floats.
    """
    A, b = np.empty((2 * robot.nq, robot.nu)), np.empty(2 * robot.nq)
    _joint_kernel(
        np.array(x, dtype=float),
        np.array(u_prev, dtype=float),
        np.array(a, dtype=float),
        np.array(minv, dtype=float),
        _stop_constants(robot, brake, margin),
        A,
        b,
    )
    return A.tolist(), b.tolist()


def _stop_constants(robot: Robot, brake: float, margin: float) -> np.ndarray:
    """``(q_lower, q_upper, brake, margin, T)`` (2 nq + 3,) [rad, rad/s^2, rad, s] of the stops.

    For :func:`_joint_kernel`; a brake that is not positive means no joint rows.
    """
    return np.concatenate((robot.q_lower, robot.q_upper, [brake, margin, robot.T]))


def limit_names(robot: Robot) -> tuple[str, ...]:
    """Names of the QP's limits, in row order: box maxima, box minima, foot rows, joint rows."""
    return (
        *(f"{j}_max" for j in robot.joint_names),
        *(f"{j}_min" for j in robot.joint_names),
        "toe",
        "heel",
        "lift",
        "toe_end",
        "heel_end",
        "lift_end",
        *(f"{j}_{side}_stop" for j in robot.joint_names for side in ("low", "high")),
    )


class TorqueQP:
    """The warm-started proxsuite QP of the module docstring, with its fallback.

    The settings below are fixed at construction (the rows' constants are built from them).

    Args:
        robot: The model (its torque limits and foot).
        cop_margin: Centre-of-pressure margin m [m] kept from each sole edge
            (default 1 mm of the 100 mm on each side).
        tightening: Extra tightening of every row inside the QP [N m or N], so that
            proxsuite's tolerance never puts the answer outside a true limit.
        max_iter: proxsuite's iteration limit.
        end_rows: Impose the foot rows at the end of the held step too (else
            the ``_end`` rows are copies of the rows at the estimate).
        one_row: Answer a solve whose minimiser has a single active row in
            closed form (:func:`_one_active_row`) instead of calling proxsuite
            (False: proxsuite solves whenever a limit is active).
        brake: Deceleration [rad/s^2] the joint rows count on to stop a joint
            before its limit, or None for no joint rows (their rows are then
            ``0 <= 1``). The default 30 rad/s^2 is a third of what the hip's
            torque limit gives the torso alone; 15 already kept the library's
            60 N recovery from the hip bend it needs (the ankle then left its
            range), 30 and 60 hold every push of tests/test_controllers.py.
        joint_margin: Distance [rad] the joint rows keep from each joint limit.
        relinearise: When the answer moved the torque more than
            :data:`RELINEARISE_MOVE` from ``u_prev``, linearise the end rows
            again at it and solve once more. The end rows are first order in
            ``u - u_prev``, and a recovery's first torque moves by 100 N m:
            from standing under the 62.5 N head push the library's first
            torque passes the rows linearised at ``u_prev``, and the plant's
            foot tilts 0.14 mm past the toe at the step's end. With the true
            state this lifts the largest head push the library controller
            holds (seed 0, the report's scan) from 62.0 to 66.5 N, 95 % of
            the bisection limit, and told the push one step late from 57.0 to
            64.5 N.
        end_sigmas: Standard deviations of the estimate's error that the end
            rows keep as a further margin when :meth:`solve` is given the
            estimate's covariance (0: none): a chance constraint on the rows'
            first-order error (:func:`_end_spread_kernel`). The rows pass
            through the measured force, so the margin is small while a torque
            is held (about 0.01 mm of centre of pressure) and grows where the
            answer moves the torque far from ``u_prev``. Without it the
            relinearised rows cost the default estimator runs: at 52 N at the
            head (seed 0, 0.72 s) the hip torque jumped by 170 N m, the rows at
            the estimate put the end centre of pressure exactly on the margin,
            and the estimate's error (2 mrad of hip, within its standard
            deviation) put the plant's 1.3 mm past it; the two standard
            deviations were 1.4 mm there (``f_z`` was 26 N). Head pushes of
            40-62 and -20 to -34 N, seeds 0-9: 134 of 150 runs held with the
            rows linearised once, 130 relinearised, 132 with both options;
            the three-link human's held runs 74, 78 and 79 of 84
            (``benchmarks/held_runs.py``, README).

    Attributes:
        fallbacks: Number of solves that fell back to the exact projection.
        solves: Number of solves.
        closed_forms: Solves answered by the one-active-row closed form.
        stale_warm_starts: Warm starts proxsuite accepted on a stale point (a
            loosened limit kept its multiplier), solved again from zero duals.
        failed_warm_starts: Warm starts proxsuite did not solve, solved again from cold.
    """

    def __init__(
        self,
        robot: Robot,
        *,
        cop_margin: float = 0.001,
        tightening: float = 1e-6,
        max_iter: int = 50,
        end_rows: bool = True,
        one_row: bool = True,
        brake: float | None = 30.0,
        joint_margin: float = 0.01,
        relinearise: bool = True,
        end_sigmas: float = 2.0,
    ) -> None:
        if not (math.isfinite(end_sigmas) and end_sigmas >= 0.0):
            raise ValueError(f"end_sigmas must be a non-negative number, not {end_sigmas}.")
        if not 0.0 <= cop_margin < 0.5 * min(robot.foot.toe, -robot.foot.heel):
            raise ValueError(f"cop_margin {cop_margin} m must lie in [0, a half of the sole).")
        if brake is not None and not (math.isfinite(brake) and brake > 0.0):
            raise ValueError(f"brake must be a positive deceleration or None, not {brake}.")
        if not (math.isfinite(joint_margin) and joint_margin >= 0.0):
            raise ValueError(f"joint_margin must be a non-negative angle, not {joint_margin}.")
        self.brake = None if brake is None else float(brake)
        self.joint_margin = float(joint_margin)
        self.robot = robot
        self.cop_margin = float(cop_margin)
        self.tightening = float(tightening)
        self.end_rows = bool(end_rows)
        self.one_row = bool(one_row)
        self.relinearise = bool(relinearise)
        self.end_sigmas = float(end_sigmas)
        nu = robot.nu
        self.names = limit_names(robot)
        self._n_rows = 6 + 2 * robot.nq
        self._foot = _foot_constants(robot.foot, self.cop_margin)
        self._stops = _stop_constants(robot, -1.0 if brake is None else brake, self.joint_margin)
        self._box = robot.u_max - self.tightening
        self._no_rows = (np.empty((0, nu)), np.empty(0))
        self._lin = _Linearisation(robot)
        self._named: dict[int, tuple[str, ...]] = {}  # active limits as bits -> their names
        self._no_force = np.zeros(2)
        self._slack = np.zeros(3)  # the end rows' further margin, :func:`_end_spread_kernel`
        self._jac_anchor = np.empty((2, robot.nx + nu + 2))
        self._ny = robot.nx + 2
        # The rows of the latest solve (read by _finish, copied by _proxsuite).
        self._A, self._b = np.empty((self._n_rows, nu)), np.empty(self._n_rows)
        self._qp = proxsuite.proxqp.dense.QP(nu, 0, nu + self._n_rows)
        self._qp.settings.eps_abs = 1e-9
        self._qp.settings.eps_rel = 0.0
        self._qp.settings.max_iter = max_iter
        self._qp.settings.verbose = False
        self._initialised = False
        self._H = np.eye(nu)
        self._C = np.vstack((np.eye(nu), np.zeros((self._n_rows, nu))))
        self._lower = np.concatenate((-robot.u_max, np.full(self._n_rows, -_INF)))
        self._upper = np.concatenate((robot.u_max, np.zeros(self._n_rows)))
        self._u_max = robot.u_max.copy()
        self._r_max = float(robot.lengths[robot.push_link])
        self.reset()
        self._warm_up()

    def _warm_up(self) -> None:
        """Solve with active limits once, then reset: the compiled code of those paths loads now.

        numba loads a compiled function (from its cache) at its first call:
        12 ms for the one-active-row closed form, first reached when a push
        first drives the ankle torque to the toe, in the middle of a recovery
        and of a 10 ms cycle. Standing upright, a torque past the toe row
        (one active row) and one past every row (proxsuite) reach them here.
        """
        robot, nu = self.robot, self.robot.nu
        upright, rest = np.zeros(robot.nx), np.zeros(nu)
        toe = np.zeros(nu)
        toe[0] = self._u_max[0]
        for u_des in (toe, 2.0 * self._u_max):
            self.solve(u_des, upright, 0.0, 0.0, rest)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the counters."""
        self._initialised = False
        self.fallbacks = 0
        self.solves = 0
        self.closed_forms = 0
        self.stale_warm_starts = 0
        self.failed_warm_starts = 0

    def solve(
        self,
        u_des: np.ndarray,
        x_hat: np.ndarray,
        p_hat: float,
        r_hat: float,
        u_prev: np.ndarray,
        f_measured: np.ndarray | None = None,
        covariance: np.ndarray | None = None,
    ) -> QpResult:
        """The torque nearest ``u_des`` inside every limit at the estimate.

        Args:
            u_des: (nu,) desired torque [N m], eq. (7).
            x_hat: (nx,) estimated state. p_hat, r_hat: estimated push [N], location [m]
                (clipped onto the pushed link).
            u_prev: (nu,) the torque applied over the last step [N m] (where f is
                linearised; any value gives the same exact affine force).
            f_measured: (2,) the ankle force measured with ``u_prev`` applied at
                this state [N], or None. When finite, the rows are shifted to pass
                through it (``f(u) = f_measured + df/du (u - u_prev)``): the force
                sensor (0.01 N noise) knows the load on the foot better than the
                state estimate does.
            covariance: (nx + 2, nx + 2) the covariance of the estimate ``(x,
                p, r)``, or None. With ``end_sigmas`` the end rows keep that
                many of its standard deviations (ignored when not finite).

        Returns:
            The command; never raises on non-finite input, never returns a torque
            outside the box or a non-finite one.
        """
        t0 = time.perf_counter()
        self.solves += 1
        robot = self.robot
        nu = robot.nu
        u_max = self._u_max
        prev = _finite(u_prev, nu)
        if prev is None:
            prev = np.zeros(nu)
        _clip(prev, u_max)
        des = _finite(u_des, nu)
        bad = des is None
        if des is None:
            des = prev.copy()
        lin = self._lin
        try:
            r_hat = min(max(float(r_hat), 0.0), self._r_max)
            # A copy of its own: contiguous and writable, the kernels' one type.
            x_hat = np.array(x_hat, dtype=float)
            p_hat = float(p_hat)
            lin.at(x_hat, prev, p_hat, r_hat, self.end_rows)
            measured = None if f_measured is None else _finite(f_measured, 2)
        except (ValueError, TypeError):
            return self._finish(self._nominal(des), "bad_input", True, None, None, t0)
        spread = None
        if self.end_sigmas > 0.0 and self.end_rows and covariance is not None:
            spread = _square(covariance, self._ny)
        u, status, fallback, rows = self._answer(des, bad, x_hat, measured, prev, spread, lin.jac0)
        if self.relinearise and rows and not fallback and not bad:
            moved = max(abs(a - c) for a, c in zip(u.tolist(), prev.tolist(), strict=True))
            if moved > RELINEARISE_MOVE:
                # The end rows again, linearised at this answer (the rows at the
                # estimate are exactly affine in u: the same rows).
                if measured is not None:
                    measured = measured + lin.du0 @ (u - prev)
                # The measured force is the one at u_prev: its slopes, which lin.at overwrites.
                self._jac_anchor[:] = lin.jac0
                try:
                    lin.at(x_hat, u, p_hat, r_hat, True)
                except ValueError:
                    pass  # an end state that is not finite: the first answer stands
                else:
                    u, status, fallback, rows = self._answer(
                        des, bad, x_hat, measured, u.copy(), spread, self._jac_anchor
                    )
        A, b = (self._A, self._b) if rows else (None, None)
        return self._finish(u, status, fallback, A, b, t0)

    def _answer(
        self,
        des: np.ndarray,
        bad: bool,
        x_hat: np.ndarray,
        measured: np.ndarray | None,
        prev: np.ndarray,
        spread: np.ndarray | None,
        anchor: np.ndarray,
    ) -> tuple[np.ndarray, str, bool, bool]:
        """The rows at the linearisation in ``_lin`` (about ``prev``) and the answer.

        ``spread``: (ny, ny) the estimate's covariance for the end rows' slack, or
        None; ``anchor``: (2, nx + nu + 2) the force's Jacobian at ``u_prev``, whose
        measured value the rows pass through (:func:`_end_spread_kernel`'s ``jac0``).

        Returns:
            ``(u, status, fallback, rows)``: the command (an array of its own),
            the status and fallback of :class:`QpResult`, and whether the rows
            could be built (False: ``u`` is :meth:`_nominal`'s).
        """
        lin = self._lin
        f1, du1 = (lin.f1, lin.du1) if self.end_rows else (lin.f0, lin.du0)
        A, b = self._A, self._b
        t = self.tightening
        slack = self._slack
        if spread is None:
            slack[:] = 0.0
        else:
            _end_spread_kernel(
                anchor, lin.jac_a0, lin.jac1, self.robot.T, measured is not None,
                self._foot, spread, self.end_sigmas, slack,
            )  # fmt: skip
        where = _anchored_rows_kernel(
            lin.f0, lin.du0, f1, du1, self._no_force if measured is None else measured,
            measured is not None, prev, self._foot, x_hat, lin.a0, lin.minv0, self._stops,
            A, b, des, self._u_max, t, slack,
        )  # fmt: skip
        if where == _BAD_ROWS:
            return self._nominal(des), "bad_input", True, False
        if where == _INSIDE:
            # Already inside every limit: u_des is the minimiser.
            return des, "bad_input" if bad else "solved", bad, True
        u, status = self._proxsuite(des, A, b)
        if bad:
            status = "bad_input"
        if status == "solved":
            return u, status, False, True
        h, box = b - t, self._box
        projected = _project(des, A, h, box)
        if projected is None:
            projected = _project(des, A[:6], h[:6], box)
            status = "joint_infeasible"
        if projected is None:
            projected = _project(des, A[:3], h[:3], box)
            status = "end_infeasible" if projected is not None else "infeasible"
        if projected is None:
            projected = _least_violation(des, A[:3], h[:3], box)
        return projected, status, True, True

    def _proxsuite(self, u_des: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, str]:
        """The QP's answer and status, for a ``u_des`` that breaks some limit.

        The closed form when one row is active (``one_row``), else proxsuite's
        answer; ``"violated"`` if that breaks a true row.

        Args:
            u_des: (nu,) desired torque [N m]. A (6 + 2 nq, nu), b (6 + 2 nq,): the
                foot and joint rows ``A u <= b``, before the tightening.
        """
        nu = self.robot.nu
        t = self.tightening
        if self.one_row:
            u = np.empty(nu)
            if _one_active_row(u_des, A, b, self._box, t, u):
                self.closed_forms += 1
                return u, "solved"
        self._C[nu:] = A
        self._upper[:nu] = self._box
        self._upper[nu:] = b - t
        self._lower[:nu] = -self._box
        g = -u_des
        qp = self._qp
        complementary = False  # proxsuite's current answer is known to be complementary
        if self._initialised:
            qp.settings.initial_guess = (
                proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
            qp.update(g=g, C=self._C, l=self._lower, u=self._upper)
            qp.solve()
            if qp.results.info.status == _SOLVED:
                complementary = self._complementary()
                if not complementary:
                    # A limit that loosened keeps its old multiplier and proxsuite stops
                    # at once on the stale point: start again from it with zero duals.
                    self.stale_warm_starts += 1
                    qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
                    qp.solve(qp.results.x.copy(), None, np.zeros(self._upper.size))
            else:
                # Warm-started, proxsuite has called a feasible QP primal infeasible
                # (tests/test_torque_qp.py's moving target): solve it again from cold.
                self.failed_warm_starts += 1
                self._initialised = False
        if not self._initialised:
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.init(self._H, g, None, None, self._C, self._lower, self._upper)
            self._initialised = True
            qp.solve()
        u = qp.results.x.copy()
        info = qp.results.info.status
        if info != _SOLVED:
            self._initialised = False
            return u, _STATUS.get(info, "max_iter")
        fault = _fault(u, self._u_max, A, b)
        if fault == _NON_FINITE:
            self._initialised = False
            return u, "non_finite"
        if fault == _VIOLATED:
            return u, "violated"
        if not (complementary or self._complementary()):
            return u, "max_iter"
        return u, "solved"

    def _complementary(self) -> bool:
        """True if every row with a multiplier is tight (the KKT point is not stale).

        Checks proxsuite's answer against the bounds ``_lower``, ``_upper`` it was given.
        """
        res = self._qp.results
        return _complementary(self._C @ res.x, res.z, self._lower, self._upper)

    def _nominal(self, u_des: np.ndarray) -> np.ndarray:
        """A command for an estimate the foot rows cannot be built at.

        The box, with the ankle torque inside what the sole carries standing still.
        """
        foot = self.robot.foot
        weight = self.robot.total_mass * self.robot.g
        u = np.clip(u_des, -self._u_max, self._u_max)
        lo = (foot.heel + self.cop_margin) * weight * 0.5
        hi = (foot.toe - self.cop_margin) * weight * 0.5
        u[0] = min(max(u[0], lo), hi)
        return u

    def _finish(
        self,
        u: np.ndarray,
        status: str,
        fallback: bool,
        A: np.ndarray | None,
        b: np.ndarray | None,
        t0: float,
    ) -> QpResult:
        """The result for the command ``u``: made finite, clipped, limits named.

        ``u`` (nu,) is an array of the QP's own, clipped in place and returned.
        """
        tol = 10.0 * self.tightening + 1e-9
        if A is None or b is None:
            A, b = self._no_rows
        active = _settle(u, self._u_max, A, b, tol)
        named = self._named.get(active)
        if named is None:
            named = tuple([name for i, name in enumerate(self.names) if active >> i & 1])
            self._named[active] = named
        if fallback:
            self.fallbacks += 1
            log.debug("torque QP fell back (%s)", status)
        return QpResult(u, status, fallback, named, time.perf_counter() - t0)


@functools.cache
def _subsets(n: int, k: int) -> np.ndarray:
    """Every k-subset of ``range(n)`` in :func:`itertools.combinations` order, (C(n, k), k)."""
    return np.array(list(itertools.combinations(range(n), k)), dtype=np.intp).reshape(-1, k)


def _project(
    u_des: np.ndarray, A: np.ndarray, b: np.ndarray, u_max: np.ndarray
) -> np.ndarray | None:
    """Exact Euclidean projection of u_des (nu,) onto ``{|u| <= u_max, A u <= b}``.

    The projection lies on the affine set of some linearly independent subset of
    at most nu active rows: try each (all subsets of one size in one batch of
    small solves), keep the feasible candidate nearest u_des (the first in
    :func:`itertools.combinations` order on a tie).

    Returns:
        The projection, or None if no point meets every row.
    """
    nu = u_des.size
    G = np.vstack((np.eye(nu), -np.eye(nu), A))
    h = np.concatenate((u_max, u_max, b))
    scale = 1e-9 * (1.0 + np.abs(h))
    candidates = [u_des[None, :]]
    for k in range(1, nu + 1):
        rows = _subsets(G.shape[0], k)
        Gs, hs = G[rows], h[rows]
        gram = Gs @ Gs.transpose(0, 2, 1)
        keep = ~(np.linalg.cond(gram) > 1e12)
        if keep.any():
            Gs = Gs[keep]
            lam = np.linalg.solve(gram[keep], (Gs @ u_des - hs[keep])[..., None])
            candidates.append(u_des - (Gs.transpose(0, 2, 1) @ lam)[..., 0])
    cand = np.concatenate(candidates)
    # A nearly singular subset's candidate may overflow: not finite, so not feasible.
    finite = np.all(np.isfinite(cand), axis=1)
    cand = cand[finite]
    feasible = np.all(cand @ G.T <= h + scale, axis=1)
    if feasible.any():
        dist = np.where(feasible, np.sum((cand - u_des) ** 2, axis=1), np.inf)
        return np.clip(cand[int(np.argmin(dist))], -u_max, u_max)
    return None


def _least_violation(
    u_des: np.ndarray, A: np.ndarray, b: np.ndarray, u_max: np.ndarray
) -> np.ndarray:
    """A box-feasible torque that violates the foot rows least (worst row), by vertices.

    Minimises ``max_i (A u - b)_i`` over the box as a small LP solved by trying
    every vertex of the arrangement (the optimum of an LP in nu + 1 variables sits
    where nu + 1 of its constraints are tight), all vertices in one batch.
    """
    nu = u_des.size
    # Variables (u, s): minimise s s.t. A u - s <= b, |u| <= u_max.
    G = np.vstack(
        (
            np.hstack((A, -np.ones((A.shape[0], 1)))),
            np.hstack((np.eye(nu), np.zeros((nu, 1)))),
            np.hstack((-np.eye(nu), np.zeros((nu, 1)))),
        )
    )
    h = np.concatenate((b, u_max, u_max))
    start = np.clip(u_des, -u_max, u_max)
    best, best_s = start, float(np.max(A @ start - b))
    rows = _subsets(G.shape[0], nu + 1)
    with np.errstate(divide="ignore", invalid="ignore"):  # singular subsets are expected
        det = np.linalg.det(G[rows])
    rows = rows[np.abs(det) >= 1e-12]  # a NaN determinant drops its subset too
    if rows.shape[0]:
        v = np.linalg.solve(G[rows], h[rows][..., None])[..., 0]
        better = np.all(v @ G.T <= h + 1e-9, axis=1) & (v[:, -1] < best_s)
        if better.any():
            i = np.flatnonzero(better)
            best = v[i[int(np.argmin(v[i, -1]))], :nu]
    return np.clip(best, -u_max, u_max)


# The numba kernels of the module docstring's cost, generic in the number of
# joints. The rows, checks and closed form do the arithmetic of the plain-float
# Python they replaced, in the same order.

_BAD_ROWS, _INSIDE, _OUTSIDE = 0, 1, 2
"""What :func:`_rows_kernel` found."""
_SOUND, _NON_FINITE, _VIOLATED = 0, 1, 2
"""What :func:`_fault` found."""


@numba.njit(cache=True)
def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Dot product of two (n,) arrays, summed from the first entry on."""
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * b[i]
    return acc


@numba.njit(cache=True)
def _start_kernel(
    x: np.ndarray,
    u_prev: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    w: np.ndarray,
    a: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    segments: np.ndarray,
    p: float,
    r: float,
    weight: float,
    T: float,
    chain: np.ndarray,
    k: int,
    r_limit: float,
    jac_a: np.ndarray,
    jac: np.ndarray,
    a0: np.ndarray,
    minv0: np.ndarray,
    f: np.ndarray,
    du: np.ndarray,
    x1: np.ndarray,
    end: bool,
) -> bool:
    """The force at the estimate x (nx,), then (``end``) the torque terms at the step's end.

    From ABA's accelerations ``a`` (nv,) and derivatives at x (Pinocchio's,
    overwritten by its next call: copied into ``a0`` and ``minv0`` (nv, nu)),
    the ankle force ``f`` (2,) [N] and its slope ``du`` (2, nu), the columns in
    u of :func:`rt_balance.robot._com_force_kernel`'s Jacobian (into the
    scratch ``jac_a`` (nv, width), ``jac`` (2, width)); with ``end``, the
    Taylor step's ``x1`` (from ``jac_a``) and at x1 the ``q``, ``v``,
    ``tau`` (nq,), ``w`` (nq, nq + 2) of
    :func:`rt_balance.robot._torque_terms_kernel`.

    Returns:
        False if x1 is not finite (its entries' sum), else True.
    """
    n, nu = minv0.shape
    _com_force_kernel(q, v, a, segments, a_q, a_v, minv, w, p, weight, jac_a, f, jac)
    for i in range(n):
        a0[i] = a[i]
        for j in range(nu):
            minv0[i, j] = minv[i, j]
    for row in range(2):
        for c in range(nu):
            du[row, c] = jac[row, 2 * n + c]
    if not end:
        return True
    _taylor_state_kernel(x, a0, jac_a, T, x1)
    total = 0.0
    for i in range(x1.shape[0]):
        total += x1[i]
    if not math.isfinite(total):
        return False
    _torque_terms_kernel(x1, u_prev, p, r, chain, k, r_limit, q, v, tau, w)
    return True


@numba.njit(cache=True)
def _end_kernel(
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    w: np.ndarray,
    segments: np.ndarray,
    p: float,
    weight: float,
    minv0: np.ndarray,
    T: float,
    jac_a: np.ndarray,
    jac: np.ndarray,
    f: np.ndarray,
    du: np.ndarray,
) -> None:
    """The ankle force ``f`` (2,) [N] at the step's end x1 and its total derivative ``du`` in u.

    ``du = df/dq dq1/du + df/dv dv1/du + df/du`` (2, nu) at x1, from
    :func:`rt_balance.robot._com_force_kernel` there (ABA's ``a``, ``a_q``,
    ``a_v``, ``minv`` at x1 and the push's ``w``; scratch ``jac_a``, ``jac``)
    and the slopes ``dv1/du = T M^-1``, ``dq1/du = T^2/2 M^-1`` of the
    step with the accelerations held, from ``minv0`` (nv, nu) at the start.
    """
    n, nu = minv0.shape
    _com_force_kernel(q, v, a, segments, a_q, a_v, minv, w, p, weight, jac_a, f, jac)
    for row in range(2):
        for c in range(nu):
            acc = jac[row, 2 * n + c]
            for m in range(n):
                acc += jac[row, m] * (0.5 * T * T * minv0[m, c]) + jac[row, n + m] * (
                    T * minv0[m, c]
                )
            du[row, c] = acc


@numba.njit(cache=True)
def _end_spread_kernel(
    jac0: np.ndarray,
    jac_a0: np.ndarray,
    jac1: np.ndarray,
    T: float,
    anchored: bool,
    foot: np.ndarray,
    P: np.ndarray,
    sigmas: float,
    slack: np.ndarray,
) -> None:
    """``slack`` (3,) [N m, N m, N]: ``sigmas`` standard deviations of each end foot row.

    Zero when ``P`` or the spread is not finite (a broken covariance adds no margin).

    The end rows' value at a torque, as a function of the estimate ``y = (q, v,
    p, r)`` (ny,) with covariance ``P`` (ny, ny), has the slope ``w_i S`` with
    ``w_i`` the row's weights on ``(f_x, f_z)`` (toe ``(-h, -(toe - m))``, heel
    ``(h, heel + m)``, lift ``(0, -1)``, from ``foot`` of :func:`_foot_constants`)
    and ``S = df(x1)/dy`` (2, ny) the end force's slope, chained through the
    Taylor step to first order (``dq1 = dq + T dv + T^2/2 da``, ``dv1 = dv + T
    da``, ``da`` from ``jac_a0`` at the torque the rows are linearised at)
    from ``jac1`` at x1. With ``anchored`` the rows pass through the force
    measured with ``u_prev`` applied, whose own error no longer enters, and
    ``S`` loses its slope ``jac0`` (2, width) at ``u_prev``; what stays
    includes ``d(df/du)/dy (u - u_prev)``, the state's error carried by a
    large move of the torque. ``slack_i = sigmas sqrt(w_i S P S' w_i')``.
    """
    n = jac_a0.shape[0]
    ny = P.shape[0]
    S = np.zeros((2, ny))
    for c in range(ny):
        col = c if c < 2 * n else n + c  # p, r sit after the torques in the Jacobians
        for row in range(2):
            acc = jac1[row, col] if c >= 2 * n else 0.0
            for m in range(n):
                da = jac_a0[m, col]
                dq1 = 0.5 * T * T * da
                dv1 = T * da
                if c == m:
                    dq1 += 1.0
                elif c == n + m:
                    dq1 += T
                    dv1 += 1.0
                acc += jac1[row, m] * dq1 + jac1[row, n + m] * dv1
            if anchored:
                acc -= jac0[row, col]
            S[row, c] = acc
    h, toe, heel = foot[0], foot[1], foot[2]
    weights = ((-h, -toe), (h, heel), (0.0, -1.0))
    total = 0.0
    for i in range(3):
        wx, wz = weights[i]
        var = 0.0
        for a in range(ny):
            ga = wx * S[0, a] + wz * S[1, a]
            for b in range(ny):
                var += ga * P[a, b] * (wx * S[0, b] + wz * S[1, b])
        total += var
        slack[i] = sigmas * math.sqrt(var) if var > 0.0 else 0.0
    if not math.isfinite(total + slack[0] + slack[1] + slack[2]):
        slack[:] = 0.0


@numba.njit(cache=True)
def _foot_kernel(
    f: np.ndarray,
    du: np.ndarray,
    u_prev: np.ndarray,
    foot: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
) -> None:
    """Rows ``A u <= b`` (3, nu), (3,) of the foot for the affine force ``f + du (u - u_prev)``.

    ``f`` (2,) [N], ``du`` (2, nu) [N / N m], ``u_prev`` (nu,) [N m], ``foot``
    of :func:`_foot_constants`. With ``f(u) = c + du u`` and the moment about the
    sole ``tau_a - h f_x(u)``: toe, heel, lift (see :func:`foot_rows`).
    """
    h, toe, heel, f_z_min = foot[0], foot[1], foot[2], foot[3]
    cx = f[0] - _dot(du[0], u_prev)
    cz = f[1] - _dot(du[1], u_prev)
    for j in range(u_prev.shape[0]):
        moment = -h * du[0, j]
        if j == 0:
            moment += 1.0
        A[0, j] = moment - toe * du[1, j]
        A[1, j] = heel * du[1, j] - moment
        A[2, j] = -du[1, j]
    moment_c = -h * cx
    b[0] = toe * cz - moment_c
    b[1] = moment_c - heel * cz
    b[2] = cz - f_z_min


@numba.njit(cache=True)
def _joint_kernel(
    x: np.ndarray,
    u_prev: np.ndarray,
    a: np.ndarray,
    minv: np.ndarray,
    stops: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
) -> None:
    """The joint rows (2 nq, nu), (2 nq,) of :func:`joint_rows`: lower, then upper, per joint.

    ``stops`` of :func:`_stop_constants`.
    """
    n = a.shape[0]
    brake, margin, T = stops[2 * n], stops[2 * n + 1], stops[2 * n + 2]
    bt = brake * T
    for j in range(n):
        offset = a[j] - _dot(minv[j], u_prev)  # a_j(u) = offset + minv_j u
        room_low = x[j] - stops[j] - margin
        room_high = stops[n + j] - margin - x[j]
        v_low = bt - math.sqrt(bt * bt + 2.0 * brake * room_low) if room_low > 0.0 else 0.0
        v_high = math.sqrt(bt * bt + 2.0 * brake * room_high) - bt if room_high > 0.0 else 0.0
        for c in range(minv.shape[1]):
            A[2 * j, c] = -minv[j, c]
            A[2 * j + 1, c] = minv[j, c]
        b[2 * j] = offset - (v_low - x[n + j]) / T
        b[2 * j + 1] = (v_high - x[n + j]) / T - offset


@numba.njit(cache=True)
def _rows_kernel(
    f0: np.ndarray,
    du0: np.ndarray,
    f1: np.ndarray,
    du1: np.ndarray,
    u_prev: np.ndarray,
    foot: np.ndarray,
    x: np.ndarray,
    a: np.ndarray,
    minv: np.ndarray,
    stops: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_des: np.ndarray,
    u_max: np.ndarray,
    t: float,
    slack: np.ndarray,
) -> int:
    """Every row of the QP but the box, ``A`` (6 + 2 nq, nu), ``b`` (6 + 2 nq,), in name order.

    The foot rows of the force ``(f0, du0)`` at the estimate and ``(f1, du1)`` at
    the step's end (those tightened by ``slack`` (3,)), then the joint rows
    (:func:`_joint_kernel`), or ``0 <= 1`` for each when the brake in ``stops``
    is not positive (no joint rows).

    Returns:
        ``_BAD_ROWS`` if a row is not finite, ``_INSIDE`` if ``u_des`` (nu,) meets
        the box ``u_max`` (nu,) and every row, each tightened by t, else ``_OUTSIDE``.
    """
    _foot_kernel(f0, du0, u_prev, foot, A[:3], b[:3])
    _foot_kernel(f1, du1, u_prev, foot, A[3:6], b[3:6])
    for i in range(3):
        b[3 + i] -= slack[i]
    if stops[a.shape[0] * 2] > 0.0:
        _joint_kernel(x, u_prev, a, minv, stops, A[6:], b[6:])
    else:
        A[6:] = 0.0
        b[6:] = 1.0
    if not _finite_rows(A, b):
        return _BAD_ROWS
    return _INSIDE if _inside(A, b, u_des, u_max, t) else _OUTSIDE


@numba.njit(cache=True)
def _anchored_rows_kernel(
    f0: np.ndarray,
    du0: np.ndarray,
    f1: np.ndarray,
    du1: np.ndarray,
    measured: np.ndarray,
    anchored: bool,
    u_prev: np.ndarray,
    foot: np.ndarray,
    x: np.ndarray,
    a: np.ndarray,
    minv: np.ndarray,
    stops: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_des: np.ndarray,
    u_max: np.ndarray,
    t: float,
    slack: np.ndarray,
) -> int:
    """:func:`_rows_kernel`, with ``anchored`` the forces moved through the measured one.

    The force at the estimate becomes ``measured`` (2,) [N] and the one at the
    step's end ``f1 + (measured - f0)`` (the model's error at the start carried over).
    """
    if not anchored:
        return _rows_kernel(
            f0, du0, f1, du1, u_prev, foot, x, a, minv, stops, A, b, u_des, u_max, t, slack
        )
    g1 = np.empty(2)
    for i in range(2):
        g1[i] = f1[i] + (measured[i] - f0[i])
    return _rows_kernel(
        measured, du0, g1, du1, u_prev, foot, x, a, minv, stops, A, b, u_des, u_max, t, slack
    )


@numba.njit(cache=True)
def _finite_rows(A: np.ndarray, b: np.ndarray) -> bool:
    """True if the sum of every entry of A (row sums first) and b is finite."""
    total = 0.0
    for i in range(A.shape[0]):
        row = 0.0
        for j in range(A.shape[1]):
            row += A[i, j]
        total += row
    bound = 0.0
    for i in range(b.shape[0]):
        bound += b[i]
    return math.isfinite(total + bound)


@numba.njit(cache=True)
def _inside(A: np.ndarray, b: np.ndarray, u: np.ndarray, u_max: np.ndarray, t: float) -> bool:
    """True if u (nu,) meets the box and every row ``A u <= b``, each tightened by t."""
    for i in range(u.shape[0]):
        if not abs(u[i]) <= u_max[i] - t:
            return False
    meets = True
    for i in range(A.shape[0]):
        meets = meets and _dot(A[i], u) <= b[i] - t
    return meets


@numba.njit(cache=True)
def _one_active_row(
    u_des: np.ndarray, A: np.ndarray, b: np.ndarray, box: np.ndarray, t: float, u: np.ndarray
) -> bool:
    """The minimiser ``u`` (nu,) of ``||u - u_des||^2`` when a single row is active.

    Over the box ``|u| <= box`` (as unit rows, maxima then minima) and the rows
    ``A u <= b - t``: for a row ``g u <= h_i`` that u_des breaks, the projection
    of u_des onto its boundary meets the KKT conditions (multiplier
    ``(g u_des - h_i) / |g|^2 > 0``, the only one) if it meets every other row,
    and is then the unique minimiser of the strictly convex QP; a fraction of
    proxsuite's 10 to 12 warm iterations here.

    Returns:
        True with the minimiser in ``u``, or False if no single row's projection
        meets the others (two or more rows active: proxsuite's case).
    """
    nu = u_des.shape[0]
    n = 2 * nu + A.shape[0]
    G, h = np.zeros((n, nu)), np.empty(n)
    for i in range(nu):
        G[i, i], G[nu + i, i] = 1.0, -1.0
        h[i], h[nu + i] = box[i], box[i]
    G[2 * nu :] = A
    for i in range(A.shape[0]):
        h[2 * nu + i] = b[i] - t
    for i in range(n):
        excess = _dot(G[i], u_des) - h[i]
        if not excess > 0.0:
            continue
        norm = _dot(G[i], G[i])
        if not norm > 0.0:
            continue
        step = excess / norm
        for j in range(nu):
            u[j] = u_des[j] - step * G[i, j]
        meets = True
        for k in range(n):
            if k != i and not _dot(G[k], u) <= h[k]:
                meets = False
                break
        if meets:
            return True
    return False


@numba.njit(cache=True)
def _fault(u: np.ndarray, u_max: np.ndarray, A: np.ndarray, b: np.ndarray) -> int:
    """What is wrong with proxsuite's answer u (nu,) against the box and the rows ``A u <= b``.

    Returns:
        ``_NON_FINITE`` if an entry is not finite, ``_VIOLATED`` if it leaves the
        box ``|u| <= u_max`` or breaks a row (untightened), else ``_SOUND``.
    """
    for i in range(u.shape[0]):
        if not math.isfinite(u[i]):
            return _NON_FINITE
    for i in range(u.shape[0]):
        if abs(u[i]) > u_max[i]:
            return _VIOLATED
    for i in range(A.shape[0]):
        if _dot(A[i], u) > b[i]:
            return _VIOLATED
    return _SOUND


@numba.njit(cache=True)
def _complementary(cx: np.ndarray, z: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """True if every row of ``lower <= C x <= upper`` with a multiplier in z is tight.

    ``cx`` (m,) the rows at proxsuite's answer, z (m,) its multipliers: a
    multiplier above ``1e-7 (1 + max |z|)`` needs its bound within 1e-5.
    """
    biggest = 0.0
    for i in range(z.shape[0]):
        biggest = max(biggest, abs(z[i]))
    ztol = 1e-7 * (1.0 + biggest)
    for i in range(z.shape[0]):
        if not (z[i] <= ztol or upper[i] - cx[i] <= 1e-5):
            return False
        if not (z[i] >= -ztol or cx[i] - lower[i] <= 1e-5):
            return False
    return True


@numba.njit(cache=True)
def _clip(u: np.ndarray, u_max: np.ndarray) -> None:
    """Clip the finite u (nu,) into the box ``|u| <= u_max`` in place."""
    for i in range(u.shape[0]):
        u[i] = min(max(u[i], -u_max[i]), u_max[i])


@numba.njit(cache=True)
def _settle(u: np.ndarray, u_max: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float) -> int:
    """Make u (nu,) finite (0 for a non-finite entry) and clip it into the box, in place.

    Returns:
        The limits u then sits on within ``tol`` as bits, bit i for limit i in
        :func:`limit_names` order: box maxima, box minima, the m rows ``A u <= b``.
    """
    nu = u.shape[0]
    for i in range(nu):
        u[i] = min(max(u[i], -u_max[i]), u_max[i]) if math.isfinite(u[i]) else 0.0
    active = 0
    for i in range(nu):
        if u[i] >= u_max[i] - tol:
            active |= 1 << i
        if u[i] <= -u_max[i] + tol:
            active |= 1 << (nu + i)
    for i in range(A.shape[0]):
        if b[i] - _dot(A[i], u) <= tol:
            active |= 1 << (2 * nu + i)
    return active
