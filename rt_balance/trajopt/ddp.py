"""Control-limited DDP: the refined optimal trajectory and its neighbouring-optimal gains.

Tassa, Mansard & Todorov, "Control-Limited Differential Dynamic Programming"
(ICRA 2014), with the foot rows joining the torque box in each knot's control QP
and the state limits kept by an augmented Lagrangian. Notation (N knots, sizes
nx, nu from the robot, knot index k)::

    xs (N+1, nx), us (N, nu)              nominal trajectory, x_{k+1} = f(x_k, u_k, p_k, r_k)  (2)
    J_k = [f_x f_u] (nx, nx+nu)           dynamics Jacobians, robot.trajectory_derivatives
    l(x, u) = T dx'Q dx + T u'R u         running cost of eq. (1), dx = x - x_d,k
    V_N(x) = dx' P dx                     terminal value (LQR at the last target)

    The value of eq. (3) expanded to second order, backward from V_N (z = (x, u),
    V_x, V_xx of knot k+1; l_zz exact, the cost being quadratic):
      [Q_x; Q_u] = l_z + J_k' V_x          (nx+nu,)
      [[Q_xx, Q_ux'], [Q_ux, Q_uu]] = l_zz + J_k' V_xx J_k + V_x . f_zz      (nx+nu, nx+nu)
    The last term (the dynamics' curvature weighted by the costate) is left out
    in the first, Gauss-Newton (iLQR) iterations; it is put in, from forward
    differences of the analytic Jacobians, once the expected reduction is small
    (DdpSettings.switch), so the last iterations converge quadratically and the
    gains are those of the exact second-order expansion, as eq. (5) needs.
      du(dx) = k_k + G_k dx  minimising  du'Q_u + du'Q_ux dx + du'Q_uu du / 2
        subject to the knot's rows over du (small_qp.py, exact active-set enumeration):
          -u_max - u_k <= du <= u_max - u_k                     torque box
          c_k + c_x dx + c_u du <= 0                            foot rows of Problem.path
        k_k: the QP's solution at dx = 0 (the foot rows are exactly affine in u);
        G_k: its sensitivity with the working set held (small_qp.active_set_law):
          -Q_uu^-1 Q_ux with no active row, 0 on a clamped torque, and along an
          active foot row the law that keeps the centre of pressure on that edge
      V_x  = Q_x  + G'Q_uu k + G'Q_u + Q_ux'k
      V_xx = Q_xx + G'Q_uu G + G'Q_ux + Q_ux'G
    Neighbouring-optimal control, eqs. (4)-(5): u = us[k] - K[k] (x - xs[k]),
    K[k] = -du_opt/dx = -G_k (nu, nx).

    The forward pass clips u to the torque box and, where the foot rows then fail
    at the rollout's own state, moves u to the nearest torques meeting them, so
    every iterate keeps the foot flat when it can. The state box on x_1..x_N
    (q_lower <= q <= q_upper, |v| <= v_max, 2 nx rows a knot) is priced in l by
    the augmented Lagrangian
      psi(g; lam, mu) = (max(0, lam + mu g)^2 - lam^2) / (2 mu)
    (gradient max(0, lam + mu g) g', Gauss-Newton Hessian mu g_z'g_z on active rows).
    Outer loop: lam <- max(0, lam + mu g); mu <- 10 mu when the violation stalls.
    A foot-row excess the knot QPs cannot remove (an infeasible problem) is
    penalised by mu_foot c^2 / 2.

The regularisation mu_reg I is added to Q_uu. It rises tenfold, to at least
DdpSettings.reg_fail, when Q_uu is not positive definite or a value is not
finite (the backward pass is restarted, as in crocoddyl) or the line search
fails, and falls after an accepted step.

Cost: the linearisation is batched over the knots (one robot call); the cost
terms, the second derivatives' differences and the backward recursion run
compiled by numba (``_cost_terms_kernel``, ``_second_order_kernel``,
``_backward_kernel``, with the knot QPs of small_qp.py), and so do the forward
pass's per-knot feedback, Euler step, ankle force, foot rows and projection
(``_Step``, ``_knot_kernel``), around its one Pinocchio call (ABA) a knot. A
knot's second derivatives are computed again only once it has moved
(``DdpSettings.reuse``), except near the optimum, so that the gains returned
are those of the solution. ``python benchmarks/bench_trajopt.py`` at 300
knots: backward pass 0.35 ms, forward pass 1.4 ms, the linearisation 1.1 ms,
about 4.5 times that with every knot's second derivatives.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
import pinocchio as pin

from rt_balance.cost import lqr
from rt_balance.robot import (
    Equilibrium,
    _euler_state_kernel,
    _momentum_rate,
    _torque_kernel,
)
from rt_balance.trajopt.problem import F_Z_MIN, Problem, Status, TrajectoryResult
from rt_balance.trajopt.small_qp import law_kernel, qp_kernel

__all__ = ["DdpSettings", "gains_at", "lqr_guess", "policy_rollout", "solve_ddp"]

log = logging.getLogger(__name__)

_ALPHAS = 0.5 ** np.arange(10)
"""Line-search step lengths tried on the forward pass."""

_FD_STEP = 1e-6
"""Forward-difference step for the second derivatives of the dynamics [state units]."""

_DIVERGED = 1e3
"""A state component beyond this magnitude counts as a diverged rollout."""


@dataclass(frozen=True)
class DdpSettings:
    """Tolerances and schedules of :func:`solve_ddp`.

    Attributes:
        foot_tol: Largest foot-row violation accepted [N m, N].
        state_tol: Largest angle [rad] / velocity [rad/s] limit violation accepted.
        foot_margin, state_margin: The rows are tightened by these margins, so
            that a solution within the tolerances meets the true limits strictly
            (``robot.fell`` allows no excess at all).
        mu_foot: Penalty on any foot-row excess the knot QPs could not remove
            [1/(N m)^2 in cost units] (the rows are constraints of those QPs).
        mu_state: Initial augmented-Lagrangian penalty of the state box [1/rad^2].
        mu_max: Penalty beyond which the limits are declared unattainable.
        reg_min, reg_max: Range of the Q_uu regularisation.
        reg_fail: Least regularisation after a failed backward pass or line search
            (Q_uu is about 2 T R = 0.02 or more: the rungs below this one repeat the
            same failed step, ten rollouts each).
        max_outer: Most multiplier updates.
        hopeless_after, hopeless_violation: A solve whose foot rows [N m, N] or
            state limits [rad, rad/s] are still off by more than
            ``hopeless_violation`` after ``hopeless_after`` iterations is given up
            as infeasible: a start that falls (a warm start from too far, or a push
            beyond recovery) otherwise spends all of ``max_iter`` on steps of a few
            thousandths, at ten rollouts each (the 50 N head push warm-started
            from 47.5 N, with the build's margins, is within 2.4e-3 of them after
            8 iterations and converges in 35).
        switch: Gauss-Newton iterations (no second derivatives of the dynamics)
            run until the expected merit reduction falls below
            ``switch (1 + |merit|)``; from then on, and for the returned gains, the
            exact DDP expansion with ``V_x . f_zz``. ``inf``: exact throughout.
        reuse: While iterating, a knot's second derivatives are computed again
            only once its state has moved more than this [rad, rad/s], or its
            torque more than this fraction of the torque box, from where they
            were last (they cost nx times the first). The gains returned at
            convergence come from one more backward pass at the solution, with
            those of every knot that moved at all computed again there.
        inner_tol: While a limit is violated, the multipliers are updated as soon
            as the expected merit reduction falls below ``inner_tol (1 + |merit|)``
            (the inner problem needs solving to ``tol`` only once they are met).
        active_weight: ``rho`` of ``rho c_u'c_u`` added to Q_uu across the foot
            rows active at the last backward pass [cost/(N m)^2]; it leaves the
            knot QP's solution alone and keeps its Hessian positive definite.
    """

    foot_tol: float = 1e-6
    state_tol: float = 1e-5
    foot_margin: float = 1e-6
    state_margin: float = 1e-5
    mu_foot: float = 1e3
    mu_state: float = 1e5
    mu_max: float = 1e10
    reg_min: float = 1e-9
    reg_max: float = 1e8
    reg_fail: float = 1e-4
    hopeless_after: int = 10
    hopeless_violation: float = 0.1
    max_outer: int = 30
    switch: float = 1e-2
    reuse: float = 1e-3
    inner_tol: float = 1e-7
    active_weight: float = 1.0


class _NotPositiveDefiniteError(ArithmeticError):
    """The backward pass met a Q_uu that is not positive definite, or a NaN."""


def lqr_guess(problem: Problem) -> np.ndarray:
    """A naive start: the torques (N, nu) of the LQR about the last target, rolled out.

    ``u = u_d,k - K_lqr (x - x_d,k)``, clipped to the torque box, from x0 under
    the problem's push. It need not meet the limits; it only gives DDP a
    trajectory that does not run off to infinity.
    """
    robot, N = problem.robot, problem.N
    p, r = problem.push[-1]
    gain = lqr(robot, Equilibrium(problem.x_d[-1], problem.u_d[-1], p, r), problem.cost).K
    us = np.empty((N, robot.nu))
    x = problem.x0.copy()
    for k in range(N):
        u = np.clip(problem.u_d[k] - gain @ (x - problem.x_d[k]), -problem.u_max, problem.u_max)
        us[k] = u
        x = robot.step(x, u, *problem.push[k])
        if not np.all(np.abs(x) < _DIVERGED):
            us[k + 1 :] = problem.u_d[k + 1 : N]
            break
    return us


class _Rollout(NamedTuple):
    """One forward pass's arrays, in the order :func:`_knot_kernel` takes them."""

    xs: np.ndarray
    us: np.ndarray
    force: np.ndarray
    u_ff: np.ndarray
    G: np.ndarray
    x_nom: np.ndarray
    u_max: np.ndarray
    push: np.ndarray
    chain: np.ndarray
    link: int
    tau: np.ndarray


