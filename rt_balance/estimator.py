"""Extended Kalman filter over the state and the push (the paper's section V.B).

Notation (eqs. 8-20)::

    y = (x, p, r)            (ny = nx + 2,)  augmented state: joint angles and
                                             velocities, push [N], push location [m]
    z = (q, f_x, f_z)        (nz = nq + 2,)  measurement: joint angles [rad] and the
                                             ankle force [N] of the foot on the leg
    y(k+1) = g(y(k), u(k)) + w,   g = (robot.step(x, u, p, r), p, r)     (8, 11)
    z(k)   = h(y(k), u(k-1)) + v, h = (q, robot.ankle_force(x, u, p, r)) (9, 12)
    w ~ N(0, S),  v ~ N(0, T)                                           (10)

Timing: at control step ``k`` the measurement ``z(k)`` is taken at the state
``x(k)`` while the torque ``u(k-1)`` is still applied. :meth:`Ekf.step` predicts
``y(k|k-1) = g(y(k-1|k-1), u(k-1))`` with ``F`` of eq. (13) (eqs. 15, 16), then
updates with ``z(k)`` against ``h(y(k|k-1), u(k-1))`` with ``H`` of eq. (14)
(eqs. 17-20).

Linearisation allowance: the paper's ``T`` makes the ankle force exact to 0.01 N,
far below the EKF's own second-order error for the state's uncertainty (0.1 to
1 N: the bilinear ``p r``, the quadratic velocity terms), and an EKF using ``T``
alone is over-confident by orders of magnitude (NEES about 1e4 against 6). The
filter adds to the force rows of ``T`` the exact second-order term of the
bilinear ``p r`` and a constant ``force_model_std`` (2 N), which brings the
NEES over Monte-Carlo runs inside its chi-square bounds.

Beyond the paper, the filter is hardened the way robot_localization's EKF is:

* the covariance update is the Joseph form ``(I - K H) P (I - K H)' + K T K'``,
  symmetrised every step, so ``P`` stays symmetric positive definite;
* a non-finite (or absurd, beyond 1e6) measurement component, or one repeating
  exactly for ``stuck_after`` steps (a stuck sensor), is dropped for that step
  and the update uses the remaining rows;
* an outlier is gated by its Mahalanobis distance against a chi-square quantile,
  per component or jointly, and counted;
* ``r`` is kept on the pushed link, ``[0, robot.lengths[robot.push_link]]``, by
  projecting the estimate onto it along the covariance; a weak
  pseudo-measurement ``r = r_prior`` each step keeps ``r`` well-behaved where it
  cannot be observed (no push, the paper's remark on Fig. 12): its variance
  stays bounded and it relaxes slowly to the prior, while a real push outweighs
  it by orders of magnitude;
* divergence (a non-finite or exploding state or covariance, or a measurement
  component rejected on ``reinit_after`` consecutive steps, which is what a
  sudden large change of the push looks like) re-initialises the filter around
  the latest good measurement, the push fitted to the measured ankle force,
  flagged and counted in the :class:`Estimate`.

The filter never raises for bad sensor values and never outputs a non-finite one.
"""

from __future__ import annotations

import logging
import math
import statistics
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numba
import numpy as np

from rt_balance.kalman import (
    innovation_covariance,
    joseph_update,
    onto_interval,
    predict_anchored_into,
)
from rt_balance.robot import Robot

__all__ = ["Ekf", "EkfSettings", "Estimate", "chi2_quantile", "paper_noise"]

logger = logging.getLogger(__name__)

_ABSURD = 1e6
"""A measurement component this large (or non-finite) [rad, N] is dropped as garbage."""


