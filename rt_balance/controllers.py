"""Balance controllers behind one protocol: the library controller and its baselines.

Every controller does, at step k (the timing of :mod:`rt_balance.plant`)::

    z(k) --> estimate (x_hat, p_hat, r_hat)      estimator with u(k-1), or the truth
         --> u_des                                the controller's law
         --> u(k) = TorqueQP(u_des at the estimate)   always finite, inside the limits

and keeps every signal of the step in :attr:`Controller.last` (a :class:`StepInfo`)
for the recording. The laws:

* :class:`BalanceController` (the paper's section V): library lookup of the
  trajectory for ``(p_hat, r_hat)`` (by default the blend of the two around
  ``p_hat``, or the paper's nearest one) and its closest knot ``x_bar`` under D'
  (or the next knot along it, see the class), then
  ``u_des = u_bar - K_bar (x_hat - x_bar)`` (eq. 7).
* :class:`LqrGainScheduling` (section VI's baseline): the LQR of the same
  criterion at the static equilibrium of the estimated push,
  ``u_des = u_eq - K (x_hat - x_eq)``, cached on a grid of pushes.
* :class:`PushToldLate` (the estimator's yardstick): the library controller on
  the true state, told the push only some steps after it began.
* :class:`OptimalController` (Fig. 17's yardstick): the optimal trajectory for
  the true push from the true state, followed with its neighbouring-optimal
  gains (eq. 4) and solved again whenever the push changes. It is the one
  controller that optimises on line; it imports the optimiser only when built.

``step`` never raises on bad sensor values: the EKF drops or gates them, and a
failing estimator keeps its last estimate. It never returns a non-finite torque
or one outside the limits: the torque QP sees to that.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from rt_balance.cost import Cost, Lqr, lqr
from rt_balance.library.store import STATE_WEIGHTS_ANGLE, STATE_WEIGHTS_VELOCITY
from rt_balance.plant import Truth
from rt_balance.robot import Robot
from rt_balance.torque_qp import QpResult, TorqueQP

__all__ = [
    "BalanceController",
    "Controller",
    "LqrGainScheduling",
    "OptimalController",
    "PushToldLate",
    "StepInfo",
    "TruthEstimate",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TruthEstimate:
    """The truth dressed as an estimate (for controllers given the true state).

    Same fields as the EKF's estimate: x (nx,), p, r, y (nx + 2,), P_diag (nx + 2,)
    zeros, nis nan, used (nz,) all True, nothing dropped, gated or reinitialised,
    no offset of f_z.
    """

    x: np.ndarray
    p: float
    r: float
    y: np.ndarray
    P_diag: np.ndarray
    nis: float = math.nan
    used: np.ndarray = field(default_factory=lambda: np.ones(0, dtype=bool))
    dropped: int = 0
    gated: int = 0
    outliers: int = 0
    reinitialised: bool = False
    resets: int = 0
    force_bias: float = 0.0


class StepInfo(NamedTuple):
    """Every signal of one control step, for the recording.

    A named tuple: one is made every step, in a seventh of a frozen
    dataclass's construction time (0.7 against 5.2 us here for its 21 fields).

    Attributes:
        k: Step index. z: (nz,) the measurement received.
        x_hat: (nx,) state estimate. P_diag: (nx + 2,) its covariance diagonal
            (with p and r). p_hat [N], r_hat [m]: push estimate.
        nis: Normalised innovation squared of the EKF update (nan with the truth).
        used: (nz,) which measurement components the EKF used.
        dropped: Measurement components the EKF dropped (non-finite, stuck).
        gated: Components its Mahalanobis gate rejected. reinitialised: it was reset.
        traj, knot: Library trajectory and knot chosen (-1 where there is none).
        x_bar: (nx,) the reference state. u_bar: (nu,) its torque [N m].
        u_des: (nu,) the law's torque before the QP [N m]. u: (nu,) the command.
        active: Limits the command sits on. qp_status: the QP's status.
        qp_fallback: The QP fell back to its projection.
        compute_time: Wall time of the whole step [s].
        force_bias: The estimator's offset of the measured ``f_z`` [N] (0 when
            it has none).
    """

    k: int
    z: np.ndarray
    x_hat: np.ndarray
    P_diag: np.ndarray
    p_hat: float
    r_hat: float
    nis: float
    used: np.ndarray
    dropped: int
    gated: int
    reinitialised: bool
    traj: int
    knot: int
    x_bar: np.ndarray
    u_bar: np.ndarray
    u_des: np.ndarray
    u: np.ndarray
    active: tuple[str, ...]
    qp_status: str
    qp_fallback: bool
    compute_time: float
    force_bias: float = 0.0


@runtime_checkable
class Controller(Protocol):
    """What the loop drives: one measurement in, one torque out, every 10 ms."""

    name: str
    last: StepInfo | None

    def reset(self) -> None:
        """Back to the start: estimator, warm starts and counters."""
        ...

    def step(self, z: np.ndarray, truth: Truth | None = None) -> np.ndarray:
        """The command u(k) (nu,) [N m] for the measurement z(k) (nz,)."""
        ...

    @property
    def estimate(self) -> Any:
        """The current estimate (``.x``, ``.p``, ``.r``)."""
        ...


class _Base:
    """Estimation, the torque QP and the step record shared by every controller.

    Args:
        robot: The model.
        use_truth: Take the state and push from the truth passed to :meth:`step`
            instead of estimating them with the EKF.
        estimator: An estimator with ``reset()`` and ``step(u_prev, z)`` (default:
            :class:`rt_balance.push_imm.PushImm`, the EKF of section V.B run as a
            bank over push locations with the model's Taylor prediction
            (:class:`rt_balance.push_imm.PushImmSettings`); the paper's single
            EKF, :class:`rt_balance.estimator.Ekf`, falls at the onset of the
            paper's pushes, see the README).
        qp: The torque QP (default: :class:`TorqueQP` of the robot).
    """

    name = "base"

    def __init__(
        self,
        robot: Robot,
        *,
        use_truth: bool = False,
        estimator: Any | None = None,
        qp: TorqueQP | None = None,
    ) -> None:
        self.robot = robot
        self.use_truth = bool(use_truth)
        if not self.use_truth and estimator is None:
            from rt_balance.push_imm import PushImm

            estimator = PushImm(robot)
        self.estimator = estimator
        self.qp = qp or TorqueQP(robot)
        self.nz = robot.nq + 2
        self.reset()

    def reset(self) -> None:
        """Back to the start: estimator, QP warm start, counters."""
        robot = self.robot
        self.k = 0
        self.u_prev = np.zeros(robot.nu)
        self.last: StepInfo | None = None
        self.estimator_failures = 0
        self.qp.reset()
        if self.estimator is not None:
            self.estimator.reset()
        r0 = robot.head if robot.push_link == robot.nq - 1 else 0.0
        self._estimate: Any = TruthEstimate(
            np.zeros(robot.nx),
            0.0,
            r0,
            np.concatenate((np.zeros(robot.nx), [0.0, r0])),
            np.zeros(robot.nx + 2),
            used=np.zeros(self.nz, dtype=bool),
        )
        self._reset_law()

    def _reset_law(self) -> None:
        """Reset the law's own state (subclasses)."""

    @property
    def estimate(self) -> Any:
        """The latest estimate: the EKF's (``x``, ``p``, ``r``, ``P_diag``, ...) or the truth."""
        return self._estimate

    @property
    def fallbacks(self) -> int:
        """Number of steps whose torque came from the QP's fallback."""
        return self.qp.fallbacks

    def step(self, z: np.ndarray, truth: Truth | None = None) -> np.ndarray:
        """The command u(k) for the measurement z(k) (see the module docstring).

        Raises:
            ValueError: ``use_truth`` was set and no truth was given (a wiring
                error, not a sensor fault).
        """
        t0 = time.perf_counter()
        z = np.asarray(z, dtype=float)
        if z.shape != (self.nz,):
            z = np.full(self.nz, math.nan)
        est = self._estimate_step(z, truth)
        x_hat, p_hat, r_hat = est.x, float(est.p), float(est.r)
        try:
            u_des, traj, knot, x_bar, u_bar = self._law(x_hat, p_hat, r_hat, truth)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            log.warning(
                "step %d: the control law failed (%s); holding the last torque", self.k, err
            )
            u_des, traj, knot = self.u_prev.copy(), -1, -1
            x_bar, u_bar = np.full(self.robot.nx, math.nan), np.full(self.robot.nu, math.nan)
        nq = self.robot.nq
        force_bias = float(getattr(est, "force_bias", 0.0))
        used = getattr(est, "used", None)
        if used is None:  # an estimator that does not say: the measured force is not trusted
            used, f_measured = np.ones(self.nz, dtype=bool), None
        else:
            used = np.asarray(used, dtype=bool)
            trusted = used.shape == (self.nz,) and all(used[nq:].tolist())
            f_measured = None
            if trusted:
                # An offset of f_z is the sensor's (the foot bears the model's
                # force) or the weight's (it bears the measured one): the QP
                # takes the smaller, the tighter for every foot row.
                f_measured = z[nq:].copy()
                f_measured[-1] -= max(force_bias, 0.0)
        covariance = None
        if self.qp.end_sigmas > 0.0 and not self.use_truth:
            covariance = getattr(self.estimator, "covariance", None)
        res: QpResult = self.qp.solve(
            u_des, x_hat, p_hat, r_hat, self.u_prev, f_measured, covariance
        )
        u = res.u
        self.last = StepInfo(
            self.k,
            z,
            np.array(x_hat, dtype=float),
            np.array(est.P_diag, dtype=float),
            p_hat,
            r_hat,
            float(getattr(est, "nis", math.nan)),
            used,
            int(getattr(est, "dropped", 0)),
            int(getattr(est, "gated", 0)),
            bool(getattr(est, "reinitialised", False)),
            traj,
            knot,
            x_bar,
            u_bar,
            u_des,
            u,
            res.active,
            res.status,
            res.fallback,
            time.perf_counter() - t0,
            force_bias,
        )
        self.u_prev = u
        self.k += 1
        return u.copy()

    def _estimate_step(self, z: np.ndarray, truth: Truth | None) -> Any:
        robot = self.robot
        if self.use_truth:
            if truth is None:
                raise ValueError(f"{self.name} was built with use_truth but given no truth.")
            x = np.asarray(truth.x, dtype=float)
            self._estimate = TruthEstimate(
                x,
                float(truth.p),
                float(truth.r),
                np.concatenate((x, [truth.p, truth.r])),
                np.zeros(robot.nx + 2),
                used=np.ones(self.nz, dtype=bool),
            )
            return self._estimate
        try:
            est = self.estimator.step(self.u_prev, z)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            self.estimator_failures += 1
            log.warning(
                "step %d: the estimator failed (%s); keeping its last estimate", self.k, err
            )
            return self._estimate
        if not math.isfinite(
            sum(np.asarray(est.x, dtype=float).tolist()) + float(est.p) + float(est.r)
        ):
            self.estimator_failures += 1
            return self._estimate
        self._estimate = est
        return est

    def _law(
        self, x_hat: np.ndarray, p_hat: float, r_hat: float, truth: Truth | None
    ) -> tuple[np.ndarray, int, int, np.ndarray, np.ndarray]:
        """The law's ``(u_des, traj, knot, x_bar, u_bar)`` at the estimate."""
        raise NotImplementedError


class BalanceController(_Base):
    """The paper's controller: EKF, library lookup, eq. (7), torque QP.

    The law (``law``):

    * ``"blend"`` (the default, beyond the paper): the library's two constant-push
      trajectories of the row around ``p_hat`` blended knot by knot with weight
      ``w = (p_hat - p_i) / (p_{i+1} - p_i)``
      (``TrajectoryLibrary.lookup(..., blend=True)``), then
      eq. (7) on the blend's closest knot. The optimal trajectory moves smoothly
      with the push; the blend follows it to first order between the library's
      pushes, where the nearest trajectory is off by its whole distance (Fig. 17:
      over the r = 0.353 m grid with the true state the mean excess over the
      optimal controller's cost falls from +266 % to +3.2 %, the worst from
      +2139 % to +12 %). Where two neighbours lie too far apart to blend the
      library switches between them as the paper does (with a hysteresis if
      asked, ``switch_band``).
    * ``"nearest"``: the paper's V.A, the trajectory of the control region holding
      ``(p_hat, r_hat)`` and its closest knot
      (:meth:`rt_balance.library.store.TrajectoryLibrary.lookup`).

    Knot continuity (beyond the paper, either law): while the lookup keeps the
    trajectory (or the blended pair) of the last step, the next knot along it
    (last + 1) is kept as ``x_bar`` when its D'-distance to ``x_hat`` is within
    ``continuity`` times that of the closest knot (plus 1e-4). In a fast
    recovery the knot closest in angle lags behind the motion (velocities weigh
    0.1 in D'), its torque is an earlier phase's, and the lag feeds on itself;
    following the trajectory in time keeps the phase. Seen on the 42 N head push
    with the true state: the closest state alone falls at 0.25 s, with
    continuity it recovers. ``continuity=None`` is the paper's closest state at
    every step.

    Switch hysteresis (beyond the paper, the blend law; off by default): where
    the library switches between two neighbours it does not blend (two
    strategies, such as its 40 and 46.25 N head pushes, switched at 42.5 N,
    where the deeper hip bend begins), ``switch_band > 0`` keeps the trajectory
    of the last step while ``p_hat`` lies within ``switch_band`` [N] of the
    switch on the other side (and between the pair's own pushes), so that an
    estimate wobbling by a newton about the truth does not change strategy back
    and forth. Measured with the default library and estimator (``python
    benchmarks/held_runs.py --switch-band 3``, seeds 0-79), 3 N against none:
    49.7 N at 0.353 m (the switch there is at 51.25 N) held on 29 of 80 seeds
    instead of 5, the edge set 130 of 480 runs instead of 106, the standard set
    543 of 640 instead of 541, the three-link human's set 142 of 168 as before.
    It is off because it costs a robot that is not its model: 1 % lighter under
    the 42 N head push, half a newton below the switch, whose estimate wanders
    to 46 N in the recovery, holds all of seeds 0-7 without it, 7 of them with 2
    or 3 N and 6 with 4 to 6 N (tests/test_closed_loop.py holds it on seed 0).

    Args:
        robot: The model. library: A :class:`rt_balance.library.store.TrajectoryLibrary`
            (``lookup(x_hat, p_hat, r_hat, blend=...)``, with ``keep=...,
            band=...`` too when ``switch_band`` is set, returning a
            :class:`rt_balance.library.store.Lookup`, and ``blended_knot(pair,
            weight, knot)`` returning ``knot, x, u, K``).
        use_truth: Use the true state and push instead of the EKF's.
        law: ``"blend"`` or ``"nearest"`` (see above).
        continuity: Factor of the knot-continuity rule, or None.
        switch_band: Half-width [N] of the switch hysteresis (see above).
        estimator, qp: As for every controller (see :class:`_Base`).
    """

    name = "library"
    LAWS = ("blend", "nearest")
    """The laws ``law`` may name."""

    def __init__(
        self,
        robot: Robot,
        library: Any,
        *,
        use_truth: bool = False,
        law: str = "blend",
        continuity: float | None = 4.0,
        switch_band: float = 0.0,
        estimator: Any | None = None,
        qp: TorqueQP | None = None,
    ) -> None:
        if continuity is not None and not continuity >= 1.0:
            raise ValueError(f"continuity must be at least 1 (or None), not {continuity}.")
        if not (math.isfinite(switch_band) and switch_band >= 0.0):
            raise ValueError(f"switch_band must be a non-negative push [N], not {switch_band}.")
        if law not in self.LAWS:
            raise ValueError(f"law must be one of {', '.join(self.LAWS)}, not {law!r}.")
        if switch_band and law != "blend":
            raise ValueError("switch_band applies to the blend law only.")
        self.library = library
        self.law = law
        self._blend = law == "blend"
        self.continuity = continuity
        self.switch_band = float(switch_band)
        nq = robot.nq
        self._weights = [STATE_WEIGHTS_ANGLE] * nq + [STATE_WEIGHTS_VELOCITY] * (robot.nx - nq)
        super().__init__(robot, use_truth=use_truth, estimator=estimator, qp=qp)

    def _reset_law(self) -> None:
        self._last: tuple[tuple[int, int], int] = ((-1, -1), -1)
        self._last_traj = -1

    def _law(
        self, x_hat: np.ndarray, p_hat: float, r_hat: float, truth: Truth | None
    ) -> tuple[np.ndarray, int, int, np.ndarray, np.ndarray]:
        if self.switch_band:
            look = self.library.lookup(
                x_hat, p_hat, r_hat, blend=True, keep=self._last_traj, band=self.switch_band
            )
        else:
            look = self.library.lookup(x_hat, p_hat, r_hat, blend=self._blend)
        traj, knot, pair = int(look.traj), int(look.knot), look.pair
        x_bar, u_bar, K_bar = look.x_bar, look.u_bar, look.K_bar
        if self.continuity is not None and pair == self._last[0]:
            nxt, x_next, u_next, K_next = self.library.blended_knot(
                pair, look.weight, self._last[1] + 1
            )
            d_next, d_closest = _weighted_distances(
                self._weights, x_next.tolist(), x_bar.tolist(), x_hat.tolist()
            )
            if d_next <= self.continuity * d_closest + 1e-4:
                knot, x_bar, u_bar, K_bar = nxt, x_next, u_next, K_next
        self._last = (pair, knot)
        self._last_traj = traj
        u_des = u_bar - K_bar @ (x_hat - x_bar)
        return u_des, traj, knot, x_bar, u_bar


def _weighted_distances(
    w: list[float], a: list[float], b: list[float], x: list[float]
) -> tuple[float, float]:
    """``sum_i w_i (a_i - x_i)^2`` and the same for b, over plain floats (D' of the lookup).

    Each summed from the first term on, the squares by ``**`` (the lookup's
    arithmetic; ``d * d`` differs from ``d ** 2`` in the last bit now and then).
    """
    d_a = d_b = 0.0
    for wi, ai, bi, xi in zip(w, a, b, x, strict=True):
        d_a += wi * (ai - xi) ** 2
        d_b += wi * (bi - xi) ** 2
    return d_a, d_b


class PushToldLate(BalanceController):
    """The library controller on the true state, told the push only from step ``delay`` on.

    Before that it is told a push of zero at the head, as an estimator that has
    not yet seen the push would say. With ``delay = 1`` it is the estimator's
    yardstick (the README's Status): at a push's first measurement only the
    ankle's ``f_x`` has moved (upright at rest ``f_z`` sees the accelerations
    only through the velocities, squared, and the angles have not moved), one
    number for the push's size and place, and a forward push at the head
    moves it as a backward one low on the torso does, which asks for an ankle
    torque of the other sign. No estimator can give that first step's torque;
    it can hedge it. A yardstick, not a bound: what this controller holds
    after a zero first step also depends on how the torque QP meets the next
    step's torque (seed 0, the report's scan: 64.5 N forward where the true
    state from the first step holds 66.5; with the QP's end rows linearised
    once, at the last torque, 57.0 N, below the default estimator's 60.5,
    whose estimates lag the push and ask for less).

    Args:
        robot, library: As for :class:`BalanceController`.
        delay: Steps [-] from a reset before the true push is told (>= 0).
        **options: :class:`BalanceController`'s other options (``use_truth``
            is always True).
    """

    name = "library, push told late"

    def __init__(self, robot: Robot, library: Any, delay: int = 1, **options: Any) -> None:
        if not (int(delay) == delay and delay >= 0):
            raise ValueError(f"delay must be a whole number of steps >= 0, not {delay}.")
        self.delay = int(delay)
        super().__init__(robot, library, use_truth=True, **options)

    def step(self, z: np.ndarray, truth: Truth | None = None) -> np.ndarray:
        """As :meth:`BalanceController.step`, the push hidden for the first ``delay`` steps."""
        if truth is not None and self.k < self.delay:
            truth = Truth(truth.x, 0.0, self.robot.head)
        return super().step(z, truth)


class LqrGainScheduling(_Base):
    """Section VI's baseline: the LQR at the equilibrium of the estimated push.

    Args:
        robot: The model.
        use_truth: Schedule on the true state and push.
        grid: ``(dp [N], dr [m])`` the push is rounded to before the LQR is looked
            up or designed (a cache of LQRs, one per cell).
        cost: The criterion (default: the paper's, eq. 1).
        estimator, qp: As for every controller.
    """

    name = "lqr"

    def __init__(
        self,
        robot: Robot,
        *,
        use_truth: bool = False,
        grid: tuple[float, float] = (0.5, 0.005),
        cost: Cost | None = None,
        estimator: Any | None = None,
        qp: TorqueQP | None = None,
    ) -> None:
        if not (grid[0] > 0.0 and grid[1] > 0.0):
            raise ValueError(f"the LQR grid {grid} must be positive.")
        self.grid = (float(grid[0]), float(grid[1]))
        self.cost = cost or Cost.paper(robot)
        self._cache: dict[tuple[int, int], Lqr] = {}
        super().__init__(robot, use_truth=use_truth, estimator=estimator, qp=qp)

    def gain(self, p: float, r: float) -> Lqr:
        """The LQR of the grid cell of push ``(p, r)`` (designed on first use)."""
        key = (round(p / self.grid[0]), round(r / self.grid[1]))
        law = self._cache.get(key)
        if law is None:
            length = float(self.robot.lengths[self.robot.push_link])
            r_cell = min(max(key[1] * self.grid[1], 0.0), length)
            law = lqr(self.robot, self.robot.equilibrium(key[0] * self.grid[0], r_cell), self.cost)
            self._cache[key] = law
        return law

    def _law(
        self, x_hat: np.ndarray, p_hat: float, r_hat: float, truth: Truth | None
    ) -> tuple[np.ndarray, int, int, np.ndarray, np.ndarray]:
        law = self.gain(p_hat, r_hat)
        u_des = law.eq.u - law.K @ (x_hat - law.eq.x)
        return u_des, -1, -1, law.eq.x, law.eq.u


class OptimalController(_Base):
    """The optimal trajectory for the true push and state, re-solved when the push changes.

    Always given the truth (it stands for the best any controller could do with
    the push known but not its future). Between solves it follows the solution
    with its gains (eq. 4), past the horizon its last knot's law.

    Args:
        robot: The model.
        horizon: Knots of each solve (T each).
        tolerance: ``(dp [N], dr [m])`` a push change must exceed to trigger a new solve.
        cop_margin: Margin [m] the solutions keep between the centre of pressure and
            the sole's edges (None: :func:`rt_balance.trajopt.optimal.optimal_trajectory`'s).
        angle_margin: Margin [rad] they keep from the joint limits (None: its).
        min_increment: Smallest step of the solves' SQP continuation: finer
            than the library build's and the limit search's (1/8), so that a
            cold solve gives up later (from rest, 56.0 N at the head with the
            library's margins is solved at 1/16, judged infeasible at 1/8).
        qp: The torque QP.
    """

    name = "optimal"

    def __init__(
        self,
        robot: Robot,
        *,
        horizon: int = 300,
        tolerance: tuple[float, float] = (0.5, 0.01),
        cop_margin: float | None = None,
        angle_margin: float | None = None,
        min_increment: float = 1.0 / 16.0,
        qp: TorqueQP | None = None,
    ) -> None:
        from rt_balance.trajopt.optimal import optimal_trajectory

        self._solve = optimal_trajectory
        margins = {"cop_margin": cop_margin, "angle_margin": angle_margin}
        self._options = {name: value for name, value in margins.items() if value is not None}
        self._options["min_increment"] = min_increment
        self.horizon = int(horizon)
        self.tolerance = tolerance
        super().__init__(robot, use_truth=True, qp=qp)

    def _reset_law(self) -> None:
        self._plan: Any = None
        self._plan_push: tuple[float, float] | None = None
        self._plan_start = 0
        self.solves = 0  # since the reset

    def _law(
        self, x_hat: np.ndarray, p_hat: float, r_hat: float, truth: Truth | None
    ) -> tuple[np.ndarray, int, int, np.ndarray, np.ndarray]:
        old = self._plan_push
        if (
            self._plan is None
            or old is None
            or abs(p_hat - old[0]) > self.tolerance[0]
            or (p_hat != 0.0 and abs(r_hat - old[1]) > self.tolerance[1])
        ):
            plan = self._solve(
                self.robot,
                x_hat,
                (p_hat, r_hat),
                self.horizon,
                warm_start=self._plan,
                **self._options,
            )
            self.solves += 1
            if not np.all(np.isfinite(plan.us)) or not np.all(np.isfinite(plan.K)):
                raise ArithmeticError(f"the optimiser returned non-finite values ({plan.status}).")
            self._plan, self._plan_push, self._plan_start = plan, (p_hat, r_hat), self.k
        j = min(self.k - self._plan_start, self._plan.us.shape[0] - 1)
        x_bar, u_bar = self._plan.xs[j], self._plan.us[j]
        u_des = u_bar - self._plan.K[j] @ (x_hat - x_bar)
        return u_des, self.solves - 1, j, x_bar, u_bar