class _Step:
    """The discrete step of eq. (2), the ankle force and the foot rows at one knot.

    The forward pass's inner loop: one Pinocchio call (ABA) between compiled
    kernels that do the rest in place (the centre of mass's acceleration in
    closed form, as :meth:`Robot.trajectory_derivatives`), with no
    input checks (the rollout's states are checked once, after the loop, and the
    push by :meth:`Problem.build`). ``consts`` packs the scalars the kernels
    need: T [s], m [kg], m g [N], the ankle height h [m], the toe and heel [m]
    of the problem's sole, the foot rows' margin and ``F_Z_MIN`` [N].
    """

    def __init__(self, problem: Problem, foot_margin: float) -> None:
        robot = problem.robot
        self.model, self.data, self.nq = robot.model, robot.data, robot.nq
        self.chain, self.link = robot._chain, robot.push_link
        self.segments = robot._segments
        self.consts = np.array(
            [
                robot.T,
                robot.total_mass,
                robot.total_mass * robot.g,
                robot.foot.ankle_height,
                problem.toe,
                problem.heel,
                foot_margin,
                F_Z_MIN,
            ]
        )

    def knot(self, rollout: _Rollout, k: int, command_next: bool) -> float:
        """Advance knot k of a rollout: ABA at ``(x_k, tau)``, then :func:`_knot_kernel`.

        Fills ``xs[k + 1]`` and ``force[k]``; the next knot's torques go to
        ``us[k + 1]`` and ``rollout.tau`` when ``command_next`` or when the foot
        rows hold. Returns the worst foot row plus its margin (positive: they fail).
        """
        x, nq = rollout.xs[k], self.nq
        a = pin.aba(self.model, self.data, x[:nq], x[nq:], rollout.tau)
        return _knot_kernel(k, a, command_next, *rollout, self.segments, self.consts)

    def project(
        self,
        x: np.ndarray,
        u: np.ndarray,
        tau: np.ndarray,
        f: np.ndarray,
        H: np.ndarray,
        H_inv: np.ndarray,
        u_max: np.ndarray,
    ) -> bool:
        """Move u to the torques nearest it (H metric) meeting the box and the foot rows at x.

        The ankle force (f at u) is affine in u with the slope ``m J_com M^-1``,
        which depends on the angles alone, so the rows are exact and one small
        QP (:func:`qp_kernel`) finds the torques. u and tau move by the same step.

        Returns:
            False, with u and tau left alone, when no torques meet the rows.
        """
        q = x[: self.nq]
        pin.computeMinverse(self.model, self.data, q)
        jcom = pin.jacobianCenterOfMass(self.model, self.data, q)
        return _project_kernel(self.data.Minv, jcom, u, tau, f, H, H_inv, u_max, self.consts)