def chi2_quantile(prob: float, dof: int) -> float:
    """Quantile of the chi-square distribution with an integer number of degrees of freedom.

    Exact (closed-form CDF for integer ``dof``, inverted by bisection) for
    ``dof`` up to a few hundred; the Wilson-Hilferty approximation beyond 400.

    Args:
        prob: Probability in (0, 1). dof: Degrees of freedom, >= 1.

    Raises:
        ValueError: ``prob`` outside (0, 1) or ``dof`` < 1.

    """
    if not 0.0 < prob < 1.0 or dof < 1:
        raise ValueError(f"chi-square quantile needs 0 < prob < 1 and dof >= 1, got {prob}, {dof}.")
    if dof > 400:
        zq = statistics.NormalDist().inv_cdf(prob)
        a = 2.0 / (9.0 * dof)
        return dof * (1.0 - a + zq * math.sqrt(a)) ** 3

    def survival(x: float) -> float:
        h = 0.5 * x
        if dof % 2 == 0:
            term, total = math.exp(-h), 0.0
            for j in range(dof // 2):
                if j:
                    term *= h / j
                total += term
            return total
        total = math.erfc(math.sqrt(h))
        term = math.exp(-h) * math.sqrt(h) / math.gamma(1.5) if dof > 1 else 0.0
        for j in range(1, (dof - 1) // 2 + 1):
            if j > 1:
                term *= h / (j - 0.5)
            total += term
        return total

    lo, hi = 0.0, float(dof)
    while survival(hi) > 1.0 - prob:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if survival(mid) > 1.0 - prob:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def paper_noise(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """The covariances of the paper's section VI, sized for the robot.

    Returns:
        S: (ny, ny) process noise, ``diag(0.01^2 (nx times), 1, 0.01^2)``
        [rad^2, (rad/s)^2, N^2, m^2] per step;
        T: (nz, nz) measurement noise, ``diag(0.01^2 (nz times))`` [rad^2, N^2].

    """
    S = np.diag(np.concatenate((np.full(robot.nx, 0.01**2), [1.0, 0.01**2])))
    T = np.diag(np.full(robot.nq + 2, 0.01**2))
    return S, T


@dataclass(frozen=True)
class EkfSettings:
    """Robustness settings of the filter (defaults suit the paper's robot and noise).

    Attributes:
        gate: ``"component"``: each measurement component is tested alone,
            ``e_i^2 / (H P H' + T)_ii`` against the 1-dof quantile; ``"joint"``:
            the whole update is rejected when the NIS exceeds the m-dof quantile
            (m components used); ``"off"``: no gating.
        gate_probability: Probability inside the gate (0.9999: about 3.9 sigma).
        reinit_after: Re-initialise when a component (joint gate: the update) has
            been rejected on this many consecutive steps.
        stuck_after: A component repeating the exact same value on this many
            consecutive steps is treated as stuck and dropped (0: never). A
            noisy analogue sensor never repeats exactly; set 0 for a quantised
            one (an encoder at rest repeats its count).
        r_prior: Push location the filter relaxes to where it cannot observe it
            [m]; ``None``: the middle of the pushed link.
        r_prior_std: Standard deviation of the per-step pseudo-measurement
            ``r = r_prior`` [m] at zero push. With the paper's ``S`` the default
            2 m bounds the unobserved ``r`` to about 0.14 m standard deviation,
            relaxing with a time constant of about 2 s. The pull fades as the
            push becomes observable: its variance grows by ``(p_hat /
            r_prior_push)^2``, so it does not bias ``r`` (and through it ``p``
            and the velocities) under a push.
        r_prior_push: Push size [N] at which the pull on ``r`` has halved (20 N: on a
            30 N head push this cuts the p error from 2.9 to 2.1 N rms and the
            velocity errors by a third, against the pull at every push size).
        initial_std: Standard deviations of the initial and re-initialisation
            covariance ``P0`` for (angles [rad], velocities [rad/s], push [N],
            location [m]).
        variance_limit: Divergence when a variance exceeds this multiple of its
            ``P0`` entry.
        angle_margin: Divergence when an angle leaves its joint limits by more
            than this [rad].
        velocity_factor: Divergence when a velocity exceeds this multiple of the
            joint's velocity limit.
        push_limit: Divergence when ``|p|`` exceeds this [N].
        force_model_std: Linearisation allowance added to the ankle-force rows
            of ``T`` [N]. The paper's ``T`` makes the force exact to 0.01 N, far
            below the EKF's own second-order error (0.1-1 N for the state's
            uncertainty), and without it the filter is over-confident (NEES of
            order 1e4); the exact second-order term of the bilinear ``p r`` is
            added on top, each step.
        reinit_grid: Push locations tried when fitting the push at a
            re-initialisation.

    """

    gate: Literal["component", "joint", "off"] = "component"
    gate_probability: float = 0.9999
    reinit_after: int = 3
    stuck_after: int = 10
    r_prior: float | None = None
    r_prior_std: float = 2.0
    r_prior_push: float = 20.0
    initial_std: tuple[float, float, float, float] = (0.05, 0.5, 20.0, 0.3)
    variance_limit: float = 1e4
    angle_margin: float = 1.0
    velocity_factor: float = 5.0
    push_limit: float = 1000.0
    force_model_std: float = 2.0
    reinit_grid: int = 14

    def __post_init__(self) -> None:
        if self.gate not in ("component", "joint", "off"):
            raise ValueError(f"gate must be 'component', 'joint' or 'off', got {self.gate!r}.")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}.")
        if self.reinit_after < 1 or self.stuck_after < 0 or self.reinit_grid < 2:
            raise ValueError("reinit_after must be >= 1, stuck_after >= 0 and reinit_grid >= 2.")
        positive = (
            self.r_prior_std,
            *self.initial_std,
            self.variance_limit,
            self.angle_margin,
            self.velocity_factor,
            self.push_limit,
        )
        if len(self.initial_std) != 4 or not all(math.isfinite(v) and v > 0 for v in positive):
            raise ValueError(
                "r_prior_std, the four initial_std, variance_limit, angle_margin, "
                "velocity_factor and push_limit must be finite and positive."
            )


class Estimate(NamedTuple):
    """The filter's output at one control step, ``y(k|k)`` and what it did.

    Every array is a fresh copy and every value is finite. A named tuple (read
    only, like the controller's :class:`~rt_balance.controllers.StepInfo`): made
    once per 10 ms step, it costs a fourth of a frozen dataclass.

    Attributes:
        x: (nx,) state estimate (angles [rad], velocities [rad/s]).
        p: Push estimate [N], positive forward.
        r: Push location estimate [m] above the pushed link's joint, on the link.
        y: (ny,) the augmented estimate ``(x, p, r)``.
        P_diag: (ny,) diagonal of the covariance ``P(k|k)`` [units of y squared].
        nis: Normalised innovation squared ``e' (H P H' + T)^-1 e`` of the
            components used (0 when none was used); chi-square with
            ``used.sum()`` degrees of freedom for a consistent filter.
        innovation: (nz,) ``z(k) - h(y(k|k-1), u(k-1))``, 0 where ``z`` was
            not finite.
        used: (nz,) bool, the measurement components used in this update.
        dropped: Components dropped this step as non-finite or stuck.
        gated: Components rejected by the Mahalanobis gate this step.
        outliers: Components rejected by the gate since construction.
        reinitialised: The filter re-initialised at this step.
        resets: Re-initialisations since construction.
        force_bias: The estimated offset of the measured ``f_z`` [N] (the
            sensor's, or the model's weight error; 0 for a filter without one,
            such as this module's :class:`Ekf`).

    """

    x: np.ndarray
    p: float
    r: float
    y: np.ndarray
    P_diag: np.ndarray
    nis: float
    innovation: np.ndarray
    used: np.ndarray
    dropped: int
    gated: int
    outliers: int
    reinitialised: bool
    resets: int
    force_bias: float = 0.0


class Ekf:
    """EKF of eqs. (8)-(20) over ``y = (x, p, r)``, hardened against sensor faults.

    Args:
        robot: The model of ``g`` and ``h``.
        S: (ny, ny) process noise covariance per step, or its (ny,) diagonal;
            default the paper's (:func:`paper_noise`).
        T: (nz, nz) measurement noise covariance, or its (nz,) diagonal;
            default the paper's.
        settings: Robustness settings.

    Raises:
        ValueError: ``S`` or ``T`` of the wrong shape, not symmetric or not
            positive definite; ``r_prior`` off the pushed link.

    """

    def __init__(
        self,
        robot: Robot,
        S: np.ndarray | None = None,
        T: np.ndarray | None = None,
        settings: EkfSettings | None = None,
    ) -> None:
        self.robot = robot
        self.settings = settings or EkfSettings()
        nq, nx = robot.nq, robot.nx
        self.nq, self.nx, self.ny, self.nz = nq, nx, nx + 2, nq + 2
        S_paper, T_paper = paper_noise(robot)
        self.S = _covariance(S_paper if S is None else S, self.ny, "S")
        self.T = _covariance(T_paper if T is None else T, self.nz, "T")
        self._T_base = self.T.copy()
        self._T_base[nq:, nq:] += self.settings.force_model_std**2 * np.eye(2)
        self._gate_mode = _GATE_MODES[self.settings.gate]
        self.r_max = float(robot.lengths[robot.push_link])
        s = self.settings
        self.r_prior = 0.5 * self.r_max if s.r_prior is None else float(s.r_prior)
        if not (math.isfinite(self.r_prior) and 0.0 <= self.r_prior <= self.r_max):
            raise ValueError(f"r_prior {s.r_prior} m is off the pushed link [0, {self.r_max}] m.")
        self._r_var = s.r_prior_std**2
        q_std, v_std, p_std, r_std = s.initial_std
        self.P0 = np.diag(
            np.concatenate((np.full(nq, q_std), np.full(nx - nq, v_std), [p_std, r_std])) ** 2
        )
        vmax = s.velocity_factor * robot.v_max
        self._y_lo = np.concatenate((robot.q_lower - s.angle_margin, -vmax, [-s.push_limit, -1.0]))
        self._y_hi = np.concatenate(
            (robot.q_upper + s.angle_margin, vmax, [s.push_limit, 2.0 * self.r_max + 1.0])
        )
        # Divergence bounds (3, ny): y from below, y from above, the variances from above.
        self._limits = np.stack((self._y_lo, self._y_hi, s.variance_limit * np.diag(self.P0)))
        self._gate1 = chi2_quantile(s.gate_probability, 1)
        self._gate_joint = np.array(
            [0.0] + [chi2_quantile(s.gate_probability, m) for m in range(1, self.nz + 1)]
        )
        self._F = np.eye(self.ny)
        self._H = np.zeros((self.nz, self.ny))
        self._H[:nq, :nq] = np.eye(nq)
        # The robot's outputs, written in place each step: the prediction's x+ and
        # [fx | fu | fp | fr], the ankle force and [df/dx | df/du | df/dp | df/dr].
        width = nx + robot.nu + 2
        self._x_next, self._step_jac = np.empty(nx), np.empty((nx, width))
        self._force, self._force_jac = np.empty(2), np.empty((2, width))
        self.outliers = 0
        self.resets = 0
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, y0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Start again from ``y0`` with covariance ``P0``: the estimate ``y(-1|-1)``.

        The first :meth:`step` predicts from it. Counters of outliers and resets
        start again from zero.

        Args:
            y0: (ny,) initial estimate; default upright at rest, no push,
                ``r = r_prior``. P0: (ny, ny) or (ny,) initial covariance;
                default ``settings.initial_std`` squared.

        Raises:
            ValueError: Wrong shape, non-finite, ``r`` off the link, or ``P0``
                not symmetric positive definite.

        """
        if y0 is None:
            y = np.zeros(self.ny)
            y[-1] = self.r_prior
        else:
            y = np.array(y0, dtype=float)
            if y.shape != (self.ny,) or not np.all(np.isfinite(y)):
                raise ValueError(f"y0 must be a finite array of shape ({self.ny},).")
            if not 0.0 <= y[-1] <= self.r_max:
                raise ValueError(
                    f"y0 puts the push at r = {y[-1]} m, off the link [0, {self.r_max}] m."
                )
        self._y = y
        self._P = self.P0.copy() if P0 is None else _covariance(P0, self.ny, "P0")
        self.outliers = 0
        self.resets = 0
        self._rejected = np.zeros(self.nz, dtype=int)
        self._screen = SensorScreen(self.nz, self.settings.stuck_after)
        self._rejecting = False
        self._z_good = np.full(self.nz, np.nan)
        self._c = np.zeros(2)  # the bilinear term's d2f/dp dr, kept while p is 0
        self._estimate = self._make_estimate(
            0.0, np.zeros(self.nz), np.zeros(self.nz, bool), 0, 0, False
        )

    @property
    def estimate(self) -> Estimate:
        """The latest estimate (after :meth:`reset`: the initial one)."""
        return self._estimate

    @property
    def covariance(self) -> np.ndarray:
        """(ny, ny) a copy of the covariance ``P(k|k)``."""
        return self._P.copy()

    # ------------------------------------------------------------------- step

    def step(self, u_prev: np.ndarray, z: np.ndarray) -> Estimate:
        """One control step: predict with ``u(k-1)`` (eqs. 13, 15, 16), update with ``z(k)``.

        The update is eqs. (14), (17)-(20).

        Args:
            u_prev: (nu,) the torque ``u(k-1)`` [N m] applied since the last step
                and still applied when ``z`` was measured.
            z: (nz,) the measurement ``z(k)`` (angles [rad], ankle force [N]);
                any component may be NaN or infinite (dropped for this step).

        Returns:
            The estimate ``y(k|k)`` (also :attr:`estimate`).

        Raises:
            ValueError: ``u_prev`` or ``z`` of the wrong shape, or ``u_prev`` not finite.

        """
        u, z = step_arguments(u_prev, z, self.robot.nu, self.nz)
        usable = self._usable(z)
        reason = self._predict(u)
        if reason is None:
            reason, result = self._update(u, z, usable)
        if reason is not None:
            self._reinitialise(u, z, usable, reason)
            reason, result = self._update(u, z, usable, gate=False)
            if reason is not None:
                self._reinitialise(u, z, usable, reason)
                result = (0.0, np.zeros(self.nz), np.zeros(self.nz, bool), 0)
        nis, e, used, gated = result
        self._estimate = self._make_estimate(
            nis, e, used, self.nz - int(np.count_nonzero(usable)), gated, self._reinit_flag
        )
        return self._estimate

    def _usable(self, z: np.ndarray) -> np.ndarray:
        """(nz,) components of ``z`` that are finite, below 1e6 and not stuck."""
        self._reinit_flag = False
        return self._screen(z)

    def _predict(self, u: np.ndarray) -> str | None:
        """Eqs. (13), (15), (16) and the pseudo-measurement on ``r``; the failure reason or None.

        In place on the estimate and its covariance (:func:`_predict_kernel`).
        """
        nx, y = self.nx, self._y
        p, r = float(y[nx]), float(y[nx + 1])  # numba takes Python floats faster
        try:
            self.robot._step_fast(y[:nx], u, p, r, self._x_next, self._step_jac)
        except ValueError as err:
            return f"prediction failed ({err})"
        _predict_kernel(
            self._x_next,
            self._step_jac,
            self._F,
            self._P,
            self.S,
            y,
            self.r_prior,
            self._r_var,
            self.settings.r_prior_push,
        )
        return None

    def _update(
        self, u: np.ndarray, z: np.ndarray, usable: np.ndarray, gate: bool = True
    ) -> tuple[str | None, tuple[float, np.ndarray, np.ndarray, int]]:
        """Eqs. (14), (17)-(20) with dropping, gating, the Joseph form and the checks.

        The algebra and the checks run in :func:`_update_kernel`, in place on the
        estimate, its covariance and the rejection counts.
        """
        nx, y = self.nx, self._y
        p_hat, r_hat = float(y[nx]), min(max(float(y[nx + 1]), 0.0), self.r_max)
        try:
            self.robot._force_fast(y[:nx], u, p_hat, r_hat, self._force, self._force_jac)
        except ValueError as err:
            return f"measurement model failed ({err})", (0.0, np.zeros(self.nz), usable, 0)
        e, used = np.empty(self.nz), np.empty(self.nz, dtype=bool)
        status, nis, gated, self._rejecting = _update_kernel(
            y,
            self._P,
            self._H,
            self._T_base,
            self._c,
            self._force,
            self._force_jac,
            z,
            usable,
            self._gate_mode if gate else _GATE_OFF,
            self._gate1,
            self._gate_joint,
            self.r_max,
            self._limits,
            self.settings.reinit_after,
            self._rejected,
            self._rejecting,
            self._z_good,
            e,
            used,
        )
        result = (nis, e, used, gated)
        if status == _SINGULAR:
            return "the innovation covariance is singular", result
        if gated:
            self.outliers += gated
            logger.debug("EKF gated %d measurement component(s), e = %s", gated, e)
        if status == _REJECTED:
            return "a measurement component was rejected on consecutive steps", result
        if status == _DIVERGED:
            return "the estimate or its covariance diverged", result
        return None, result

    def _reinitialise(self, u: np.ndarray, z: np.ndarray, usable: np.ndarray, reason: str) -> None:
        """Restart around the latest good measurement with covariance ``P0``.

        Angles from the latest good measured angles (else the estimate),
        velocities kept where finite and plausible (else zero). The push is
        fitted to the measured ankle force: ``f`` is affine in ``p`` at a fixed
        ``r``, ``f = f(p=0) + (df/dp) p``, so for each of ``reinit_grid``
        locations on the link ``p`` is solved by weighted least squares, the
        force predicted with the uncertainty of the measured angles and the
        force allowance, regularised by the prior ``p ~ N(0, initial_std[2]^2)``
        (``df/dp`` is small: a push mostly accelerates the body rather than
        changing the ankle force, so ``p`` is poorly identified from one
        sample), and the location with the smallest cost kept (the bilinear
        ``p r`` has wrong basins a local fit would fall into), ``r_prior`` when
        the push found is within two standard deviations of zero. Without a
        force the push is kept.
        """
        nq, nx = self.nq, self.nx
        good = self._z_good.copy()
        good[usable] = z[usable]
        y_old = self._y
        sane = np.isfinite(y_old) & (y_old >= self._y_lo) & (y_old <= self._y_hi)
        y = np.zeros(self.ny)
        y[:nx] = np.where(sane[:nx], y_old[:nx], 0.0)
        y[:nq] = np.where(np.isfinite(good[:nq]), good[:nq], y[:nq])
        y[:nq] = np.clip(y[:nq], self.robot.q_lower, self.robot.q_upper)
        y[nx] = y_old[nx] if sane[nx] else 0.0
        y[nx + 1] = min(max(y_old[nx + 1], 0.0), self.r_max) if sane[nx + 1] else self.r_prior
        forces = good[nq:]
        rows = np.isfinite(forces)
        if rows.any():
            best = math.inf
            prior = 1.0 / self.settings.initial_std[2] ** 2
            T_angles = self.T[:nq, :nq]
            T_forces = self._T_base[nq:, nq:][np.ix_(rows, rows)]
            for r in np.linspace(0.0, self.r_max, self.settings.reinit_grid):
                a = self.robot.ankle_force_derivatives(y[:nx], u, 0.0, float(r))
                D, res = a.dp[rows], forces[rows] - a.f[rows]
                Hq = a.dx[rows, :nq]
                C_inv = np.linalg.inv(Hq @ T_angles @ Hq.T + T_forces)
                info, score = float(D @ C_inv @ D) + prior, float(D @ C_inv @ res)
                cost = float(res @ C_inv @ res) - score * score / info
                if cost < best:
                    best, y[nx], y[nx + 1], sd = cost, score / info, r, info**-0.5
            if abs(y[nx]) < 2.0 * sd:
                y[nx + 1] = self.r_prior  # no significant push: its location is unknown
        limit = self.settings.push_limit
        y[nx] = min(max(y[nx], -limit), limit)
        self._y = y
        self._P = self.P0.copy()
        self._rejected[:] = 0
        self._rejecting = False
        self.resets += 1
        self._reinit_flag = True
        logger.warning("EKF re-initialised: %s.", reason)

    def _make_estimate(
        self, nis: float, e: np.ndarray, used: np.ndarray, dropped: int, gated: int, reinit: bool
    ) -> Estimate:
        y = self._y.copy()
        nx = self.nx
        return Estimate(  # positional, in the order of the fields
            y[:nx],
            float(y[nx]),
            float(y[nx + 1]),
            y,
            self._P.diagonal().copy(),
            nis,
            e if math.isfinite(sum(e.tolist())) else np.where(np.isfinite(e), e, 0.0),
            used,
            dropped,
            gated,
            self.outliers,
            reinit,
            self.resets,
        )


class SensorScreen:
    """The measurement components a filter may use this step: finite, below 1e6, not stuck.

    A component repeating the exact same value on ``stuck_after`` consecutive
    steps is taken for a stuck sensor and dropped until it changes (0: never).

    Args:
        nz: Number of measurement components. stuck_after: See above.
    """

    def __init__(self, nz: int, stuck_after: int) -> None:
        self.nz = nz
        self.state = (stuck_after, np.zeros(nz, dtype=int), np.zeros(1, dtype=bool), np.empty(nz))
        """What :func:`_screen_kernel` takes besides ``z`` and ``usable``, written
        in place (compiled callers pass it on): ``stuck_after``, the repeats
        (nz,), whether any is counting (1,), the last values (nz,)."""
        self.reset()

    def reset(self) -> None:
        """Forget the values seen so far."""
        _, repeats, repeating, z_last = self.state
        repeats[:] = 0
        repeating[:] = False
        z_last[:] = np.nan

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """(nz,) bool, the usable components of ``z`` (nz,); tracks the repeats."""
        usable = np.empty(self.nz, dtype=bool)
        _screen_kernel(z, *self.state, usable)
        return usable


def step_arguments(
    u_prev: np.ndarray, z: np.ndarray, nu: int, nz: int
) -> tuple[np.ndarray, np.ndarray]:
    """Checked float copies of a filter step's ``u(k-1)`` (nu,) [N m] and ``z(k)`` (nz,).

    Copies, so contiguous and writable whatever the caller passes: the layout
    the compiled kernels are built for (a strided or read-only array would
    make numba compile them again, seconds, in the middle of a run).

    Raises:
        ValueError: A wrong shape, or ``u_prev`` not finite (``z`` may be anything).

    """
    u = np.array(u_prev, dtype=float)
    z = np.array(z, dtype=float)
    if u.shape != (nu,) or z.shape != (nz,):
        raise ValueError(
            f"u_prev must have shape ({nu},) and z ({nz},), got {u.shape} and {z.shape}."
        )
    if not math.isfinite(sum(u.tolist())):
        raise ValueError("u_prev is not finite.")
    return u, z


def _covariance(M: np.ndarray, n: int, name: str) -> np.ndarray:
    """A checked (n, n) symmetric positive definite copy of ``M`` (or of diag(M))."""
    A = np.array(M, dtype=float)
    if A.shape == (n,):
        A = np.diag(A)
    if A.shape != (n, n) or not np.all(np.isfinite(A)):
        raise ValueError(f"{name} must be a finite ({n}, {n}) matrix or ({n},) diagonal.")
    if np.abs(A - A.T).max() > 1e-12 * max(1.0, np.abs(A).max()):
        raise ValueError(f"{name} must be symmetric.")
    try:
        np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} must be positive definite.") from None
    return 0.5 * (A + A.T)


# ------------------------------------------------------------ compiled kernels
#
# One filter step's algebra on 6 x 6 matrices: each NumPy call there costs its
# call overhead, not its arithmetic, and the step made a few dozen of them.

_GATE_OFF = 0
_GATE_MODES = {"off": _GATE_OFF, "component": 1, "joint": 2}
"""The settings' gate as the update kernel's code."""

_SINGULAR, _REJECTED, _DIVERGED = 1, 2, 3
"""The update kernel's failures (0: none)."""


@numba.njit(cache=True)
def _screen_kernel(
    z: np.ndarray,
    stuck_after: int,
    repeats: np.ndarray,
    repeating: np.ndarray,
    z_last: np.ndarray,
    usable: np.ndarray,
) -> int:
    """:class:`SensorScreen`'s test of ``z`` (nz,) into ``usable`` (nz,) bool.

    Tracks in place the consecutive ``repeats`` (nz,) int of each component,
    the last values ``z_last`` (nz,) and ``repeating`` (1,) bool: some count
    is not zero. Returns the number of components dropped.
    """
    nz = z.shape[0]
    same = False
    for i in range(nz):
        usable[i] = abs(z[i]) < _ABSURD
        same = same or z[i] == z_last[i]
    if stuck_after:
        if repeating[0] or same:
            counting = False
            for i in range(nz):
                repeats[i] = repeats[i] + 1 if z[i] == z_last[i] else 0
                counting = counting or repeats[i] != 0
                usable[i] = usable[i] and repeats[i] < stuck_after - 1
            repeating[0] = counting
        z_last[:] = z
    dropped = 0
    for i in range(nz):
        dropped += not usable[i]
    return dropped


@numba.njit(cache=True)
def _predict_kernel(
    x_next: np.ndarray,
    jac: np.ndarray,
    F: np.ndarray,
    P: np.ndarray,
    S: np.ndarray,
    y: np.ndarray,
    r_prior: float,
    r_var: float,
    r_prior_push: float,
) -> None:
    """Eqs. (13), (15), (16) and the pseudo-measurement ``r = r_prior``, in place on y and P.

    ``F`` (ny, ny) of eq. (13) takes the step's Jacobian ``jac`` (nx, nx + nu
    + 2) ``[fx | fu | fp | fr]`` (its identity rows of p and r stay), ``y``
    (ny,) the next state ``x_next`` (nx,), ``P`` (ny, ny) becomes ``F P F' +
    S`` updated by the pseudo-measurement of variance ``r_var (1 + (p /
    r_prior_push)^2)`` [m^2].
    """
    nx = x_next.shape[0]
    width = jac.shape[1]
    for i in range(nx):
        for j in range(nx):
            F[i, j] = jac[i, j]
        F[i, nx] = jac[i, width - 2]
        F[i, nx + 1] = jac[i, width - 1]
        y[i] = x_next[i]
    # The pseudo-measurement r = r_prior, weaker as the push grows.
    var = r_var * (1.0 + (y[nx] / r_prior_push) ** 2)
    predict_anchored_into(F[:nx], P, S, y, r_prior, var, np.empty((nx, y.size)), np.empty(y.size))


@numba.njit(cache=True)
def _update_kernel(
    y: np.ndarray,
    P: np.ndarray,
    H: np.ndarray,
    T_base: np.ndarray,
    c: np.ndarray,
    f: np.ndarray,
    force_jac: np.ndarray,
    z: np.ndarray,
    usable: np.ndarray,
    gate_mode: int,
    gate1: float,
    gate_joint: np.ndarray,
    r_max: float,
    limits: np.ndarray,
    reinit_after: int,
    rejected: np.ndarray,
    rejecting: bool,
    z_good: np.ndarray,
    e: np.ndarray,
    used: np.ndarray,
) -> tuple[int, float, int, bool]:
    """Eqs. (14), (17)-(20) with the allowance, the gates, ``r`` onto the link and the checks.

    In place on ``y`` (ny,) and ``P`` (ny, ny) when the update succeeds (left
    as they are when the innovation covariance is singular). ``H`` (nz, ny)
    takes the force rows of ``force_jac`` (2, nx + nu + 2) ``[df/dx | df/du
    | df/dp | df/dr]`` at the force ``f`` (2,) [N]. ``T`` is ``T_base`` (nz,
    nz) plus the bilinear ``p r`` term ``c c' (P_pp P_rr + P_pr^2)`` with ``c
    = (df/dr) / p`` (2,), kept in place from the last push off zero. The
    innovation ``e = z - h`` goes to ``e`` (nz,), 0 where not ``usable``
    (nz,) bool; the components used to ``used`` (nz,) bool. ``gate_mode``: 0
    off, 1 each component against ``gate1``, 2 the NIS against
    ``gate_joint[m]`` (nz + 1,). ``rejected`` (nz,) int counts each
    component's consecutive rejections in place, ``rejecting`` says one is
    not zero. ``limits`` (3, ny): the bounds of y from below and above, the
    variances' from above. ``z_good`` (nz,) takes the usable components of
    ``z`` after a success.

    Returns:
        ``(status, nis, gated, rejecting)``: status 0, or ``_SINGULAR``,
        ``_REJECTED`` (a component rejected ``reinit_after`` consecutive
        steps), ``_DIVERGED``; the NIS (0 without an update); the number of
        components gated; ``rejecting`` updated.
    """
    nz, ny = H.shape
    nx, nq = ny - 2, nz - 2
    width = force_jac.shape[1]
    p_hat = y[nx]
    for row in range(2):
        for j in range(nx):
            H[nq + row, j] = force_jac[row, j]
        H[nq + row, nx] = force_jac[row, width - 2]
        H[nq + row, nx + 1] = force_jac[row, width - 1]
    # Linearisation allowance (the second-order EKF's covariance term for the
    # bilinear push p r): f is affine in p at fixed r, so c = d2f/dp dr =
    # (df/dr) / p adds c c' (P_pp P_rr + P_pr^2) to T. (Its mean term c P_pr is
    # left out: without the matching term in the prediction it biases the
    # estimate.)
    if abs(p_hat) > 1e-9:
        c[0] = force_jac[0, width - 1] / p_hat
        c[1] = force_jac[1, width - 1] / p_hat
    c0, c1 = c[0], c[1]
    beta = P[nx, nx] * P[nx + 1, nx + 1] + P[nx, nx + 1] * P[nx, nx + 1]
    Tm = T_base.copy()
    Tm[nq, nq] += beta * c0 * c0
    Tm[nq, nq + 1] += beta * c0 * c1
    Tm[nq + 1, nq] += beta * c0 * c1
    Tm[nq + 1, nq + 1] += beta * c1 * c1
    all_usable = True
    for i in range(nz):
        e[i] = z[i] - (y[i] if i < nq else f[i - nq])
        if not usable[i]:
            e[i] = 0.0
            all_usable = False
        used[i] = usable[i]
    gated = 0
    if gate_mode == 1:
        _, Sn = innovation_covariance(P, H, Tm, np.arange(nz))
        bad = np.empty(nz, dtype=np.bool_)
        for i in range(nz):
            bad[i] = e[i] * e[i] > gate1 * Sn[i, i] and usable[i]
            gated += bad[i]
        if gated:
            for i in range(nz):
                used[i] = usable[i] and not bad[i]
                rejected[i] = rejected[i] + 1 if bad[i] else 0
            rejecting = True
        elif rejecting:
            rejected[:] = 0
            rejecting = False
    idx = np.arange(nz) if all_usable and not gated else np.flatnonzero(used)
    nis = 0.0
    updated = False
    if idx.size:
        y_new, P_new, nis, _ = joseph_update(y, P, H, Tm, e, idx)
        if not math.isfinite(nis):
            return _SINGULAR, 0.0, gated, rejecting
        if gate_mode == 2 and nis > gate_joint[idx.size]:
            rejected += 1
            gated, nis = idx.size, 0.0
            used[:] = False
        else:
            if gate_mode == 2:
                rejected[:] = 0
            y[:] = y_new
            P[:, :] = P_new
            updated = True
    if not updated:
        P[:, :] = 0.5 * (P + P.T)  # exactly symmetric without an update too
    if not 0.0 <= y[nx + 1] <= r_max:
        onto_interval(y, P, 0.0, r_max)  # r onto the link; p and x move with it
    if gated and rejected.max() >= reinit_after:
        return _REJECTED, nis, gated, rejecting
    # NaN fails every comparison; a non-finite off-diagonal of P reaches y
    # through the gain at once and the diagonal at the next prediction.
    sane = nis >= 0.0
    for a in range(ny):
        sane = sane and limits[0, a] <= y[a] <= limits[1, a] and 0.0 < P[a, a] < limits[2, a]
    if not sane:
        return _DIVERGED, nis, gated, rejecting
    for i in range(nz):
        if usable[i]:
            z_good[i] = z[i]
    return 0, nis, gated, rejecting
