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
too, on ``x(k+1|k) = f(x_hat, u)`` of eq. (2), with the ankle force there
linearised in ``u`` about ``u_prev`` (``_end`` rows). The QP is proxsuite's
dense solver, warm-started from the previous step; the box sits in the ``C``
rows (proxsuite's box mode breaks warm starts). proxsuite's warm start has one
more trap: when a limit loosens, the previous point and its multipliers pass
its stopping test at iteration 0 although the limit is no longer tight, so
every warm answer is checked for complementarity and, if stale, solved again
from the previous point with zero duals. Most solves need no proxsuite at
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

Cost (the step's budget is 0.5 ms p99): the three robot calls that linearise
the ankle force at the estimate and at the end of the step take most of a
solve; the rows, checks and bookkeeping around proxsuite use plain floats,
which for a handful of torques are several times faster than small arrays.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import operator
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
import proxsuite

from rt_balance.robot import Foot, Robot
from rt_balance.trajopt.problem import F_Z_MIN

__all__ = ["QpResult", "TorqueQP", "foot_rows", "foot_rows_end", "joint_rows", "limit_names"]

log = logging.getLogger(__name__)

_INF = 1e20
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
    prev = _floats(u_prev)
    lin = _linearise(robot, np.asarray(x, dtype=float), prev, float(p), float(r))
    return _row_arrays(robot.foot, lin.f, lin.du, prev, cop_margin, f_offset)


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
    prev = _floats(u_prev)
    x = np.asarray(x, dtype=float)
    lin = _linearise(robot, x, prev, float(p), float(r))
    f, du = _end_of_step(robot, x, prev, float(p), float(r), lin)
    return _row_arrays(robot.foot, f, du, prev, cop_margin, f_offset)


def _row_arrays(
    foot: Foot,
    f: list[float],
    du: list[list[float]],
    u_prev: list[float],
    cop_margin: float,
    f_offset: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_rows` as arrays A (3, nu) and b (3,), the force shifted by ``f_offset`` (2,) [N]."""
    if f_offset is not None:
        f = [v + o for v, o in zip(f, _floats(f_offset), strict=True)]
    A, b = _rows(foot, f, du, u_prev, cop_margin)
    return np.array(A), np.array(b)


class _Linearisation(NamedTuple):
    """The ankle force and the accelerations at a state, affine in u, as plain floats.

    Attributes:
        f: (2,) ankle force (f_x, f_z) [N] at the state with ``u_prev`` applied.
        du: (2, nu) its slope df/du [N per N m], ``m J_com M^-1`` (rows x, z).
        a: (nv,) joint accelerations [rad/s^2] with ``u_prev`` applied.
        minv: (nv, nu) their slope ``M^-1``.
        minv_array: The same ``M^-1`` as an array.
    """

    f: list[float]
    du: list[list[float]]
    a: list[float]
    minv: list[list[float]]
    minv_array: np.ndarray


def _linearise(
    robot: Robot, x: np.ndarray, u_prev: list[float], p: float, r: float
) -> _Linearisation:
    """The ankle force and the accelerations at ``(x, u_prev, p, r)``, affine in u.

    What :meth:`Robot.ankle_force_derivatives` gives for ``f``, ``du``, ``a``
    and ``minv``, from the same Pinocchio calls (ABA derivatives, then the
    centroidal dynamics derivatives at those accelerations) without the
    Jacobians in x, p and r that the rows do not use.

    Args:
        robot: The model. x: (nx,) state. u_prev: (nu,) torque [N m].
        p, r: Push [N] and its location on the pushed link [m].

    Raises:
        ValueError: A shape, a non-finite value or a push off the link.
    """
    nq, nx = robot.nq, robot.nx
    if x.shape != (nx,) or len(u_prev) != robot.nu:
        raise ValueError(f"state must have shape ({nx},) and control ({robot.nu},).")
    state = x.tolist()
    if not math.isfinite(sum(state)):
        raise ValueError("state is not finite.")
    robot.check_push(p, r)
    model, data = robot.model, robot.data
    q, v = x[:nq], x[nq:]
    tau, _ = _push_terms(robot, state, p, r, u_prev, slope=False)
    minv = pin.computeABADerivatives(model, data, q, v, tau)[2].copy()
    a = data.ddq.copy()
    h_a = pin.computeCentroidalDynamicsDerivatives(model, data, q, v, a)[3]
    du = h_a[:3:2].dot(minv).tolist()
    return _Linearisation(_force(robot, p), du, a.tolist(), minv.tolist(), minv)


def _end_of_step(
    robot: Robot, x: np.ndarray, u_prev: list[float], p: float, r: float, lin: _Linearisation
) -> tuple[list[float], list[list[float]]]:
    """The ankle force (2,) [N] at ``x1 = f(x, u_prev)`` and its total derivative (2, nu) in u.

    What :meth:`Robot.ankle_force_derivatives` at x1 chained with
    :meth:`Robot.step_derivatives` at x give for :func:`foot_rows_end`:
    ``df/dq dq1/du + df/dv dv1/du + df/du`` with ``dv1/du = T M^-1`` and
    ``dq1/du = T^2 M^-1`` of the semi-implicit Euler step, the accelerations
    ``a`` and ``M^-1`` at x taken from ``lin`` (:func:`_linearise` at the
    same point).

    Raises:
        ValueError: The state at the end of the step is not finite.
    """
    nq, T = robot.nq, robot.T
    state = x.tolist()
    v1 = [vi + T * ai for vi, ai in zip(state[nq:], lin.a, strict=True)]
    q1 = [qi + T * vi for qi, vi in zip(state[:nq], v1, strict=True)]
    if not math.isfinite(sum(v1) + sum(q1)):
        raise ValueError("the state at the end of the step is not finite.")
    model, data = robot.model, robot.data
    tau, w = _push_terms(robot, q1, p, r, u_prev, slope=True)
    x1 = np.array(q1 + v1)
    q, v = x1[:nq], x1[nq:]
    minv = lin.minv_array
    dx = np.concatenate((T * minv, minv)) * T  # dx1/du: (T^2 M^-1, T M^-1)
    a_q, a_v, minv1 = pin.computeABADerivatives(model, data, q, v, tau)
    # da1/du = [da1/dq | da1/dv] dx1/du + M1^-1, the push's d tau/dq in da1/dq.
    da = np.concatenate((a_q + minv1.dot(w), a_v), axis=1).dot(dx) + minv1
    a = data.ddq.copy()
    _, h_q, h_v, h_a = pin.computeCentroidalDynamicsDerivatives(model, data, q, v, a)
    # df1/du = [df1/dq | df1/dv] dx1/du + df1/da da1/du (rows x and z).
    du = np.concatenate((h_q, h_v, h_a), axis=1)[:3:2].dot(np.concatenate((dx, da)))
    return _force(robot, p), du.tolist()


def _force(robot: Robot, p: float) -> list[float]:
    """The ankle force (f_x, f_z) [N] from the momentum rate Pinocchio last computed.

    ``f = hdot_lin - (p, 0) + (0, m g)`` as :meth:`Robot.ankle_force_derivatives`.
    """
    hdot = robot.data.dhg.linear.tolist()
    return [hdot[0] - p, hdot[2] + robot.total_mass * robot.g]


def _push_terms(
    robot: Robot, q: list[float], p: float, r: float, u: list[float], slope: bool
) -> tuple[np.ndarray, np.ndarray | None]:
    """The joint torques ``u + J_c^T F`` (nq,) [N m] with the push, and ``d(J_c^T F)/dq``.

    The conventions of :meth:`Robot._push_terms` (``F = (p, 0)`` horizontal in
    the world at ``r`` along the pushed link ``k``): with the joints ``o_i``
    and the push point ``c`` relative to the ankle, for joints ``i, j <= k``::

        tau_i = p (o_iz - c_z)          d tau_i/dq_j = p (o_max(i,j),x - c_x)

    Args:
        robot: The model. q: (nq,) angles [rad] (more entries are ignored).
        p, r: Push [N] and its location [m].
        u: (nu,) torques [N m] the push torque is added to.
        slope: Also return ``d tau/dq`` (nq, nq) [N m / rad] (else None).
    """
    k, n = robot.push_link, robot.nq
    lengths = robot.lengths.tolist()
    reach, heights = [0.0], [0.0]
    phi = 0.0
    for j in range(k + 1):
        phi += q[j]
        arm = lengths[j] if j < k else r
        reach.append(reach[-1] - arm * math.sin(phi))
        heights.append(heights[-1] + arm * math.cos(phi))
    top = heights[-1]
    tau = list(u)
    for i in range(k + 1):
        tau[i] += p * (heights[i] - top)
    if not slope:
        return np.array(tau), None
    tip = reach[-1]
    column = [p * (reach[j] - tip) for j in range(k + 1)]  # d tau_i/dq_j for j >= i
    rest = [0.0] * (n - k - 1)
    dtau = [[column[i]] * (i + 1) + column[i + 1 :] + rest for i in range(k + 1)]
    dtau += [[0.0] * n for _ in rest]
    return np.array(tau), np.array(dtau)


def _floats(v: np.ndarray) -> list[float]:
    """A (n,) array as n plain floats."""
    return np.asarray(v, dtype=float).tolist()


def _finite(v: object, n: int) -> list[float] | None:
    """``v`` as n plain floats, or None if it has another shape or a non-finite value."""
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        return None
    values = a.tolist()
    return values if math.isfinite(sum(values)) else None


def _dot(a: list[float], b: list[float]) -> float:
    """Dot product of two short lists of floats (of the same length)."""
    return sum(map(operator.mul, a, b))


def _rows(
    foot: Foot, f: list[float], du: list[list[float]], u_prev: list[float], cop_margin: float
) -> tuple[list[list[float]], list[float]]:
    """Rows A u <= b of the foot for the affine force ``f + du (u - u_prev)``.

    ``f`` (2,) [N], ``du`` (2, nu) [N / N m], ``u_prev`` (nu,) [N m], all plain
    floats (for a handful of torques several times faster than small arrays).
    Returns A as 3 lists of nu floats and b as 3 floats.
    """
    h = foot.ankle_height
    toe, heel = foot.toe - cop_margin, foot.heel + cop_margin
    dfx, dfz = du
    # f(u) = c + du u with c = f - du u_prev; moment(u) = tau_a - h f_x(u).
    cx = f[0] - _dot(dfx, u_prev)
    cz = f[1] - _dot(dfz, u_prev)
    moment_a = [-h * d for d in dfx]
    moment_a[0] += 1.0
    moment_c = -h * cx
    A = [
        [m - toe * d for m, d in zip(moment_a, dfz, strict=True)],
        [heel * d - m for m, d in zip(moment_a, dfz, strict=True)],
        [-d for d in dfz],
    ]
    b = [toe * cz - moment_c, moment_c - heel * cz, cz - F_Z_MIN]
    return A, b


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
    return _joint_rows(
        robot, _floats(x), _floats(u_prev), _floats(a), np.asarray(minv).tolist(), brake, margin
    )


def _joint_rows(
    robot: Robot,
    x: list[float],
    u_prev: list[float],
    a: list[float],
    minv: list[list[float]],
    brake: float,
    margin: float,
) -> tuple[list[list[float]], list[float]]:
    """:func:`joint_rows` with every argument as plain floats (x (nx,), minv nv lists of nu)."""
    nq, T = robot.nq, robot.T
    q, v = x[:nq], x[nq:]
    bt = brake * T
    A: list[list[float]] = []
    b: list[float] = []
    for j in range(nq):
        row = minv[j]
        offset = a[j] - _dot(row, u_prev)  # a_j(u) = offset + row u
        room_low = q[j] - robot.q_lower[j] - margin
        room_high = robot.q_upper[j] - margin - q[j]
        v_low = bt - math.sqrt(bt * bt + 2.0 * brake * room_low) if room_low > 0.0 else 0.0
        v_high = math.sqrt(bt * bt + 2.0 * brake * room_high) - bt if room_high > 0.0 else 0.0
        A.append([-w for w in row])
        b.append(offset - (v_low - v[j]) / T)
        A.append(list(row))
        b.append((v_high - v[j]) / T - offset)
    return A, b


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

    Attributes:
        fallbacks: Number of solves that fell back to the exact projection.
        solves: Number of solves.
        closed_forms: Solves answered by the one-active-row closed form.
        stale_warm_starts: Warm starts proxsuite accepted on a stale point (a
            loosened limit kept its multiplier), solved again from zero duals.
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
    ) -> None:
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
        nu = robot.nu
        unit = [[float(i == j) for i in range(nu)] for j in range(nu)]
        self._box_rows = unit + [[-v for v in row] for row in unit]
        self.names = limit_names(robot)
        self._n_rows = 6 + 2 * robot.nq
        self._free_rows = ([[0.0] * nu] * (2 * robot.nq), [1.0] * (2 * robot.nq))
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
        self._u_max = robot.u_max.tolist()
        self._r_max = float(robot.lengths[robot.push_link])
        self.fallbacks = 0
        self.solves = 0
        self.closed_forms = 0
        self.stale_warm_starts = 0

    def reset(self) -> None:
        """Forget the warm start and the counters."""
        self._initialised = False
        self.fallbacks = 0
        self.solves = 0
        self.closed_forms = 0
        self.stale_warm_starts = 0

    def solve(
        self,
        u_des: np.ndarray,
        x_hat: np.ndarray,
        p_hat: float,
        r_hat: float,
        u_prev: np.ndarray,
        f_measured: np.ndarray | None = None,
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

        Returns:
            The command; never raises on non-finite input, never returns a torque
            outside the box or a non-finite one.
        """
        t0 = time.perf_counter()
        self.solves += 1
        robot = self.robot
        nu = robot.nu
        u_max = self._u_max
        prev = _finite(u_prev, nu) or [0.0] * nu
        prev = [min(max(v, -m), m) for v, m in zip(prev, u_max, strict=True)]
        des = _finite(u_des, nu)
        bad = des is None
        if des is None:
            des = list(prev)
        try:
            r_hat = min(max(float(r_hat), 0.0), self._r_max)
            x_hat = np.asarray(x_hat, dtype=float)
            p_hat = float(p_hat)
            lin = _linearise(robot, x_hat, prev, p_hat, r_hat)
            f0 = lin.f
            measured = None if f_measured is None else _finite(f_measured, 2)
            offset = None
            if measured is not None:
                offset = [m - f for m, f in zip(measured, f0, strict=True)]
                f0 = measured
            A, b = _rows(robot.foot, f0, lin.du, prev, self.cop_margin)
            if self.end_rows:
                f1, du1 = _end_of_step(robot, x_hat, prev, p_hat, r_hat, lin)
                if offset is not None:
                    f1 = [f + o for f, o in zip(f1, offset, strict=True)]
                A1, b1 = _rows(robot.foot, f1, du1, prev, self.cop_margin)
            else:
                A1, b1 = A, b
            if self.brake is not None:
                Aj, bj = _joint_rows(
                    robot, x_hat.tolist(), prev, lin.a, lin.minv, self.brake, self.joint_margin
                )
            else:
                Aj, bj = self._free_rows
        except (ValueError, TypeError):
            return self._finish(self._nominal(des), "bad_input", True, None, None, t0)
        A, b = A + A1 + Aj, b + b1 + bj
        if not math.isfinite(sum(map(sum, A)) + sum(b)):
            return self._finish(self._nominal(des), "bad_input", True, None, None, t0)
        t = self.tightening
        if all(abs(v) <= m - t for v, m in zip(des, u_max, strict=True)) and _meets(
            A, [bi - t for bi in b], des
        ):
            # Already inside every limit: u_des is the minimiser.
            return self._finish(des, "bad_input" if bad else "solved", bad, A, b, t0)
        u, status = self._proxsuite(des, A, b)
        if bad:
            status = "bad_input"
        if status == "solved":
            return self._finish(u, status, False, A, b, t0)
        G, h = np.array(A), np.array(b) - t
        box, target = np.array(u_max) - t, np.array(des)
        projected = _project(target, G, h, box)
        if projected is None:
            projected = _project(target, G[:6], h[:6], box)
            status = "joint_infeasible"
        if projected is None:
            projected = _project(target, G[:3], h[:3], box)
            status = "end_infeasible" if projected is not None else "infeasible"
        if projected is None:
            projected = _least_violation(target, G[:3], h[:3], box)
        return self._finish(projected.tolist(), status, True, A, b, t0)

    def _proxsuite(
        self, u_des: list[float], A: list[list[float]], b: list[float]
    ) -> tuple[list[float], str]:
        """The QP's answer and status, for a ``u_des`` that breaks some limit.

        The closed form when one row is active (``one_row``), else proxsuite's
        answer; ``"violated"`` if that breaks a true row.

        Args:
            u_des: (nu,) desired torque [N m]. A, b: the foot and joint rows
                ``A u <= b`` (lists of nu floats, floats), before the tightening.
        """
        nu = self.robot.nu
        t = self.tightening
        box = [m - t for m in self._u_max]
        if self.one_row:
            u = _one_active_row(u_des, self._box_rows + A, box + box + [v - t for v in b])
            if u is not None:
                self.closed_forms += 1
                return u, "solved"
        upper = box + [v - t for v in b]
        lower = [-v for v in box] + [-_INF] * len(b)
        self._C[nu:] = A
        self._upper[:] = upper
        self._lower[:nu] = lower[:nu]
        g = np.array([-v for v in u_des])
        qp = self._qp
        complementary = False  # proxsuite's current answer is known to be complementary
        if self._initialised:
            qp.settings.initial_guess = (
                proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
            qp.update(g=g, C=self._C, l=self._lower, u=self._upper)
            qp.solve()
            if qp.results.info.status == _SOLVED:
                complementary = self._complementary(lower, upper)
                if not complementary:
                    # A limit that loosened keeps its old multiplier and proxsuite stops
                    # at once on the stale point: start again from it with zero duals.
                    self.stale_warm_starts += 1
                    qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
                    qp.solve(qp.results.x.copy(), None, np.zeros(self._upper.size))
        else:
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
            qp.init(self._H, g, None, None, self._C, self._lower, self._upper)
            self._initialised = True
            qp.solve()
        u = qp.results.x.tolist()
        info = qp.results.info.status
        if info != _SOLVED:
            self._initialised = False
            return u, _STATUS.get(info, "max_iter")
        if not all(map(math.isfinite, u)):
            self._initialised = False
            return u, "non_finite"
        rows = (self._C[nu:] @ qp.results.x).tolist()
        if any(abs(v) > m for v, m in zip(u, self._u_max, strict=True)) or any(
            c > bi for c, bi in zip(rows, b, strict=True)
        ):
            return u, "violated"
        if not (complementary or self._complementary(lower, upper)):
            return u, "max_iter"
        return u, "solved"

    def _complementary(self, lower: list[float], upper: list[float]) -> bool:
        """True if every row with a multiplier is tight (the KKT point is not stale).

        Args:
            lower, upper: (nu + 6 + 2 nq,) the bounds of the rows ``C u`` as given to proxsuite.
        """
        res = self._qp.results
        cx, z = (self._C @ res.x).tolist(), res.z.tolist()
        ztol = 1e-7 * (1.0 + max(map(abs, z), default=0.0))
        stol = 1e-5
        return all(
            (zi <= ztol or hi - c <= stol) and (zi >= -ztol or c - lo <= stol)
            for zi, c, lo, hi in zip(z, cx, lower, upper, strict=True)
        )

    def _nominal(self, u_des: list[float]) -> list[float]:
        """A command for an estimate the foot rows cannot be built at.

        The box, with the ankle torque inside what the sole carries standing still.
        """
        foot = self.robot.foot
        weight = self.robot.total_mass * self.robot.g
        u = [min(max(v, -m), m) for v, m in zip(u_des, self._u_max, strict=True)]
        lo = (foot.heel + self.cop_margin) * weight * 0.5
        hi = (foot.toe - self.cop_margin) * weight * 0.5
        u[0] = min(max(u[0], lo), hi)
        return u

    def _finish(
        self,
        u: list[float],
        status: str,
        fallback: bool,
        A: list[list[float]] | None,
        b: list[float] | None,
        t0: float,
    ) -> QpResult:
        """The result for the command ``u`` (nu floats): made finite, clipped, limits named."""
        u_max = self._u_max
        nu = len(u_max)
        u = [min(max(v, -m), m) if math.isfinite(v) else 0.0 for v, m in zip(u, u_max, strict=True)]
        tol = 10.0 * self.tightening + 1e-9
        names = self.names
        active = [names[i] for i in range(nu) if u[i] >= u_max[i] - tol]
        active += [names[nu + i] for i in range(nu) if u[i] <= -u_max[i] + tol]
        if A is not None and b is not None:
            slack = map(operator.sub, b, _products(A, u))
            active += [names[2 * nu + i] for i, s in enumerate(slack) if s <= tol]
        if fallback:
            self.fallbacks += 1
            log.debug("torque QP fell back (%s)", status)
        return QpResult(np.array(u), status, fallback, tuple(active), time.perf_counter() - t0)


def _one_active_row(
    u_des: list[float], rows: list[list[float]], h: list[float]
) -> list[float] | None:
    """The minimiser of ``||u - u_des||^2`` s.t. ``rows u <= h`` when one row is active.

    For a row ``g u <= h_i`` that u_des breaks, the projection of u_des onto its
    boundary meets the KKT conditions (multiplier ``(g u_des - h_i) / |g|^2 > 0``,
    the only one) if it meets every other row, and is then the unique minimiser
    of the strictly convex QP. About 5 us against proxsuite's 10 to 12 warm
    iterations here.

    Args:
        u_des: (nu,) desired torque [N m]. rows, h: every row of the QP as
            nu-float lists and its bound (the box as unit rows), tightened.

    Returns:
        The minimiser (nu floats), or None if no single row's projection meets
        the others (two or more rows active: proxsuite's case).
    """
    excess = list(map(operator.sub, _products(rows, u_des), h))
    for i, e in enumerate(excess):
        if not e > 0.0:
            continue
        g = rows[i]
        norm = _dot(g, g)
        if not norm > 0.0:
            continue
        step = e / norm
        u = [v - step * w for v, w in zip(u_des, g, strict=True)]
        if _meets(rows[:i], h[:i], u) and _meets(rows[i + 1 :], h[i + 1 :], u):
            return u
    return None


def _products(rows: list[list[float]], u: list[float]) -> list[float]:
    """``rows u`` (n,) for n rows of nu floats and u (nu,), as plain floats."""
    return list(map(_dot, rows, itertools.repeat(u)))


def _meets(rows: list[list[float]], h: list[float], u: list[float]) -> bool:
    """True if ``rows u <= h`` row by row (rows: n lists of nu floats, h (n,), u (nu,))."""
    return all(map(operator.le, map(_dot, rows, itertools.repeat(u)), h))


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
    rows = rows[~(np.abs(np.linalg.det(G[rows])) < 1e-12)]
    if rows.shape[0]:
        v = np.linalg.solve(G[rows], h[rows][..., None])[..., 0]
        better = np.all(v @ G.T <= h + 1e-9, axis=1) & (v[:, -1] < best_s)
        if better.any():
            i = np.flatnonzero(better)
            best = v[i[int(np.argmin(v[i, -1]))], :nu]
    return np.clip(best, -u_max, u_max)
