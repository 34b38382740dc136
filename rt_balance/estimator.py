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
from rt_balance.robot import (
    Robot,
    _com_force_kernel,
    _euler_step_kernel,
    _torque_terms_kernel,
)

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
        self._S = _covariance(S_paper if S is None else S, self.ny, "S")
        self._T = _covariance(T_paper if T is None else T, self.nz, "T")
        self._T_base = self._T.copy()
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
        # The filter's state, written in place (the kernels hold it): the
        # estimate y(k|k) and P(k|k), the screen's verdict on this step's z, the
        # gate's rejection counts, the latest good measurement, the bilinear
        # term's d2f/dp dr (kept while p is 0).
        self._y, self._P = np.empty(self.ny), np.empty((self.ny, self.ny))
        self._usable = np.empty(self.nz, dtype=bool)
        self._rejected = np.zeros(self.nz, dtype=int)
        self._z_good = np.empty(self.nz)
        self._c = np.empty(2)
        self._screen = SensorScreen(self.nz, s.stuck_after)
        self._attach_bank()
        self.reset()

    def _attach_bank(self) -> None:
        """The robot's bank of one point, and what the kernels pass to its compiled code.

        Pinocchio is called through the bank's bound ABA derivatives (its
        outputs are views the kernels read); the kernels put the estimate into
        it (:func:`_point_kernel`), step it (``_euler_step_kernel``) and take
        the ankle force there (``_com_force_kernel``). The kernels' arguments
        but the step's own are kept as tuples (a 100 Hz loop pays for every
        attribute looked up).
        """
        robot, s = self.robot, self.settings
        b = self._bank = robot._bank(1)
        terms = (robot._chain, robot.push_link, robot._r_limit, self.r_max, b.q, b.v, b.tau, b.w)
        steps = (b.ddq, b.a_q, b.a_v, b.minv, b.w, robot.T, b.jac_a)
        forces = (
            robot._segments,
            robot._weight,
            b.q,
            b.v,
            b.ddq,
            b.a_q,
            b.a_v,
            b.minv,
            b.w,
            b.jac_a,
        )
        self._terms = terms
        self._screen_args = (self._screen.state, self._usable, terms, self._y)
        self._predict_args = (steps, self._P, self._S, self._y, self.r_prior, self._r_var)
        self._predict_args += (s.r_prior_push, terms)
        self._update_args = (forces, self._y, self._P, self._T_base, self._c, self._usable)
        self._update_args += (self._gate1, self._gate_joint, self.r_max, self._limits)
        self._update_args += (s.reinit_after, self._rejected, self._z_good)

    def __getstate__(self) -> dict:
        """The filter without its robot's bank (views into Pinocchio's data, which a copy loses)."""
        state = self.__dict__.copy()
        for name in ("_bank", "_terms", "_screen_args", "_predict_args", "_update_args"):
            del state[name]
        return state

    def __setstate__(self, state: dict) -> None:
        """A copied or unpickled filter takes its own robot's bank."""
        self.__dict__.update(state)
        self._attach_bank()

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
        self._P[:] = self.P0 if P0 is None else _covariance(P0, self.ny, "P0")
        self._y[:] = y
        self.outliers = 0
        self.resets = 0
        self._dropped = 0
        self._rejected[:] = 0
        self._screen.reset()
        self._rejecting = False
        self._z_good[:] = np.nan
        self._c[:] = 0.0
        self._estimate = self._held(self._outputs(), False)

    @property
    def estimate(self) -> Estimate:
        """The latest estimate (after :meth:`reset`: the initial one)."""
        return self._estimate

    @property
    def covariance(self) -> np.ndarray:
        """(ny, ny) a copy of the covariance ``P(k|k)``."""
        return self._P.copy()

    @property
    def S(self) -> np.ndarray:
        """(ny, ny) the process noise per step. It and :attr:`T` are fixed at construction."""
        return self._S

    @property
    def T(self) -> np.ndarray:
        """(nz, nz) the measurement noise, without the force rows' allowance."""
        return self._T

    # ------------------------------------------------------------------- step

    def step(self, u_prev: np.ndarray, z: np.ndarray) -> Estimate:
        """One control step: predict with ``u(k-1)`` (eqs. 13, 15, 16), update with ``z(k)``.

        The update is eqs. (14), (17)-(20). Pinocchio is called twice, in the
        robot's bank of one: ABA's derivatives at ``y(k-1|k-1)`` for the
        step, at ``y(k|k-1)`` for the ankle force; the compiled kernels around
        those calls do the rest.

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
        out = self._outputs()
        reason = self._predict(u, z)
        if reason is None:
            reason, nis, gated = self._update(u, z, out)
        if reason is None:
            self._estimate = self._estimate_of(out, nis, gated, False)
            return self._estimate
        self._reinitialise(u, z, reason)
        reason, nis, gated = self._update(u, z, out, retry=True)
        if reason is None:
            self._estimate = self._estimate_of(out, nis, gated, True)
        else:
            self._reinitialise(u, z, reason)
            self._estimate = self._held(out, True)
        return self._estimate

    def _predict(self, u: np.ndarray, z: np.ndarray) -> str | None:
        """The screen of ``z``, then eqs. (13), (15), (16) and the pseudo-measurement on ``r``.

        In place on the estimate and its covariance (:func:`_screen_kernel`,
        :func:`_predict_kernel`), which leaves ``y(k|k-1)`` in the robot's
        bank for the update. Returns the failure's reason, or None.
        """
        self._dropped, ok = _screen_point_kernel(*self._screen_args, z, u)
        if not ok:
            return self._failure("prediction failed", u)
        self._bank.derivatives()
        if not _predict_kernel(*self._predict_args, u):
            return self._failure("measurement model failed", u)
        return None

    def _update(
        self, u: np.ndarray, z: np.ndarray, out: tuple, retry: bool = False
    ) -> tuple[str | None, float, int]:
        """Eqs. (14), (17)-(20) with dropping, gating, the Joseph form and the checks.

        The algebra and the checks run in :func:`_update_kernel`, in place on the
        estimate, its covariance and the rejection counts, and into ``out``
        (:meth:`_outputs`). ``retry``: after a re-initialisation, which puts
        the estimate into the robot's bank first and does not gate.

        Returns:
            ``(reason, nis, gated)``: the failure's reason (None: none), the
            NIS and the number of components gated.
        """
        if retry and not _point_kernel(self._y, u, self._terms):
            return self._failure("measurement model failed", u), 0.0, 0
        self._bank.derivatives()
        gate = _GATE_OFF if retry else self._gate_mode
        status, nis, gated, self._rejecting = _update_kernel(
            *self._update_args, z, gate, self._rejecting, *out
        )
        if status == _SINGULAR:
            return "the innovation covariance is singular", nis, gated
        if gated:
            self.outliers += gated
            logger.debug("EKF gated %d measurement component(s), e = %s", gated, out[2])
        if status == _REJECTED:
            return "a measurement component was rejected on consecutive steps", nis, gated
        if status == _DIVERGED:
            return "the estimate or its covariance diverged", nis, gated
        return None, nis, gated

    def _failure(self, what: str, u: np.ndarray) -> str:
        """``what`` failed at the estimate: the reason, with the robot's check of the point."""
        nx, y = self.nx, self._y
        try:
            self.robot._check_state(y[:nx], u, float(y[nx]), min(max(y[nx + 1], 0.0), self.r_max))
        except ValueError as err:
            return f"{what} ({err})"
        return what

    def _reinitialise(self, u: np.ndarray, z: np.ndarray, reason: str) -> None:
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
        nq, nx, usable = self.nq, self.nx, self._usable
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
            T_angles = self._T[:nq, :nq]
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
        self._y[:] = y
        self._P[:] = self.P0
        self._rejected[:] = 0
        self._rejecting = False
        self.resets += 1
        logger.warning("EKF re-initialised: %s.", reason)

    def _outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fresh arrays for a step's :class:`Estimate`: ``y``, its variances, ``e``, ``used``."""
        ny, nz = self.ny, self.nz
        return np.empty(ny), np.empty(ny), np.empty(nz), np.empty(nz, dtype=bool)

    def _estimate_of(self, out: tuple, nis: float, gated: int, reinit: bool) -> Estimate:
        """The :class:`Estimate` of the arrays ``out`` (:meth:`_outputs`, filled)."""
        y, var, e, used = out
        nx = self.nx
        return Estimate(  # positional, in the order of the fields
            y[:nx],
            float(y[nx]),
            float(y[nx + 1]),
            y,
            var,
            nis,
            e,
            used,
            self._dropped,
            gated,
            self.outliers,
            reinit,
            self.resets,
        )

    def _held(self, out: tuple, reinit: bool) -> Estimate:
        """The estimate as the filter holds it, without an update, into ``out``."""
        y, var, e, used = out
        y[:] = self._y
        var[:] = self._P.diagonal()
        e[:] = 0.0
        used[:] = False
        return self._estimate_of(out, 0.0, 0, reinit)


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
def _point_kernel(y: np.ndarray, u: np.ndarray, terms: tuple) -> bool:
    """The point of ``y = (x, p, r)`` (ny,), ``r`` onto the link, with ``u`` (nu,) into the bank.

    ``terms``: the robot's chain, pushed link, location limit and link length
    [m], then its bank of one's joint vectors and push terms
    (:meth:`Ekf._attach_bank`), as ``_torque_terms_kernel`` takes them. False
    when the point fails its checks (a non-finite value). The clamp matters
    for ``y(k|k-1)`` only: ``y(k-1|k-1)``'s ``r`` is on the link already
    (:meth:`Ekf.reset` checks it, the update projects onto it and a
    re-initialisation clamps it).
    """
    chain, link, r_limit, r_max, q, v, tau, w = terms
    nx = y.shape[0] - 2
    r = y[nx + 1]
    if r < 0.0:
        r = 0.0
    elif r > r_max:
        r = r_max
    return _torque_terms_kernel(y[:nx], u, y[nx], r, chain, link, r_limit, q[0], v[0], tau[0], w[0])