class _Ddp:
    """Preallocated per-knot data and the three passes of one DDP solve.

    The backward pass works on augmented matrices: with ``z = (x, u)``, the
    quadratic model of knot k's Q-function is ``[1; dz]' Qa [1; dz]`` with
    ``Qa = La_k + Ja_k' Va_{k+1} Ja_k``, ``La_k = [[0, l_z'], [l_z, l_zz]]``,
    ``Ja_k = diag(1, J_k)`` and ``Va = [[., V_x'], [V_x, V_xx]]``; the policy
    ``du = k + G dx`` gives ``Va_k = S' Qa S`` with ``S = [[1, 0], [0, I], [k, G]]``:
    the value updates of the module docstring in two products.
    """

    def __init__(self, problem: Problem, settings: DdpSettings) -> None:
        self.pb = problem
        self.s = settings
        robot = problem.robot
        N, nx, nu = problem.N, robot.nx, robot.nu
        self.N, self.nx, self.nu, self.nz = N, nx, nu, nx + nu
        cost = problem.cost
        self.Q2 = 2.0 * cost.T * cost.Q
        self.R2 = 2.0 * cost.T * cost.R
        self.P2 = 2.0 * problem.P
        self.toe, self.heel, self.h = problem.toe, problem.heel, robot.foot.ankle_height
        self.step = _Step(problem, settings.foot_margin)
        # Trajectory and its derivatives.
        self.xs = np.empty((N + 1, nx))
        self.us = np.empty((N, nu))
        self.J = np.empty((N, nx, self.nz))
        self.force = np.empty((N, 2))
        self.force_z = np.empty((N, 2, self.nz))
        self.second_order = False
        self.second_at: tuple[np.ndarray, np.ndarray] | None = None
        """Each knot's state (N, nx) and torque (N, nu) where its J2 and force_zz were computed."""
        self.J2 = np.zeros((N, nx, self.nz, self.nz))
        self.force_zz = np.zeros((N, 2, self.nz, self.nz))
        # Foot-row multipliers of the knot QPs; augmented-Lagrangian state of the box.
        self.lam_foot = np.zeros((N, 3))
        self.lam_up = np.zeros((N, nx))
        self.lam_lo = np.zeros((N, nx))
        self.mu_foot = settings.mu_foot
        self.mu_state = settings.mu_state
        # Backward-pass data and output.
        self.La = np.zeros((N, 1 + self.nz, 1 + self.nz))
        self.Ja = np.zeros((N, 1 + nx, 1 + self.nz))
        self.Ja[:, 0, 0] = 1.0
        self.kff = np.zeros((N, nu))
        self.G = np.zeros((N, nu, nx))
        self.Qu = np.zeros((N, nu))
        self.Quu = np.zeros((N, nu, nu))
        self.Huu = np.tile(np.eye(nu), (N, 1, 1))
        self.Huu_inv = np.tile(np.eye(nu), (N, 1, 1))
        self.cz = np.zeros((N, 3, self.nz))
        """The foot rows' Jacobians over (x, u) at the nominal (set by :meth:`linearise`)."""
        # Each knot's rows over du, A du <= b: the torque box, then the foot rows;
        # and the foot rows' state Jacobian, c_x, as the backward kernel takes them.
        self.A = np.zeros((N, 2 * nu + 3, nu))
        self.A[:, :nu] = np.eye(nu)
        self.A[:, nu : 2 * nu] = -np.eye(nu)
        self.c_x = np.zeros((N, 3, nx))
        self.working_sets = np.zeros((N, nu), dtype=np.intp)
        self.working_size = np.zeros(N, dtype=np.intp)
        self._no_J2 = np.zeros((0, nx, self.nz * self.nz))
        self.x_upper = problem.x_upper - settings.state_margin
        self.x_lower = problem.x_lower + settings.state_margin
        self.reg = settings.reg_min

    # ----------------------------------------------------------- constraint rows

    def foot_rows(self, us: np.ndarray, force: np.ndarray) -> np.ndarray:
        """Foot rows c (N, 3) of Problem.path from the torques and ankle forces, plus the margin."""
        return self.pb.foot_values(us, force) + self.s.foot_margin

    def foot_jacobian(self) -> np.ndarray:
        """Foot-row Jacobians (N, 3, nx+nu) over (x, u) at the nominal."""
        cx, cu = self.pb.foot_jacobians(
            self.force_z[:, :, : self.nx], self.force_z[:, :, self.nx :]
        )
        return np.concatenate((cx, cu), axis=2)

    def merit(self, xs: np.ndarray, us: np.ndarray, force: np.ndarray) -> tuple[float, float]:
        """Cost and merit: the state box's augmented Lagrangian, a penalty on foot excess."""
        cost = self.pb.total_cost(xs, us)
        c = np.maximum(self.foot_rows(us, force), 0.0)
        up = xs[1:] - self.x_upper
        lo = self.x_lower - xs[1:]
        penalty = (
            0.5 * self.mu_foot * float((c * c).sum())
            + _phr(up, self.lam_up, self.mu_state)
            + _phr(lo, self.lam_lo, self.mu_state)
        )
        return cost, cost + penalty

    def violations(self) -> tuple[float, float]:
        """Largest foot-row and state-box violations of the nominal."""
        c = self.foot_rows(self.us, self.force)
        over = np.maximum(self.xs[1:] - self.x_upper, self.x_lower - self.xs[1:])
        return max(float(c.max()), 0.0), max(float(over.max()), 0.0)

    def update_multipliers(self) -> None:
        """Outer step of the augmented Lagrangian on the state box: lam <- max(0, lam + mu g)."""
        self.lam_up = np.maximum(self.lam_up + self.mu_state * (self.xs[1:] - self.x_upper), 0.0)
        self.lam_lo = np.maximum(self.lam_lo + self.mu_state * (self.x_lower - self.xs[1:]), 0.0)

    # ------------------------------------------------------------- the passes

    def rollout(self, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Forward pass: u = us + alpha k + G (x - xs), kept feasible; None when it diverges.

        The torque box clips u; where the foot rows then fail, u is moved to the
        nearest torques (in the Q_uu metric) meeting them, which the rows being
        exactly affine in u at the rollout's state makes one small QP. After a
        knot where no torque meets them, the rest of the rollout is only clipped.
        """
        pb, step, N = self.pb, self.step, self.N
        run = _Rollout(
            np.empty_like(self.xs),
            np.empty_like(self.us),
            np.empty_like(self.force),
            self.us + alpha * self.kff,
            self.G,
            self.xs,
            pb.u_max,
            pb.push,
            step.chain,
            step.link,
            np.empty(pb.robot.nq),
        )
        xs, us, force, tau = run.xs, run.us, run.force, run.tau
        xs[0] = pb.x0
        _command_kernel(
            xs[0], run.u_ff[0], self.G[0], self.xs[0], pb.u_max, *pb.push[0], step.chain,
            step.link, us[0], tau,
        )  # fmt: skip
        project = True
        for k in range(N):
            if step.knot(run, k, not project) > 0.0 and project:
                if not step.project(
                    xs[k], us[k], tau, force[k], self.Huu[k], self.Huu_inv[k], pb.u_max
                ):
                    # No torque keeps the foot flat here: this rollout breaks the
                    # rows whatever follows, and the merit's penalty judges it.
                    project = False
                step.knot(run, k, True)
        if not np.abs(xs).max() < _DIVERGED:
            return None
        return xs, us, force

    @property
    def second_order_fresh(self) -> bool:
        """Whether every knot's J2 and force_zz were computed at its current state and torque."""
        if self.second_at is None:
            return False
        x_at, u_at = self.second_at
        return np.array_equal(x_at, self.xs[: self.N]) and np.array_equal(u_at, self.us)

    def linearise(self, second_order: bool = False, reuse: float | None = None) -> None:
        """Dynamics and ankle-force Jacobians along the nominal, one robot call for both.

        With ``second_order``, also the second derivatives (N, nx|2, nz, nz) by
        forward differences in x of the analytic Jacobians (step ``_FD_STEP``),
        at the knots whose state or torque has moved more than ``reuse``
        (default ``DdpSettings.reuse``; 0: every knot that moved at all) from
        where they were last computed (all of them the first time): every
        knot's are then those of a point within ``reuse`` of its own.
        """
        pb, robot, nx, N = self.pb, self.pb.robot, self.nx, self.N
        self.second_order = second_order
        xs, us, push = self.xs[:N], self.us, pb.push
        redo = np.arange(N)
        if second_order and self.second_at is not None:
            x_at, u_at = self.second_at
            tol = self.s.reuse if reuse is None else reuse
            moved = np.abs(xs - x_at).max(axis=1) > tol
            moved |= (np.abs(us - u_at) / pb.u_max).max(axis=1) > tol
            redo = np.flatnonzero(moved)
        n = redo.size if second_order else 0
        if n:
            # One robot call for the nominal and its nx perturbations at the knots
            # redone (block j moves x_j by _FD_STEP): the dynamics and the ankle
            # force are affine in u, so the u-u blocks vanish and the u-x blocks
            # are the x-u ones transposed.
            moved_xs = np.tile(xs[redo], (nx, 1))
            for j in range(nx):
                moved_xs[j * n : (j + 1) * n, j] += _FD_STEP
            xs = np.concatenate((xs, moved_xs))
            us = np.concatenate((us, np.tile(us[redo], (nx, 1))))
            push = np.concatenate((push, np.tile(push[redo], (nx, 1))))
        d = robot.trajectory_derivatives(xs, us, push)
        self.J[:, :, :nx] = d.fx[:N]
        self.J[:, :, nx:] = d.fu[:N]
        self.Ja[:, 1:, 1:] = self.J
        self.force[:] = d.force[:N]
        self.force_z[:, :, :nx] = d.force_x[:N]
        self.force_z[:, :, nx:] = d.force_u[:N]
        self.cz[:] = self.foot_jacobian()
        self.A[:, 2 * self.nu :] = self.cz[:, :, nx:]
        self.c_x[:] = self.cz[:, :, :nx]
        if not n:
            return
        if self.second_at is None:
            self.second_at = (self.xs[:N].copy(), self.us.copy())
        self.second_at[0][redo] = self.xs[redo]
        self.second_at[1][redo] = self.us[redo]
        _second_order_kernel(redo, N, d.fx, d.fu, _FD_STEP, self.J2)
        _second_order_kernel(redo, N, d.force_x, d.force_u, _FD_STEP, self.force_zz)

    def cost_terms(self) -> tuple[np.ndarray, np.ndarray]:
        """Gradients and Gauss-Newton Hessians of l plus the penalties, all knots.

        Fills La (l1 (N, nx+nu), l2 (N, nx+nu, nx+nu)) for knots 0..N-1 (the state
        box of knot k rides on knot k's state) and returns the terminal
        (V_x, V_xx) with the state box of x_N. The foot rows enter as the knot
        QPs' constraints; here only their excess, if any, is penalised, and with
        the second-order expansion their curvature weighted by the QPs' multipliers.
        """
        pb, N = self.pb, self.N
        xs = self.xs
        dx = xs - pb.x_d
        excess = np.maximum(self.foot_rows(self.us, self.force), 0.0)
        comb = np.zeros((N if self.second_order else 0, 2))
        if self.second_order:
            # c_i is affine in the ankle force: its curvature is that of the force.
            w = self.lam_foot + self.mu_foot * excess
            h, toe, heel = self.h, self.toe, self.heel
            comb[:, 0] = -h * w[:, 0] + h * w[:, 1]
            comb[:, 1] = -toe * w[:, 0] + heel * w[:, 1] - w[:, 2]
        # State box on x_1..x_N: row k of the multipliers belongs to x_{k+1}.
        w_up = np.maximum(self.lam_up + self.mu_state * (xs[1:] - self.x_upper), 0.0)
        w_lo = np.maximum(self.lam_lo + self.mu_state * (self.x_lower - xs[1:]), 0.0)
        grad = w_up - w_lo
        curv = self.mu_state * ((w_up > 0.0).astype(float) + (w_lo > 0.0))
        _cost_terms_kernel(
            dx, self.us, self.Q2, self.R2, excess, self.cz, self.mu_foot, comb, self.force_zz,
            grad, curv, self.La,
        )  # fmt: skip
        Vx = self.P2 @ dx[N] + grad[-1]
        Vxx = self.P2 + np.diag(curv[-1])
        return Vx, Vxx

    def backward(self, Vx: np.ndarray, Vxx: np.ndarray) -> tuple[float, float]:
        """Backward pass: feedforward k, gains G and the expected-reduction terms.

        At each knot the control QP over du: the torque box and the foot rows
        linearised at the nominal (exact in u), ``c + c_u du <= 0``. Its active
        rows, held as equalities while x moves (``c_x dx + c_u du = 0``), give the
        gains: for a box row that is Tassa's zero row, for a foot row the
        sensitivity that keeps the centre of pressure on the edge.

        Returns:
            (dV1, dV2): the model's change of merit for a step alpha is
            ``alpha dV1 + alpha^2 dV2``.

        Raises:
            _NotPositiveDefiniteError: Q_uu + reg I is not positive definite or not finite.
        """
        nx, u_max = self.nx, self.pb.u_max
        c = self.foot_rows(self.us, self.force)
        b = np.concatenate((u_max - self.us, u_max + self.us, -c), axis=1)
        # Rows active at the last pass: Q_uu need only be positive definite across
        # them, so ``rho c_u'c_u`` is added there, which moves only their multipliers.
        held = (self.lam_foot > 0.0) * self.s.active_weight
        self.lam_foot[:] = 0.0
        Va = np.empty((1 + nx, 1 + nx))
        Va[0, 0] = 0.0
        Va[1:, 0] = Va[0, 1:] = Vx
        Va[1:, 1:] = Vxx
        J2 = self.J2.reshape(self.N, nx, self.nz * self.nz) if self.second_order else self._no_J2
        code, k, dV1, dV2 = _backward_kernel(
            self.La, self.Ja, J2, held, self.reg, self.A, b, self.c_x, Va, 2 * self.nu,
            self.working_sets, self.working_size, self.kff, self.G, self.Qu, self.Quu,
            self.Huu, self.Huu_inv, self.lam_foot,
        )  # fmt: skip
        if code:
            raise _NotPositiveDefiniteError(_BACKWARD_FAILURES[code].format(k=k))
        if not (math.isfinite(dV1) and math.isfinite(dV2)):
            raise _NotPositiveDefiniteError("non-finite value in the backward pass")
        return dV1, dV2


_BACKWARD_FAILURES = {
    1: "Q_uu not positive definite at knot {k}",
    2: "the torque-box QP failed at knot {k}",
    3: "the active rows of the knot QP are dependent at knot {k}",
    4: "non-finite value in the backward pass",
}
"""Messages of the nonzero codes :func:`_backward_kernel` returns."""


@numba.njit(cache=True)
def _inv_pd(A: np.ndarray, out: np.ndarray) -> bool:
    """Inverse of a small symmetric A into out; False unless A is positive definite.

    Closed form for 1x1 and 2x2 (the DDP's sizes), Cholesky otherwise.
    """
    n = A.shape[0]
    if n == 1:
        if not A[0, 0] > 0.0:
            return False
        out[0, 0] = 1.0 / A[0, 0]
        return True
    if n == 2:
        a, b, c = A[0, 0], A[0, 1], A[1, 1]
        det = a * c - b * b
        if not (a > 0.0 and det > 1e-14 * a * c):
            return False
        out[0, 0], out[0, 1], out[1, 0], out[1, 1] = c / det, -b / det, -b / det, a / det
        return True
    # A = L L': L^-1 by forward substitution, then A^-1 = L^-T L^-1.
    L = np.zeros((n, n))
    for j in range(n):
        d = A[j, j]
        for t in range(j):
            d -= L[j, t] * L[j, t]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            acc = A[i, j]
            for t in range(j):
                acc -= L[i, t] * L[j, t]
            L[i, j] = acc / L[j, j]
    Li = np.zeros((n, n))
    for j in range(n):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for t in range(j, i):
                acc -= L[i, t] * Li[t, j]
            Li[i, j] = acc / L[i, i]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for t in range(max(i, j), n):
                acc += Li[t, i] * Li[t, j]
            out[i, j] = acc
    return True


@numba.njit(cache=True)
def _constrained_law(
    k: int,
    H: np.ndarray,
    H_inv: np.ndarray,
    Qa: np.ndarray,
    Y: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    c_x: np.ndarray,
    n_box: int,
    working_sets: np.ndarray,
    working_size: np.ndarray,
    lam_foot: np.ndarray,
) -> int:
    """The knot's control QP and its working-set gains: Y = [k | G] (nu, 1 + nx), in place.

    Args:
        k: Knot. H, H_inv: (nu, nu) regularised Q_uu and its inverse.
        Qa: (1 + nz, 1 + nz) the knot's augmented Q (gradient Q_u in its u rows).
        Y: (nu, 1 + nx) the unconstrained law in, the constrained one out.
        A: (N, 2 nu + 3, nu) rows over du (box, then foot). b: (N, 2 nu + 3) bounds.
        c_x: (N, 3, nx) the foot rows' state Jacobian (they move with dx).
        n_box: Number of box rows. working_sets (N, nu), working_size (N,): the
            last working set of each knot, tried first and updated.
        lam_foot: (N, 3) the foot rows' multipliers, set for the active ones.

    Returns:
        0, or 2 when no torques meet the box, 3 when the active rows are dependent.

    When the foot rows cannot be met together with the box at this
    linearisation (an infeasible problem, or far from a solution), the box
    alone is kept and the merit's penalty pulls the rows back.
    """
    nu, ix = Y.shape
    m = A.shape[1]
    rhs = np.zeros((m, ix))
    for i in range(m):
        rhs[i, 0] = b[k, i]
        if i >= n_box:
            for j in range(1, ix):
                rhs[i, j] = -c_x[k, i - n_box, j - 1]
    g = Qa[ix:, 0].copy()
    x = np.empty(nu)
    active = np.empty(nu, dtype=np.intp)
    lam = np.empty(nu)
    rows = m
    size = qp_kernel(H, H_inv, g, A[k], b[k], working_sets[k], working_size[k], x, active, lam)
    if size < 0:
        rows = n_box
        size = qp_kernel(
            H, H_inv, g, A[k, :n_box], b[k, :n_box], working_sets[k], 0, x, active, lam
        )
    if size < 0:
        return 2
    working_size[k] = size
    working_sets[k, :size] = active[:size]
    free = Y.copy()
    if not law_kernel(H_inv, A[k, :rows], free, rhs[:rows], active, size, Y):
        return 3
    Y[:, 0] = x
    for s in range(size):
        row = active[s]
        if row < n_box:
            Y[row % nu, 1:] = 0.0
        else:
            lam_foot[k, row - n_box] = lam[s]
    return 0


@numba.njit(cache=True)
def _backward_kernel(
    La: np.ndarray,
    Ja: np.ndarray,
    J2: np.ndarray,
    held: np.ndarray,
    reg: float,
    A: np.ndarray,
    b: np.ndarray,
    c_x: np.ndarray,
    Va_N: np.ndarray,
    n_box: int,
    working_sets: np.ndarray,
    working_size: np.ndarray,
    kff: np.ndarray,
    G: np.ndarray,
    Qu: np.ndarray,
    Quu: np.ndarray,
    Huu: np.ndarray,
    Huu_inv: np.ndarray,
    lam_foot: np.ndarray,
) -> tuple[int, int, float, float]:
    """The backward recursion of :meth:`_Ddp.backward`, knot N-1 down to 0.

    Per knot (see the module docstring and :class:`_Ddp`): ``Qa = La + Ja' Va Ja``
    (+ ``V_x . f_zz`` when J2 has knots), the free law ``-H^-1 Qa[u, :1+nx]`` with
    ``H = Q_uu + reg I + sum_i held_i c_u,i' c_u,i`` (the foot rows' ``c_u``, in
    A), the knot QP where it breaks a row, ``Va = S' Qa S``.

    Args:
        La: (N, 1+nz, 1+nz). Ja: (N, 1+nx, 1+nz). J2: (N, nx, nz nz), or no knots
            for the Gauss-Newton expansion. held: (N, 3) weights of the foot rows'
            ``c_u' c_u`` in H. reg: the regularisation. A, b, c_x: the rows (see
            :func:`_constrained_law`). Va_N: (1+nx, 1+nx) terminal value.
        n_box: Box rows. working_sets, working_size: see :func:`_constrained_law`.
        kff (N, nu), G (N, nu, nx), Qu (N, nu), Quu (N, nu, nu), Huu and Huu_inv
            (N, nu, nu) (H and its inverse), lam_foot (N, 3): out.

    Returns:
        (code, knot, dV1, dV2): code 0 when done, else a key of
        ``_BACKWARD_FAILURES``; the expected change of merit ``alpha dV1 +
        alpha^2 dV2`` (``dV1 = sum k'Q_u``, ``dV2 = sum k'Q_uu k / 2``).
    """
    N, nza = La.shape[0], La.shape[1]
    ix = Ja.shape[1]
    nx, nu, nz = ix - 1, nza - ix, nza - 1
    m = A.shape[1]
    second = J2.shape[0] > 0
    Va = Va_N.copy()
    T = np.empty((ix, nza))
    Qa = np.empty((nza, nza))
    QS = np.empty((nza, ix))
    H = np.empty((nu, nu))
    H_inv = np.empty((nu, nu))
    Y = np.empty((nu, ix))
    dV1 = dV2 = 0.0
    for k in range(N - 1, -1, -1):
        for i in range(ix):
            for j in range(nza):
                acc = 0.0
                for t in range(ix):
                    acc += Va[i, t] * Ja[k, t, j]
                T[i, j] = acc
        for i in range(nza):
            for j in range(nza):
                acc = La[k, i, j]
                for t in range(ix):
                    acc += Ja[k, t, i] * T[t, j]
                Qa[i, j] = acc
        if second:
            for i in range(nz):
                for j in range(nz):
                    acc = 0.0
                    for t in range(nx):
                        acc += Va[1 + t, 0] * J2[k, t, i * nz + j]
                    Qa[1 + i, 1 + j] += acc
        for i in range(nu):
            for j in range(nu):
                acc = Qa[ix + i, ix + j] + (reg if i == j else 0.0)
                for r in range(held.shape[1]):
                    acc += held[k, r] * A[k, n_box + r, i] * A[k, n_box + r, j]
                H[i, j] = acc
        if not _inv_pd(H, H_inv):
            return 1, k, 0.0, 0.0
        for i in range(nu):
            for j in range(ix):
                acc = 0.0
                for t in range(nu):
                    acc -= H_inv[i, t] * Qa[ix + t, j]
                Y[i, j] = acc
        inside = True
        for i in range(m):
            acc = 0.0
            for j in range(nu):
                acc += A[k, i, j] * Y[j, 0]
            if not acc <= b[k, i]:
                inside = False
                break
        if not inside:
            code = _constrained_law(
                k, H, H_inv, Qa, Y, A, b, c_x, n_box, working_sets, working_size, lam_foot
            )
            if code:
                return code, k, 0.0, 0.0
        # Va = S' Qa S with S = [I; Y]: symmetric to rounding, so the recursion keeps it so.
        for i in range(nza):
            for j in range(ix):
                acc = Qa[i, j]
                for t in range(nu):
                    acc += Qa[i, ix + t] * Y[t, j]
                QS[i, j] = acc
        for i in range(ix):
            for j in range(ix):
                acc = QS[i, j]
                for t in range(nu):
                    acc += Y[t, i] * QS[ix + t, j]
                Va[i, j] = acc
        for i in range(nu):
            kff[k, i] = Y[i, 0]
            Qu[k, i] = Qa[ix + i, 0]
            for j in range(nx):
                G[k, i, j] = Y[i, 1 + j]
            for j in range(nu):
                Quu[k, i, j] = Qa[ix + i, ix + j]
                Huu[k, i, j] = H[i, j]
                Huu_inv[k, i, j] = H_inv[i, j]
            dV1 += Y[i, 0] * Qa[ix + i, 0]
            for j in range(nu):
                dV2 += 0.5 * Y[i, 0] * Qa[ix + i, ix + j] * Y[j, 0]
    for i in range(ix):
        for j in range(ix):
            if not math.isfinite(Va[i, j]):
                return 4, 0, 0.0, 0.0
    return 0, 0, dV1, dV2


@numba.njit(cache=True)
def _command_kernel(
    x: np.ndarray,
    u_ff: np.ndarray,
    G: np.ndarray,
    x_nom: np.ndarray,
    u_max: np.ndarray,
    p: float,
    r: float,
    chain: np.ndarray,
    link: int,
    u: np.ndarray,
    tau: np.ndarray,
) -> None:
    """The forward pass's feedback law: ``u = clip(u_ff + G (x - x_nom))`` (nu,) [N m].

    And ``tau = u + J_c' F`` (nq,), the push's generalised force added (``p`` [N] at
    ``r`` [m] on link ``link`` of ``chain``, as in :meth:`Robot._push_torque`).
    """
    nu, nx = G.shape
    for i in range(nu):
        acc = u_ff[i]
        for j in range(nx):
            acc += G[i, j] * (x[j] - x_nom[j])
        u[i] = min(max(acc, -u_max[i]), u_max[i])
    _torque_kernel(x[: x.size // 2], u, p, r, chain, link, tau)


@numba.njit(cache=True)
def _advance_kernel(
    x: np.ndarray,
    a: np.ndarray,
    p: float,
    u: np.ndarray,
    segments: np.ndarray,
    consts: np.ndarray,
    x_next: np.ndarray,
    f: np.ndarray,
) -> float:
    """A forward-pass knot after ABA: eq. (2) into x_next, the ankle force into f.

    ``f = (m a_com,x - p, m a_com,z + m g)`` [N], the rate of the linear momentum
    ``m a_com`` in closed form from the accelerations ``a`` (nv,) [rad/s^2]
    (:func:`rt_balance.robot._momentum_rate`, ``segments`` (nq, 2) [kg m] as
    there); returns the worst foot row plus its margin.
    """
    _euler_state_kernel(x, a, consts[0], x_next)
    n = a.shape[0]
    fx, fz = _momentum_rate(x[:n], x[n:], a, segments)
    fx -= p
    fz += consts[2]
    f[0], f[1] = fx, fz
    moment = u[0] - consts[3] * fx
    return max(moment - consts[4] * fz, consts[5] * fz - moment, consts[7] - fz) + consts[6]


@numba.njit(cache=True)
def _cost_terms_kernel(
    dx: np.ndarray,
    us: np.ndarray,
    Q2: np.ndarray,
    R2: np.ndarray,
    excess: np.ndarray,
    cz: np.ndarray,
    mu_foot: float,
    comb: np.ndarray,
    force_zz: np.ndarray,
    grad: np.ndarray,
    curv: np.ndarray,
    La: np.ndarray,
) -> None:
    """:meth:`_Ddp.cost_terms` into ``La`` (N, 1+nz, 1+nz), knot by knot.

    ``l = dx'Q2 dx / 2 + u'R2 u / 2`` (``dx`` (N+1, nx) from the targets, ``us``
    (N, nu)), the foot rows' ``excess`` (N, 3) penalised by ``mu_foot`` along
    their Jacobians ``cz`` (N, 3, nz), their curvature (the weights ``comb``
    (N, 2) of the force's ``force_zz`` (N, 2, nz, nz); no rows for the
    Gauss-Newton expansion), and the state box's ``grad``, ``curv`` (N, nx)
    (row k for x_{k+1}) on knots 1..N-1.
    """
    N, nu = us.shape
    nx = dx.shape[1]
    nz = nx + nu
    second = comb.shape[0] > 0
    for k in range(N):
        L = La[k]
        L[:, :] = 0.0
        for i in range(nx):
            acc = 0.0
            for j in range(nx):
                acc += Q2[i, j] * dx[k, j]
                L[1 + i, 1 + j] = Q2[i, j]
            L[1 + i, 0] = acc
        for i in range(nu):
            acc = 0.0
            for j in range(nu):
                acc += R2[i, j] * us[k, j]
                L[1 + nx + i, 1 + nx + j] = R2[i, j]
            L[1 + nx + i, 0] = acc
        for r in range(3):
            e = excess[k, r]
            if e > 0.0:
                for a in range(nz):
                    L[1 + a, 0] += mu_foot * e * cz[k, r, a]
                    for b in range(nz):
                        L[1 + a, 1 + b] += mu_foot * cz[k, r, a] * cz[k, r, b]
        if second:
            for a in range(nz):
                for b in range(nz):
                    L[1 + a, 1 + b] += comb[k, 0] * force_zz[k, 0, a, b] + (
                        comb[k, 1] * force_zz[k, 1, a, b]
                    )
        if k > 0:
            for i in range(nx):
                L[1 + i, 0] += grad[k - 1, i]
                L[1 + i, 1 + i] += curv[k - 1, i]
        for a in range(nz):
            L[0, 1 + a] = L[1 + a, 0]


@numba.njit(cache=True)
def _second_order_kernel(
    redo: np.ndarray, N: int, dx: np.ndarray, du: np.ndarray, h: float, out: np.ndarray
) -> None:
    """Second derivatives (.., m, nz, nz) into ``out`` at the knots ``redo`` (n,).

    From forward differences of the Jacobians ``dx`` (.., m, nx) and ``du``
    (.., m, nu): row ``k`` holds knot k's, row ``N + j n + i`` those of knot
    ``redo[i]`` with ``x_j`` moved by ``h``. The x-x blocks are symmetrised, the
    u-x blocks are the x-u ones transposed, the u-u blocks zero (the functions
    are affine in u).
    """
    n, m, nx = redo.size, dx.shape[1], dx.shape[2]
    nz = nx + du.shape[2]
    for i in range(n):
        k = redo[i]
        for j in range(nx):
            row = N + j * n + i
            for c in range(m):
                for a in range(nx):
                    out[k, c, a, j] = (dx[row, c, a] - dx[k, c, a]) / h
                for b in range(nx, nz):
                    out[k, c, b, j] = (du[row, c, b - nx] - du[k, c, b - nx]) / h
        for c in range(m):
            for a in range(nx):
                for b in range(a + 1, nx):
                    mean = 0.5 * (out[k, c, a, b] + out[k, c, b, a])
                    out[k, c, a, b] = out[k, c, b, a] = mean
                for b in range(nx, nz):
                    out[k, c, a, b] = out[k, c, b, a]
            for a in range(nx, nz):
                for b in range(nx, nz):
                    out[k, c, a, b] = 0.0


@numba.njit(cache=True)
def _knot_kernel(
    k: int,
    a: np.ndarray,
    command_next: bool,
    xs: np.ndarray,
    us: np.ndarray,
    force: np.ndarray,
    u_ff: np.ndarray,
    G: np.ndarray,
    x_nom: np.ndarray,
    u_max: np.ndarray,
    push: np.ndarray,
    chain: np.ndarray,
    link: int,
    tau: np.ndarray,
    segments: np.ndarray,
    consts: np.ndarray,
) -> float:
    """Knot k of the forward pass after ABA (``a`` (nv,)): :func:`_advance_kernel`, then the next.

    Writes ``xs[k + 1]`` and ``force[k]``; then, when the foot rows hold or
    ``command_next``, the feedback law of knot k + 1 (:func:`_command_kernel`)
    into ``us[k + 1]`` and ``tau``. Returns the worst foot row plus its margin.
    """
    worst = _advance_kernel(xs[k], a, push[k, 0], us[k], segments, consts, xs[k + 1], force[k])
    j = k + 1
    if (not worst > 0.0 or command_next) and j < us.shape[0]:
        _command_kernel(
            xs[j], u_ff[j], G[j], x_nom[j], u_max, push[j, 0], push[j, 1], chain, link, us[j], tau
        )
    return worst


@numba.njit(cache=True)
def _project_kernel(
    minv: np.ndarray,
    jcom: np.ndarray,
    u: np.ndarray,
    tau: np.ndarray,
    f: np.ndarray,
    H: np.ndarray,
    H_inv: np.ndarray,
    u_max: np.ndarray,
    consts: np.ndarray,
) -> bool:
    """:meth:`_Step.project` from ``M^-1`` (upper triangle, Pinocchio's) and ``J_com`` (3, nv).

    The foot rows ``c(u + du) = c + c_u du`` with ``c_u`` from the force's slope
    ``D = m J_com,xz M^-1`` (2, nu), the box ``|u + du| <= u_max``; the QP
    ``min du'H du / 2`` over them starts from the worst row as its working set.
    """
    nu = u.size
    h, toe, heel, margin = consts[3], consts[4], consts[5], consts[6]
    A = np.zeros((2 * nu + 3, nu))
    b = np.empty(2 * nu + 3)
    for j in range(nu):
        A[j, j] = 1.0
        A[nu + j, j] = -1.0
        b[j] = u_max[j] - u[j]
        b[nu + j] = u_max[j] + u[j]
        dfx, dfz = 0.0, 0.0
        for i in range(nu):
            m_ij = minv[min(i, j), max(i, j)]
            dfx += jcom[0, i] * m_ij
            dfz += jcom[2, i] * m_ij
        dfx *= consts[1]
        dfz *= consts[1]
        moment = (1.0 if j == 0 else 0.0) - h * dfx
        A[2 * nu, j] = moment - toe * dfz
        A[2 * nu + 1, j] = heel * dfz - moment
        A[2 * nu + 2, j] = -dfz
    moment = u[0] - h * f[0]
    c = np.array(
        [moment - toe * f[1] + margin, heel * f[1] - moment + margin, consts[7] - f[1] + margin]
    )
    b[2 * nu :] = -c
    guess = np.array([2 * nu + int(np.argmax(c))])
    dx, active, lam = np.empty(nu), np.empty(nu, dtype=np.intp), np.empty(nu)
    if qp_kernel(H, H_inv, np.zeros(nu), A, b, guess, 1, dx, active, lam) < 0:
        return False
    for j in range(nu):
        step = min(max(u[j] + dx[j], -u_max[j]), u_max[j]) - u[j]
        u[j] += step
        tau[j] += step
    return True


def _phr(g: np.ndarray, lam: np.ndarray, mu: float) -> float:
    """Sum of the PHR augmented-Lagrangian terms of rows g <= 0."""
    return float(((np.maximum(lam + mu * g, 0.0) ** 2 - lam**2) / (2.0 * mu)).sum())


def policy_rollout(
    problem: Problem, xs: np.ndarray, us: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A trajectory's neighbouring-optimal control (eq. 4) run on another problem.

    ``u = us[k] - K[k] (x - xs[k])`` from the problem's x0 under its push, clipped
    to the torque box and, where the foot rows of the problem then fail at the
    rolled-out state, moved to the nearest torques (Euclidean norm) meeting them,
    as the DDP's forward pass does; after a knot where no torque meets them, only
    clipped.

    Args:
        problem: The problem to run on (x0, push, limits).
        xs: (N+1, nx) states [rad, rad/s]. us: (N, nu) torques [N m].
        K: (N, nu, nx) gains.

    Returns:
        (xs, us, force): the states (N+1, nx), torques (N, nu) and ankle forces
        (N, 2) [N] of the rollout; None when it diverges.
    """
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:], ddp.us[:], ddp.G[:] = xs, us, -np.asarray(K)
    ddp.kff[:] = 0.0
    return ddp.rollout(0.0)


def _check_initial(
    problem: Problem,
    us_init: np.ndarray | None,
    xs_init: np.ndarray | None,
    K_init: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Shapes and finiteness of the initial guess; returns (us, xs, K)."""
    robot, N = problem.robot, problem.N
    shapes = {
        "us_init": (N, robot.nu),
        "xs_init": (N + 1, robot.nx),
        "K_init": (N, robot.nu, robot.nx),
    }
    given = {"us_init": us_init, "xs_init": xs_init, "K_init": K_init}
    out = {}
    for name, value in given.items():
        if value is None:
            out[name] = None
            continue
        arr = np.array(value, dtype=float)
        if arr.shape != shapes[name] or not np.all(np.isfinite(arr)):
            raise ValueError(
                f"{name} must be a finite array of shape {shapes[name]}, got {arr.shape}."
            )
        out[name] = arr
    if out["K_init"] is not None and out["xs_init"] is None:
        raise ValueError("K_init needs xs_init: the gains act on x - xs_init[k].")
    us = out["us_init"]
    if us is None:
        us = lqr_guess(problem) if out["xs_init"] is None else problem.u_d[:N].copy()
    return np.clip(us, -problem.u_max, problem.u_max), out["xs_init"], out["K_init"]


def solve_ddp(
    problem: Problem,
    us_init: np.ndarray | None = None,
    xs_init: np.ndarray | None = None,
    K_init: np.ndarray | None = None,
    *,
    max_iter: int = 100,
    tol: float = 1e-12,
    settings: DdpSettings | None = None,
    multipliers: dict[str, np.ndarray | float] | None = None,
) -> TrajectoryResult:
    """Control-limited DDP with an augmented Lagrangian for the state and foot limits.

    The start is the rollout of ``u = us_init[k] - K_init[k] (x - xs_init[k])``
    (eq. 4, clipped to the torque box) from the problem's x0 under its push; with
    only ``us_init`` it is rolled out open loop; with nothing, the LQR rollout of
    :func:`lqr_guess`.

    Args:
        problem: The problem (x0, push profile, cost, limits).
        us_init: (N, nu) torques [N m]. xs_init: (N+1, nx) states the gains act
            about (default: the open-loop rollout). K_init: (N, nu, nx) gains.
        max_iter: Most DDP iterations (backward + forward pass), over all outer
            multiplier updates.
        tol: Convergence: the model's expected merit reduction below
            ``tol (1 + |merit|)``.
        settings: Tolerances and schedules.
        multipliers: The augmented-Lagrangian state of a neighbouring solution
            (``TrajectoryResult.multipliers``); the outer loop starts from its
            multipliers instead of zero (the penalties restart from the settings).

    Returns:
        The result: xs (N+1, nx), us (N, nu), K (N, nu, nx) with
        ``u = us[k] - K[k] (x - xs[k])``, status FEASIBLE only when every limit is
        met (foot rows to ``foot_tol``, the state box to ``state_tol``).

    Raises:
        ValueError: An initial guess of the wrong shape or not finite, or a
            problem with :attr:`Problem.held_rows` (the DDP's knot QPs hold the
            foot rows at the knots only).
    """
    start = time.perf_counter()
    settings = settings or DdpSettings()
    if max_iter < 1 or not tol > 0.0:
        raise ValueError(f"max_iter must be >= 1 and tol > 0, got {max_iter} and {tol}.")
    if problem.held_rows:
        raise ValueError("the DDP does not enforce the held rows; solve_sqp does.")
    us0, xs0, K0 = _check_initial(problem, us_init, xs_init, K_init)
    ddp = _Ddp(problem, settings)
    if multipliers is not None and np.shape(multipliers["lam_foot"]) == ddp.lam_foot.shape:
        ddp.lam_foot = np.array(multipliers["lam_foot"], dtype=float)
        ddp.lam_up = np.array(multipliers["lam_up"], dtype=float)
        ddp.lam_lo = np.array(multipliers["lam_lo"], dtype=float)
    ddp.us[:] = us0
    ddp.xs[:] = problem.x0 if xs0 is None else xs0
    ddp.G[:] = 0.0 if K0 is None else -K0
    ddp.kff[:] = 0.0
    first = ddp.rollout(0.0)
    if first is None:
        ddp.G[:] = 0.0
        first = ddp.rollout(0.0)
    if first is None:
        return _result(
            ddp,
            Status.NUMERICAL_FAILURE,
            0,
            start,
            "the initial guess diverges: its rollout leaves every bound on the state.",
        )
    ddp.xs[:], ddp.us[:], ddp.force[:] = first
    ddp.G[:] = 0.0
    status, message, iterations = _iterate(ddp, max_iter, tol)
    return _result(ddp, status, iterations, start, message)


def _iterate(ddp: _Ddp, max_iter: int, tol: float) -> tuple[Status, str, int]:
    """Outer multiplier updates around inner DDP iterations; (status, message, iterations)."""
    s = ddp.s
    iterations = 0
    _, merit = ddp.merit(ddp.xs, ddp.us, ddp.force)
    previous = math.inf
    exact = s.switch >= math.inf
    for outer in range(s.max_outer):
        converged = False
        fresh = False
        while iterations < max_iter:
            iterations += 1
            ddp.linearise(second_order=exact, reuse=0.0 if fresh else None)
            step = _iteration(ddp, merit, tol)
            if step is None:
                return (
                    Status.NUMERICAL_FAILURE,
                    f"the regularisation reached {s.reg_max:g} without an acceptable step "
                    f"(iteration {iterations}).",
                    iterations,
                )
            merit, expected = step
            scale = 1.0 + abs(merit)
            if expected <= tol * scale and exact:
                if not ddp.second_order_fresh:
                    _fresh_gains(ddp)
                converged = True
                break
            if expected <= s.inner_tol * scale:
                foot, state = ddp.violations()
                if foot > s.foot_tol or state > s.state_tol:
                    break  # near the inner optimum but off the limits: update multipliers.
            exact = exact or expected <= s.switch * scale
            # Near the optimum every knot that moved gets its second derivatives
            # again: the last passes, and the gains they leave, are exact.
            fresh = exact and expected <= s.inner_tol * scale
            if iterations == s.hopeless_after:
                worst = max(ddp.violations())
                if worst > s.hopeless_violation:
                    return (
                        Status.INFEASIBLE,
                        f"the limits look out of reach: still off by {worst:.2e} after "
                        f"{iterations} iterations.",
                        iterations,
                    )
        foot, state = ddp.violations()
        log.debug(
            "DDP outer %d: %d iterations, merit %.6g, foot %.2e, state %.2e, mu %.1e/%.1e",
            outer,
            iterations,
            merit,
            foot,
            state,
            ddp.mu_foot,
            ddp.mu_state,
        )
        met = foot <= s.foot_tol and state <= s.state_tol
        if converged and met:
            return Status.FEASIBLE, f"converged in {iterations} iterations.", iterations
        if iterations >= max_iter:
            return (
                Status.MAX_ITERATIONS,
                f"stopped after {iterations} iterations: foot rows off by {foot:.2e}, "
                f"state limits by {state:.2e}.",
                iterations,
            )
        worst = max(foot / s.foot_tol, state / s.state_tol)
        if worst > 0.25 * previous:
            if max(ddp.mu_foot, ddp.mu_state) >= s.mu_max:
                return (
                    Status.INFEASIBLE,
                    f"the limits cannot be met: with penalties at {s.mu_max:g} the foot rows "
                    f"stay off by {foot:.2e} and the state limits by {state:.2e}.",
                    iterations,
                )
            if foot > s.foot_tol:
                ddp.mu_foot *= 10.0
            if state > s.state_tol:
                ddp.mu_state *= 10.0
        previous = worst
        ddp.update_multipliers()
        _, merit = ddp.merit(ddp.xs, ddp.us, ddp.force)
    return (
        Status.MAX_ITERATIONS,
        f"no convergence after {s.max_outer} multiplier updates.",
        iterations,
    )


def gains_at(
    problem: Problem,
    xs: np.ndarray,
    us: np.ndarray,
    multipliers: dict[str, np.ndarray | float],
    settings: DdpSettings | None = None,
) -> np.ndarray | None:
    """The DDP's feedback gains of eq. (5) along a given trajectory of ``problem``.

    One backward pass at the nominal ``xs`` (N+1, nx), ``us`` (N, nu), every
    knot's second derivatives computed there, as the DDP's own last pass makes
    them (:func:`_fresh_gains`), for a trajectory the DDP did not converge to
    (the SQP's with the held rows from a DDP optimum). The augmented
    Lagrangian's state comes from ``multipliers``, a neighbouring DDP
    solution's (:attr:`TrajectoryResult.multipliers`), and so do the knot QPs'
    foot-row multipliers, but only on the rows at their bound along this
    trajectory (to the DDP's ``foot_tol``): the pass weights the rows with a
    multiplier across ``Q_uu``, which leaves the gains as they are on a row it
    keeps active and changes them on one with slack (at the held plan of 45 N
    at the head, the optimum's multipliers on rows with 0.005-1.9 N m of
    slack moved the gains by a third).

    Returns:
        (N, nu, nx) gains, ``u = us[k] - K[k] (x - xs[k])``; None when the pass
        fails or they are not finite.
    """
    ddp = _Ddp(problem, settings or DdpSettings())
    ddp.xs[:], ddp.us[:] = xs, us
    ddp.lam_up[:], ddp.lam_lo[:] = multipliers["lam_up"], multipliers["lam_lo"]
    ddp.mu_foot, ddp.mu_state = float(multipliers["mu_foot"]), float(multipliers["mu_state"])
    ddp.linearise(second_order=True, reuse=0.0)
    at_bound = ddp.foot_rows(ddp.us, ddp.force) >= -ddp.s.foot_tol
    ddp.lam_foot[:] = np.where(at_bound, multipliers["lam_foot"], 0.0)
    try:
        ddp.backward(*ddp.cost_terms())
    except (_NotPositiveDefiniteError, np.linalg.LinAlgError) as err:
        log.debug("gains_at: the backward pass failed (%s)", err)
        return None
    gains = -ddp.G
    return gains if np.all(np.isfinite(gains)) else None


def _fresh_gains(ddp: _Ddp) -> None:
    """The converged nominal's gains from every knot's second derivatives computed at it.

    The last pass used those of knots within ``DdpSettings.reuse`` of their
    point, which leaves the gains of the knots just after the onset off by up
    to 15 % of their size; the nominal stays, and one backward pass with the
    moved knots' second derivatives computed again gives its gains. Should that
    pass fail, the last pass's gains and multipliers stay.
    """
    G, lam_foot = ddp.G.copy(), ddp.lam_foot.copy()
    ddp.linearise(second_order=True, reuse=0.0)
    try:
        ddp.backward(*ddp.cost_terms())
    except (_NotPositiveDefiniteError, np.linalg.LinAlgError) as err:
        log.debug("DDP: the gains' backward pass failed (%s); the last pass's stay", err)
        ddp.G[:], ddp.lam_foot[:] = G, lam_foot


def _iteration(ddp: _Ddp, merit: float, tol: float) -> tuple[float, float] | None:
    """One backward pass and line search.

    Returns:
        (merit after the step, the model's expected reduction for a full step),
        with no step taken when that reduction is below ``tol (1 + |merit|)``;
        None when no regularisation up to ``reg_max`` gives an acceptable step.
    """
    s = ddp.s
    while ddp.reg <= s.reg_max:
        try:
            dV1, dV2 = ddp.backward(*ddp.cost_terms())
        except (_NotPositiveDefiniteError, np.linalg.LinAlgError) as err:
            log.debug("DDP backward pass failed (%s); regularisation %.1e", err, ddp.reg)
            ddp.reg = max(10.0 * ddp.reg, s.reg_fail)
            continue
        full = -(dV1 + dV2)
        if full <= tol * (1.0 + abs(merit)):
            return merit, full
        for alpha in _ALPHAS:
            trial = ddp.rollout(float(alpha))
            if trial is None:
                continue
            _, trial_merit = ddp.merit(*trial)
            expected = -(alpha * dV1 + alpha**2 * dV2)
            log.debug(
                "alpha %.3g: expected %.3e, actual %.3e, reg %.1e",
                alpha,
                expected,
                merit - trial_merit,
                ddp.reg,
            )
            if merit - trial_merit >= 0.1 * expected:
                ddp.xs[:], ddp.us[:], ddp.force[:] = trial
                ddp.reg = max(ddp.reg / 10.0, s.reg_min)
                return trial_merit, full
        ddp.reg = max(10.0 * ddp.reg, s.reg_fail)
    return None


def _result(
    ddp: _Ddp, status: Status, iterations: int, start: float, message: str
) -> TrajectoryResult:
    """The result object; a non-finite trajectory is never returned as such."""
    pb = ddp.pb
    # xs and us come from guarded rollouts and are finite; a failed backward pass
    # may have left non-finite gains behind.
    xs, us, K = ddp.xs.copy(), ddp.us.copy(), -ddp.G
    if not np.all(np.isfinite(K)):
        K = np.zeros_like(K)
        status = Status.NUMERICAL_FAILURE
        message = "left no finite gains; " + message
    violation = pb.violation(xs, us)
    cost = pb.total_cost(xs, us)
    solve_time = time.perf_counter() - start
    log.info("DDP %s: %s cost %.6g, %.3f s", status, message, cost, solve_time)
    return TrajectoryResult(
        xs=xs,
        us=us,
        K=K.copy(),
        cost=cost,
        status=status,
        iterations=iterations,
        solve_time=solve_time,
        message=f"DDP {message}",
        push=np.array(pb.push),
        x_d=np.array(pb.x_d),
        violation=violation,
        solver="ddp",
        multipliers={
            "lam_foot": ddp.lam_foot.copy(),
            "lam_up": ddp.lam_up.copy(),
            "lam_lo": ddp.lam_lo.copy(),
            "mu_foot": ddp.mu_foot,
            "mu_state": ddp.mu_state,
        },
    )
