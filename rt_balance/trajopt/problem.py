"""The optimal-control problem both trajectory optimisers solve, and their result.

Notation (N knots of T seconds, the robot's sizes nx, nu)::

    minimise    sum_k L(x_k, u_k; x_d,k) + V_N(x_N)              eq. (1), cost.py
    subject to  x_{k+1} = f(x_k, u_k, p_k, r_k),  x_0 given      eq. (2)
                -u_max <= u_k <= u_max                           torque box
                q_lower <= q_k <= q_upper, |v_k| <= v_max         k = 1..N
                (heel + m) f_z <= tau_a - h f_x <= (toe - m) f_z,  f_z >= f_min   foot flat

The foot rows are the path constraints :meth:`Problem.path` evaluates at each
knot (x_k, u_k, push_k), written ``c(x, u) <= 0``; they are the same limits the
torque QP enforces at run time, so every optimal trajectory can be executed.

The robot holds u_k for the whole step while its state moves to x_{k+1}, and
the centre of pressure moves with it: at the knots only, the rows let a plan
put it on the toe at x_k and past it by the step's end (by 8-22 mm on the
paper's robot's optima for 55-66 N at the head; on the three-link human the
optimal controller tilts the foot within its first step from 45 N on). With
``held_rows`` the same rows hold at the end of each held step too,
``c(x_{k+1}, u_k) <= 0`` under push_k (:meth:`Problem.held_foot`), so both
ends of each held step keep the foot flat (the simulated robot's fall test
looks every 1 ms along the step as well; the SQP enforces these rows, the DDP
does not yet).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from rt_balance.cost import Cost, lqr
from rt_balance.robot import Equilibrium, Robot

__all__ = ["COP_MARGIN", "F_Z_MIN", "PathConstraints", "Problem", "Status", "TrajectoryResult"]

F_Z_MIN = 1.0
"""Least vertical ankle force [N] kept in the path constraints (``f_z > 0``)."""

COP_MARGIN = 0.0
"""Default distance [m] an optimal trajectory keeps its centre of pressure from each
sole edge. Zero: the plans may use the whole sole, as in the paper; the run-time
torque QP keeps its own small margin and corrects for the drift over a step.
(Tried: 2 to 5 mm here made the 42 N head push much harder for the DDP to
converge; a margin is left as an option of Problem.build.)"""

DEFAULT_HORIZON = 300
"""Default number of knots: 3 s at 100 Hz, long enough for a push to settle."""


class Status(StrEnum):
    """How an optimisation ended."""

    FEASIBLE = "feasible"
    """Converged, every constraint met to the solver's tolerance."""
    INFEASIBLE = "infeasible"
    """No trajectory meets the constraints (the robot cannot recover)."""
    MAX_ITERATIONS = "max_iterations"
    """Stopped at the iteration limit before converging."""
    NUMERICAL_FAILURE = "numerical_failure"
    """A non-finite value or a failed factorisation the solver could not recover from."""


@dataclass(frozen=True)
class PathConstraints:
    """Foot constraints ``c(x, u) <= 0`` at one knot and their Jacobians.

    Rows: toe (``tau_a - h f_x - toe' f_z``), heel (``heel' f_z - tau_a + h f_x``),
    lift (``f_min - f_z``), with ``toe'``, ``heel'`` the sole edges less the CoP
    margin (:attr:`Problem.toe`, :attr:`Problem.heel`).

    Attributes:
        c: (3,) values [N m, N m, N]. cx: (3, nx). cu: (3, nu).
    """

    c: np.ndarray
    cx: np.ndarray
    cu: np.ndarray