@numba.njit(cache=True)
def _screen_point_kernel(
    screen: tuple, usable: np.ndarray, terms: tuple, y: np.ndarray, z: np.ndarray, u: np.ndarray
) -> tuple[int, bool]:
    """:func:`_screen_kernel` of ``z`` (nz,) into ``usable`` (nz,), then :func:`_point_kernel`.

    ``screen``: :attr:`SensorScreen.state`. Returns the number of components
    dropped and whether the estimate ``y`` (ny,) passed its checks.
    """
    dropped = _screen_kernel(z, screen[0], screen[1], screen[2], screen[3], usable)
    return dropped, _point_kernel(y, u, terms)


@numba.njit(cache=True)
def _predict_kernel(
    steps: tuple,
    P: np.ndarray,
    S: np.ndarray,
    y: np.ndarray,
    r_prior: float,
    r_var: float,
    r_prior_push: float,
    terms: tuple,
    u: np.ndarray,
) -> bool:
    """Eqs. (13), (15), (16) and the pseudo-measurement ``r = r_prior``, in place on y and P.

    Eq. (2) from ABA's derivatives in the robot's bank of one (``steps``:
    its accelerations and derivatives, the push terms, the time step [s] and
    scratch, as ``_euler_step_kernel`` takes them) gives ``x+`` (nx,) and its
    Jacobian ``[fx | fu | fp | fr]`` (nx, nx + nu + 2), which fills ``F``
    (ny, ny) of eq. (13) (identity rows for p and r); ``y`` (ny,) takes
    ``x+``, ``P`` (ny, ny) becomes ``F P F' + S``
    updated by the pseudo-measurement of variance ``r_var (1 + (p /
    r_prior_push)^2)`` [m^2]. Last, ``y(k|k-1)`` with the torque ``u`` (nu,)
    into the bank (:func:`_point_kernel`, whose verdict it returns).
    """
    ddq, a_q, a_v, minv, w, h, jac_a = steps
    ny = y.shape[0]
    nx, width = ny - 2, jac_a.shape[2]
    x_next, jac, F = np.empty(nx), np.empty((nx, width)), np.eye(ny)
    _euler_step_kernel(y[:nx], ddq[0], a_q[0], a_v[0], minv[0], w[0], h, jac_a[0], x_next, jac)
    for i in range(nx):
        for j in range(nx):
            F[i, j] = jac[i, j]
        F[i, nx] = jac[i, width - 2]
        F[i, nx + 1] = jac[i, width - 1]
        y[i] = x_next[i]
    # The pseudo-measurement r = r_prior, weaker as the push grows.
    var = r_var * (1.0 + (y[nx] / r_prior_push) ** 2)
    predict_anchored_into(F[:nx], P, S, y, r_prior, var, np.empty((nx, ny)), np.empty(ny))
    return _point_kernel(y, u, terms)


@numba.njit(cache=True)
def _update_kernel(
    forces: tuple,
    y: np.ndarray,
    P: np.ndarray,
    T_base: np.ndarray,
    c: np.ndarray,
    usable: np.ndarray,
    gate1: float,
    gate_joint: np.ndarray,
    r_max: float,
    limits: np.ndarray,
    reinit_after: int,
    rejected: np.ndarray,
    z_good: np.ndarray,
    z: np.ndarray,
    gate_mode: int,
    rejecting: bool,
    y_out: np.ndarray,
    var: np.ndarray,
    e: np.ndarray,
    used: np.ndarray,
) -> tuple[int, float, int, bool]:
    """The ankle force at ``y(k|k-1)``, then :func:`_measurement_update`; the estimate out.

    The force ``f`` (2,) [N] and its Jacobian ``[df/dx | df/du | df/dp |
    df/dr]`` (2, nx + nu + 2) from ABA's derivatives in the robot's bank of one, where
    :func:`_point_kernel` put the estimate (``forces``: the robot's segments
    and weight, the bank's joint vectors, outputs and scratch, as
    ``_com_force_kernel`` takes them). After the update (whatever its
    outcome) ``y`` goes to ``y_out`` and the diagonal of ``P`` to ``var``
    (ny,), and a non-finite innovation in ``e`` to 0. The other arguments
    and the result are :func:`_measurement_update`'s.
    """
    segments, weight, q, v, ddq, a_q, a_v, minv, w, jac_a = forces
    ny, nz = y.shape[0], z.shape[0]
    nx, nq = ny - 2, nz - 2
    f, force_jac = np.empty(2), np.empty((2, jac_a.shape[2]))
    H = np.zeros((nz, ny))
    for i in range(nq):
        H[i, i] = 1.0
    _com_force_kernel(
        q[0], v[0], ddq[0], segments, a_q[0], a_v[0], minv[0], w[0], y[nx], weight, jac_a[0],
        f, force_jac,
    )  # fmt: skip
    result = _measurement_update(
        y, P, H, T_base, c, f, force_jac, z, usable, gate_mode, gate1, gate_joint, r_max,
        limits, reinit_after, rejected, rejecting, z_good, e, used,
    )  # fmt: skip
    for a in range(y.shape[0]):
        y_out[a] = y[a]
        var[a] = P[a, a]
    for i in range(e.shape[0]):
        if not math.isfinite(e[i]):
            e[i] = 0.0
    return result


@numba.njit(cache=True)
def _measurement_update(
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