@dataclass
class Problem:
    """One balance problem: start state, push over time, criterion and limits.

    Build it with :meth:`build`. Arrays are read-only once built.

    Attributes:
        robot: The model.
        x0: (nx,) initial state.
        push: (N, 2) push ``(p_k, r_k)`` held over step k [N, m].
        cost: The criterion of eq. (1).
        x_d: (N+1, nx) target of each knot: the equilibrium of that step's push
            (the last knot takes the last push's).
        u_d: (N+1, nu) torques that hold each target.
        P: (nx, nx) terminal weight, the LQR value at the last target.
        x_lower, x_upper: (nx,) state box (the joint limits tightened by
            ``angle_margin``, the velocity limits). u_max: (nu,) torque box.
        cop_margin: CoP margin from each sole edge [m] (:data:`COP_MARGIN`).
        angle_margin: Margin kept from each joint-angle limit [rad]. A trajectory
            that rides a limit cannot be tracked on the robot without leaving it:
            the 50 N head-push optimum bends the hip to within 1e-4 rad of its
            limit, and the library controller following it on the 1 kHz plant
            passes the limit by a few milliradians.
        held_rows: The foot rows hold at the end of each held step too,
            ``c(x_{k+1}, u_k) <= 0`` (module docstring).
    """

    robot: Robot
    x0: np.ndarray
    push: np.ndarray
    cost: Cost
    x_d: np.ndarray
    u_d: np.ndarray
    P: np.ndarray
    cop_margin: float = COP_MARGIN
    angle_margin: float = 0.0
    held_rows: bool = False
    x_lower: np.ndarray = field(init=False)
    x_upper: np.ndarray = field(init=False)
    u_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        r = self.robot
        self.x_lower = np.concatenate((r.q_lower, -r.v_max))
        self.x_upper = np.concatenate((r.q_upper, r.v_max))
        self.u_max = r.u_max.copy()
        if not 0.0 <= self.cop_margin < 0.5 * (r.foot.toe - r.foot.heel):
            raise ValueError(f"cop_margin {self.cop_margin} m must lie inside half the sole.")
        if not 0.0 <= self.angle_margin < 0.5 * float(np.min(r.q_upper - r.q_lower)):
            raise ValueError(
                f"angle_margin {self.angle_margin} rad must lie inside half of every joint range."
            )
        self.x_lower[: r.nq] += self.angle_margin
        self.x_upper[: r.nq] -= self.angle_margin

    @property
    def toe(self) -> float:
        """Foremost CoP the trajectory may use, relative to the ankle [m]."""
        return self.robot.foot.toe - self.cop_margin

    @property
    def heel(self) -> float:
        """Hindmost CoP the trajectory may use, relative to the ankle [m]."""
        return self.robot.foot.heel + self.cop_margin

    @classmethod
    def build(
        cls,
        robot: Robot,
        x0: np.ndarray,
        push: tuple[float, float] | np.ndarray = (0.0, 0.0),
        horizon: int = DEFAULT_HORIZON,
        cost: Cost | None = None,
        cop_margin: float = COP_MARGIN,
        angle_margin: float = 0.0,
        held_rows: bool = False,
    ) -> Problem:
        """Set up the problem, checking its input.

        Args:
            robot: The model.
            x0: (nx,) initial state.
            push: ``(p, r)`` held constant, or an (N, 2) profile (then ``horizon``
                is its length).
            horizon: Number of knots N for a constant push.
            cost: The criterion (default: the paper's, Q = I, R = I).
            cop_margin: CoP margin from each sole edge [m].
            angle_margin: Margin from each joint-angle limit [rad].
            held_rows: The foot rows at the end of each held step too.

        Raises:
            ValueError: A shape, a non-finite value or a push off the link.
        """
        x0 = np.array(x0, dtype=float)
        if x0.shape != (robot.nx,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be a finite ({robot.nx},) state, got {x0}.")
        profile = np.array(push, dtype=float)
        if profile.shape == (2,):
            if horizon < 1:
                raise ValueError(f"horizon must be at least 1 knot, got {horizon}.")
            profile = np.tile(profile, (horizon, 1))
        if profile.ndim != 2 or profile.shape[1] != 2 or profile.shape[0] < 1:
            raise ValueError(
                f"push must be (p, r) or an (N, 2) profile, got shape {profile.shape}."
            )
        cost = cost or Cost.paper(robot)
        cache: dict[tuple[float, float], Equilibrium] = {}
        x_d, u_d = [], []
        for p, r in [*profile, profile[-1]]:
            key = (float(p), float(r))
            if key not in cache:
                robot.check_push(*key)
                cache[key] = robot.equilibrium(*key)
            x_d.append(cache[key].x)
            u_d.append(cache[key].u)
        p_last, r_last = profile[-1]
        P = lqr(robot, cache[(float(p_last), float(r_last))], cost).P
        problem = cls(
            robot,
            x0,
            profile,
            cost,
            np.array(x_d),
            np.array(u_d),
            P,
            cop_margin,
            angle_margin,
            held_rows,
        )
        for a in (problem.x0, problem.push, problem.x_d, problem.u_d, problem.P):
            a.flags.writeable = False
        return problem

    @property
    def N(self) -> int:
        """Number of knots (control steps)."""
        return self.push.shape[0]

    def total_cost(self, xs: np.ndarray, us: np.ndarray) -> float:
        """Total cost of a trajectory, xs (N+1, nx), us (N, nu): eq. (1) plus V_N."""
        return self.cost.total(xs, us, self.x_d, self.P)

    def rollout(self, us: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """States (N+1, nx) from applying the torques us (N, nu) open loop."""
        xs = np.empty((self.N + 1, self.robot.nx))
        xs[0] = self.x0 if x0 is None else x0
        for k in range(self.N):
            xs[k + 1] = self.robot.step(xs[k], us[k], *self.push[k])
        return xs

    def foot_values(self, us: np.ndarray, force: np.ndarray) -> np.ndarray:
        """Foot rows ``c`` (..., 3) from torques us (..., nu) and ankle forces (..., 2).

        ``c = (m - toe' f_z, heel' f_z - m, f_min - f_z)`` with the moment
        ``m = tau_a - h f_x`` about the sole (the ankle torque is ``u[0]``).
        """
        moment = us[..., 0] - self.robot.foot.ankle_height * force[..., 0]
        fz = force[..., 1]
        return np.stack((moment - self.toe * fz, self.heel * fz - moment, F_Z_MIN - fz), axis=-1)

    def foot_jacobians(
        self, force_x: np.ndarray, force_u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians (cx (..., 3, nx), cu (..., 3, nu)) of :meth:`foot_values`.

        Args:
            force_x: (..., 2, nx), force_u: (..., 2, nu) the ankle force's Jacobians.
        """
        h = self.robot.foot.ankle_height
        out = []
        for d, torque in ((force_x, None), (force_u, 0)):
            moment = -h * d[..., 0, :]
            if torque is not None:
                moment[..., torque] += 1.0
            fz = d[..., 1, :]
            out.append(np.stack((moment - self.toe * fz, self.heel * fz - moment, -fz), axis=-2))
        return out[0], out[1]

    def path(self, k: int, x: np.ndarray, u: np.ndarray) -> PathConstraints:
        """Foot constraints ``c <= 0`` at knot k and their Jacobians."""
        p, r = self.push[k]
        d = self.robot.ankle_force_derivatives(x, u, p, r)
        cx, cu = self.foot_jacobians(d.dx, d.du)
        return PathConstraints(self.foot_values(u, d.f), cx, cu)

    def held_foot(self, xs: np.ndarray, us: np.ndarray) -> PathConstraints:
        """The foot rows at the end of each held step, ``c(x_{k+1}, u_k)`` under push_k.

        From xs (N+1, nx) and us (N, nu): ``c`` (N, 3) [N m, N m, N] as
        :meth:`foot_values`, ``cx`` (N, 3, nx) over x_{k+1}, ``cu`` (N, 3, nu)
        over u_k.
        """
        d = self.robot.trajectory_derivatives(xs[1:], us, self.push)
        cx, cu = self.foot_jacobians(d.force_x, d.force_u)
        return PathConstraints(self.foot_values(us, d.force), cx, cu)

    def violation(self, xs: np.ndarray, us: np.ndarray) -> dict[str, float]:
        """Largest violation of each constraint family along a trajectory (0 when met).

        Keys: ``dynamics`` [state units], ``torque`` [N m], ``angle`` [rad],
        ``velocity`` [rad/s], ``foot`` [N m or N]; with :attr:`held_rows`,
        ``held_foot`` [N m or N] (the rows at the end of each held step).
        """
        nq = self.robot.nq
        d = self.robot.trajectory_derivatives(xs[: self.N], us, self.push)
        x_next, force = d.x_next, d.force
        dyn = float(np.abs(xs[1:] - x_next).max())
        torque = float(np.maximum(np.abs(us) - self.u_max, 0.0).max())
        over = np.maximum(xs[1:] - self.x_upper, self.x_lower - xs[1:]).clip(min=0.0)
        foot = float(self.foot_values(us, force).max())
        out = {
            "dynamics": dyn,
            "torque": torque,
            "angle": float(over[:, :nq].max()),
            "velocity": float(over[:, nq:].max()),
            "foot": max(foot, 0.0),
        }
        if self.held_rows:
            out["held_foot"] = max(float(self.held_foot(xs, us).c.max()), 0.0)
        return out


@dataclass
class TrajectoryResult:
    """An optimal trajectory with its neighbouring-optimal feedback.

    ``u = us[k] - K[k] (x - xs[k])`` is the local control law of eq. (4), with
    ``K[k] = -du_opt/dx`` of eq. (5).

    Attributes:
        xs: (N+1, nx) states. us: (N, nu) torques [N m]. K: (N, nu, nx) gains.
        cost: Total cost (eq. 1 plus the terminal value).
        status: How the solver ended.
        iterations: Iterations taken. solve_time: Wall time [s].
        message: One sentence on the outcome.
        push: (N, 2) the push profile solved for. x_d: (N+1, nx) the targets.
        violation: Largest violation per constraint family (see Problem.violation).
        solver: Which solver produced it ("sqp", "ddp"; "held" for
            :func:`rt_balance.trajopt.optimal.held_plan`'s: the SQP's trajectory
            with the DDP's gains along it).
        multipliers: The DDP's multipliers at the solution: ``lam_foot`` (N, 3) of
            the foot rows (its knot QPs'), ``lam_up``/``lam_lo`` (N, nx) of the
            state box on x_1..x_N and the penalties ``mu_foot``, ``mu_state`` (its
            augmented Lagrangian's), handed to a warm-started DDP of a neighbouring
            problem.
    """

    xs: np.ndarray
    us: np.ndarray
    K: np.ndarray
    cost: float
    status: Status
    iterations: int
    solve_time: float
    message: str
    push: np.ndarray
    x_d: np.ndarray
    violation: dict[str, float]
    solver: str
    multipliers: dict[str, np.ndarray | float] | None = None

    @property
    def feasible(self) -> bool:
        """True when the solver converged to a trajectory meeting every limit."""
        return self.status is Status.FEASIBLE
