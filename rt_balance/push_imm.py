"""Interacting multiple-model estimator of the state and the push, over push locations.

The EKF of section V.B (:class:`rt_balance.estimator.Ekf`) carries the push
location ``r`` in its state, and the push enters the model as the product
``p r``. At a push's onset that product is ambiguous: a forward push at the head
and a backward push near the hip give the same ankle force, the filter's prior
``r`` (mid-link) sits on the wrong side of the sign change of ``df_x/dp``, and
its first updates move ``p`` the wrong way. A controller acting on that estimate
picks a trajectory for the wrong push and falls. This estimator splits the
ambiguity into hypotheses: one EKF per location ``r_i`` on a fixed grid, each
over ``y_i = (x, p, r)`` with its ``r`` anchored near ``r_i`` (a
pseudo-measurement ``r = r_i`` of standard deviation half the grid spacing each
step, so a push between grid points is still found exactly, and each mode keeps
its own hypothesis where the push is too weak to show its location), mixed as
an interacting multiple-model (IMM) filter (Blom and Bar-Shalom) whose mode
probabilities ``mu_i`` come from the innovations' likelihoods. Notation::

    y_i = (x, p, r)              (nx + 2,)  mode i: state, push [N], location [m]
    z   = (q, f_x, f_z)          (nz,)      as for the EKF (eqs. 9, 12)
    y_i(k+1) = g(y_i, u) + w,  w ~ N(0, S)             eqs. (8), (11)
    anchor:  r_i = r + n,  n ~ N(0, (spacing / 2)^2)    each step, before the update
    mixing:  y_0j = sum_i mu_i|j y_i,  P_0j = sum_i mu_i|j (P_i + dy dy')
    mu_j(k) ~ likelihood_j(z(k)) sum_i pi_ij mu_i(k-1)
    output:  y = sum_j mu_j y_j

Three further departures from the paper's filter, each measured in closed loop
with the library controller (the 42 N head push from t = 0, the 50 N pulse and
the 15/45/25 N sequence all fall under the paper's filter; see the README):

* The prediction integrates the continuous dynamics by RK4 over T
  (:meth:`Robot.predict_derivatives`, within 1e-9 rad of the plant) instead
  of the optimiser's semi-implicit Euler step, which errs by 1e-4 rad and
  3e-3 rad/s per step. The ankle force measures the ankle angle to 2e-5 rad
  (444 N/rad against 0.01 N of noise), so that model error alone would hide
  the push.
* ``S`` is sized to what the model may still miss (1e-4 rad, 1e-3 rad/s per
  step: a push between grid points, a plant that is not exactly the model),
  not the paper's ``0.01^2``. With the paper's ``S`` every angle random-walks
  as much as its sensor noise, and linearised along the true motion the push
  stays uncertain by more than 10 N for the first 0.25 s; with this one it is
  within 3 N after 20 ms. ``P0`` says the robot starts at rest (3 mrad,
  0.01 rad/s). The force rows get a linearisation allowance of 0.1 N. With
  0.05 N the library controller lost the 50 N head pulse on 4 of 14 seeds and
  the 55 N head push on 2 of 6; with 0.1 N both hold on every seed (0.2 N
  loses the 60 N push). It also halves the over-confidence: over 4 x 50
  Monte-Carlo runs of the bank's own model the ANEES is 5-16 (9-34 with
  0.05 N) against 6 for a consistent filter; the excess comes from the few
  runs in 50 where the bank takes the wrong location first.
* Onset (manoeuvre) detection: when even the best mode's normalised innovation
  squared exceeds the ``onset_probability`` chi-square quantile, or a
  component would fail the gate, the update is redone with the push variance
  of every mode inflated by ``onset_std^2`` (the gate alone rejected the force
  of a push that grew past what an over-confident mixture expected: the 50 N
  head push was held at 42 N with the force gated). The mode probabilities
  are kept: a change of the push size says nothing about its location, and
  reopening them let a mode far from the truth win one step with a wild push
  (133 N at r = 0.435 m for a 50 N head push, and the foot tilted). A push
  starting is found in that step instead of being crept up to at 1 N per
  step, or gated and the filter re-initialised.

Measured on the paper's three scenarios (tests/test_estimator.py, paper
noise, seeds 1-2): from 0.5 s after each change ``p`` stays within 1.3 N and
``r`` within 0.02 m, and the state lies within 3 sigma 92-99 % of the time. At
a push's onset from standing the bank can first take the other hypothesis (a
backward push low on the torso for a forward one at the head: the mode
probabilities wander while there is no push to locate) and re-initialises
once when the ankle force keeps disagreeing, 40 ms later. Four modes cost
about three EKF steps.

Hardening as in :class:`~rt_balance.estimator.Ekf`: Joseph-form updates kept
symmetric; non-finite, absurd or stuck components dropped; a component whose
innovation fails its chi-square gate (after the onset test) is rejected and
counted; ``r`` is a convex combination of grid points, so it stays on the link
and is bounded where unobservable; divergence (non-finite or out-of-range
estimates, or a component rejected on consecutive steps) re-initialises every
mode around the latest good angles, flagged in the :class:`Estimate`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np

from rt_balance.estimator import Estimate, SensorScreen, chi2_quantile, step_arguments
from rt_balance.kalman import (
    cho_solve,
    cholesky,
    innovation_covariance,
    joseph_update,
    onto_interval,
    predict_anchored,
)
from rt_balance.robot import Robot

__all__ = ["PushImm", "PushImmSettings"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PushImmSettings:
    """Settings of :class:`PushImm` (defaults: tuned in closed loop on the paper's robot).

    Attributes:
        locations: Number of grid points ``r_i``, evenly spaced on the pushed link
            from its joint to its end (>= 1).
        rk4: Predict with :meth:`Robot.predict_derivatives` (RK4 over T, within
            1e-9 rad of the continuous dynamics); False: the optimiser's
            semi-implicit Euler step of eq. (2), 1e-4 rad off per step.
        angle_std: Process noise per step on the angles [rad].
        velocity_std: Process noise per step on the velocities [rad/s].
        push_std: Process noise per step on the push [N] (random walk).
        location_std: Process noise per step on each mode's push location [m]
            (the paper's 0.01).
        angle_noise: Measurement noise of the angles [rad] (the paper's 0.01).
        force_noise: Measurement noise of the ankle force [N] (the paper's 0.01).
        force_model_std: Linearisation allowance added to the force rows [N].
        initial_std: Standard deviations of ``P0`` for (angles [rad],
            velocities [rad/s], push [N]).
        switch: Probability per step of leaving a mode (IMM transition matrix).
        mode_floor: Lower bound of a mode probability, so a mode can come back.
        onset_probability: Chi-square probability of the onset test on the best
            mode's NIS (nz degrees of freedom).
        onset_std: Push standard deviation [N] added at an onset.
        gate_probability: Per-component gate, as the EKF's ``"component"`` gate.
        reinit_after: Re-initialise after a component was rejected this many
            consecutive steps.
        stuck_after: A component repeating exactly this many steps is dropped (0: never).
        push_limit: Divergence when ``|p|`` exceeds this [N].

    """

    locations: int = 4
    rk4: bool = True
    angle_std: float = 1e-4
    velocity_std: float = 1e-3
    push_std: float = 1.0
    location_std: float = 0.01
    angle_noise: float = 0.01
    force_noise: float = 0.01
    force_model_std: float = 0.1
    initial_std: tuple[float, float, float] = (0.003, 0.01, 20.0)
    switch: float = 0.01
    mode_floor: float = 1e-4
    onset_probability: float = 0.9999
    onset_std: float = 30.0
    gate_probability: float = 0.9999
    reinit_after: int = 3
    stuck_after: int = 10
    push_limit: float = 1000.0

    def __post_init__(self) -> None:
        positive = (
            self.angle_std,
            self.velocity_std,
            self.push_std,
            self.location_std,
            self.angle_noise,
            self.force_noise,
            self.onset_std,
            self.push_limit,
            *self.initial_std,
        )
        if not all(math.isfinite(v) and v > 0.0 for v in positive) or len(self.initial_std) != 3:
            raise ValueError("PushImmSettings: noise, initial and limit values must be positive.")
        if self.locations < 1 or self.reinit_after < 1 or self.stuck_after < 0:
            raise ValueError("PushImmSettings: locations, reinit_after >= 1, stuck_after >= 0.")
        if not (0.0 <= self.switch < 1.0 and 0.0 < self.mode_floor < 1.0):
            raise ValueError("PushImmSettings: switch in [0, 1), mode_floor in (0, 1).")
        for prob in (self.onset_probability, self.gate_probability):
            if not 0.0 < prob < 1.0:
                raise ValueError("PushImmSettings: probabilities must be in (0, 1).")
        if self.force_model_std < 0.0:
            raise ValueError("PushImmSettings: force_model_std must be >= 0.")


class PushImm:
    """IMM over push locations; each mode an EKF over ``(x, p, r)`` anchored near ``r_i``.

    Same interface as :class:`rt_balance.estimator.Ekf`: :meth:`reset`,
    :meth:`step` ``(u_prev, z) -> Estimate`` and :attr:`estimate`.

    Args:
        robot: The model of ``g`` and ``h``.
        settings: The settings (default :class:`PushImmSettings`).

    """

    def __init__(self, robot: Robot, settings: PushImmSettings | None = None) -> None:
        self.robot = robot
        s = self.settings = settings or PushImmSettings()
        nq, nx = robot.nq, robot.nx
        self.nq, self.nx, self.ny, self.nz = nq, nx, nx + 2, nq + 2
        self.r_max = float(robot.lengths[robot.push_link])
        n = s.locations
        self.locations = np.array([self.r_max]) if n == 1 else np.linspace(0.0, self.r_max, n)
        nm = nx + 2
        spacing = self.r_max / max(n - 1, 1)
        self._anchor_var = (0.5 * spacing) ** 2
        self.S = np.diag(
            np.concatenate(
                (
                    np.full(nq, s.angle_std**2),
                    np.full(nx - nq, s.velocity_std**2),
                    [s.push_std**2, s.location_std**2],
                )
            )
        )
        force_var = s.force_noise**2 + s.force_model_std**2
        self.T = np.diag(np.concatenate((np.full(nq, s.angle_noise**2), [force_var] * 2)))
        q0, v0, p0 = s.initial_std
        self.P0 = np.diag(
            np.concatenate((np.full(nq, q0), np.full(nx - nq, v0), [p0, 0.5 * spacing])) ** 2
        )
        self._pi = np.full((n, n), s.switch / max(n - 1, 1))
        np.fill_diagonal(self._pi, 1.0 - s.switch if n > 1 else 1.0)
        self._onset = chi2_quantile(s.onset_probability, self.nz)
        self._gate1 = chi2_quantile(s.gate_probability, 1)
        self._F = np.repeat(np.eye(nm)[None], n, axis=0)
        self._Hs = np.zeros((n, self.nz, nm))
        self._Hs[:, :nq, :nq] = np.eye(nq)
        self._es = np.zeros((n, self.nz))
        vmax = 5.0 * robot.v_max
        self._lo = np.concatenate((robot.q_lower - 1.0, -vmax, [-s.push_limit, 0.0]))
        self._hi = np.concatenate((robot.q_upper + 1.0, vmax, [s.push_limit, self.r_max]))
        self._var_max = 1e4 * np.diag(self.P0)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Start again upright at rest, no push, every location equally likely."""
        n, nm = len(self.locations), self.nx + 2
        self._ys = np.zeros((n, nm))
        self._ys[:, -1] = self.locations
        self._Ps = np.repeat(self.P0[None], n, axis=0)
        self._mu = np.full(n, 1.0 / n)
        self.outliers = 0
        self.resets = 0
        self.onsets = 0
        self._rejected = np.zeros(self.nz, dtype=int)
        self._screen = SensorScreen(self.nz, self.settings.stuck_after)
        self._q_good = np.zeros(self.nq)
        self._estimate = self._output(0.0, np.zeros(self.nz), np.zeros(self.nz, bool), 0, 0, False)

    @property
    def estimate(self) -> Estimate:
        """The latest estimate."""
        return self._estimate

    @property
    def mode_probabilities(self) -> np.ndarray:
        """(locations,) the probability of each push location ``r_i`` (a copy)."""
        return self._mu.copy()

    @property
    def covariance(self) -> np.ndarray:
        """(ny, ny) the mixture's covariance ``sum_j mu_j (P_j + dy_j dy_j')`` about its mean."""
        dy = self._ys - self._mu @ self._ys
        return np.einsum("j,jab->ab", self._mu, self._Ps) + np.einsum(
            "j,ja,jb->ab", self._mu, dy, dy
        )

    # ------------------------------------------------------------------- step

    def step(self, u_prev: np.ndarray, z: np.ndarray) -> Estimate:
        """Mix, predict with ``u(k-1)``, test for an onset, update with ``z(k)``, combine.

        Args:
            u_prev: (nu,) the torque ``u(k-1)`` [N m] applied while ``z`` was measured.
            z: (nz,) the measurement (angles [rad], ankle force [N]); non-finite
                components are dropped.

        Raises:
            ValueError: ``u_prev`` or ``z`` of the wrong shape, or ``u_prev`` not finite.

        """
        u, z = step_arguments(u_prev, z, self.robot.nu, self.nz)
        usable = self._screen(z)
        zc = np.where(usable, z, 0.0)
        try:
            result = self._filter(u, zc, usable)
        except (ValueError, np.linalg.LinAlgError) as err:
            result = None
            reason = f"the model or the update failed ({err})"
        else:
            reason = self._diverged(result)
        reinit = reason is not None
        if reinit:
            self._reinitialise(z, usable, reason or "")
            result = (0.0, np.zeros(self.nz), np.zeros(self.nz, bool), 0)
        nis, e, used, gated = result
        self._estimate = self._output(nis, e, used, int(self.nz - usable.sum()), gated, reinit)
        return self._estimate

    def _filter(
        self, u: np.ndarray, z: np.ndarray, usable: np.ndarray
    ) -> tuple[float, np.ndarray, np.ndarray, int]:
        """Mix, predict, test for an onset, gate and update every mode.

        The robot is called once for the bank (:meth:`Robot.predict_derivatives_many`,
        :meth:`Robot.ankle_force_derivatives_many`); the covariance algebra runs in
        the compiled kernels below, on (modes, ny, ny) stacks.
        """
        robot, nq, nx, r_max = self.robot, self.nq, self.nx, self.r_max
        n = len(self.locations)
        ys, Ps, c = np.empty_like(self._ys), np.empty_like(self._Ps), np.empty(n)
        _mix_kernel(self._pi, self._mu, self._ys, self._Ps, c, ys, Ps)
        # Prediction (eqs. 13, 15, 16).
        F, nu = self._F, robot.nu
        x_next, jac = robot.predict_derivatives_many(
            ys[:, :nx], u, ys[:, nx], np.clip(ys[:, -1], 0.0, r_max), self.settings.rk4
        )
        F[:, :nx, :nx] = jac[:, :, :nx]
        F[:, :nx, nx:] = jac[:, :, nx + nu :]
        ys[:, :nx] = x_next
        # The anchor r = r_j (a scalar update per mode), then eq. (14) at the result.
        _propagate_kernel(F, self.S, self.locations, self._anchor_var, ys, Ps)
        H, e = self._Hs, self._es
        f, jac = robot.ankle_force_derivatives_many(
            ys[:, :nx], u, ys[:, nx], np.clip(ys[:, -1], 0.0, r_max)
        )
        H[:, nq:, :nx] = jac[:, :, :nx]
        H[:, nq:, nx:] = jac[:, :, nx + nu :]
        e[:, nq:] = z[nq:] - f
        e[:, :nq] = z[:nq] - ys[:, :nq]
        e[:, ~usable] = 0.0
        idx = np.flatnonzero(usable)
        best = _nis_kernel(Ps, H, self.T, e, idx) if idx.size else 0.0
        gated_mask = np.zeros(self.nz, dtype=bool)
        _gate_kernel(c, Ps, H, self.T, e, idx, self._gate1, gated_mask)
        if best > self._onset or gated_mask.any():
            # An onset: the push jumped. Open its variance in every mode. (A gate
            # alone rejected the ankle force of a push that grew past what an
            # over-confident mode expected, and the push was never found: the
            # 50 N head push held at 42 N with the force gated.)
            self.onsets += 1
            logger.debug("push onset: best mode NIS %.1f, %d gated", best, gated_mask.sum())
            Ps[:, nx, nx] += self.settings.onset_std**2
            gated_mask[:] = False
            _gate_kernel(c, Ps, H, self.T, e, idx, self._gate1, gated_mask)
        used = usable & ~gated_mask
        self._rejected = np.where(gated_mask, self._rejected + 1, 0)
        gated = int(gated_mask.sum())
        self.outliers += gated
        mu = np.empty(n)
        nis_out = _update_kernel(
            ys, Ps, H, self.T, e, np.flatnonzero(used), c, r_max, self.settings.mode_floor, mu
        )
        if not math.isfinite(nis_out):
            raise np.linalg.LinAlgError("an innovation covariance is not positive definite")
        self._mu, self._ys, self._Ps = mu, ys, Ps
        if used[:nq].all():
            self._q_good = z[:nq].copy()
        return nis_out, mu @ e, used, gated

    def _diverged(self, result: tuple[float, np.ndarray, np.ndarray, int]) -> str | None:
        if self._rejected.max() >= self.settings.reinit_after:
            return "a measurement component was rejected on consecutive steps"
        ys, Ps = self._ys, self._Ps
        var = np.diagonal(Ps, axis1=1, axis2=2)
        if not (
            math.isfinite(result[0])
            and np.all((ys >= self._lo) & (ys <= self._hi))
            and np.all((var > 0.0) & (var < self._var_max))
        ):
            return "the estimate or its covariance diverged"
        return None

    def _reinitialise(self, z: np.ndarray, usable: np.ndarray, reason: str) -> None:
        """Every mode back to the latest good angles, zero velocity and push, ``P0``."""
        nq, n = self.nq, len(self.locations)
        q = np.where(usable[:nq], z[:nq], self._q_good)
        q = np.clip(np.where(np.isfinite(q), q, 0.0), self.robot.q_lower, self.robot.q_upper)
        self._ys = np.zeros_like(self._ys)
        self._ys[:, :nq] = q
        self._ys[:, -1] = self.locations
        self._Ps = np.repeat(self.P0[None], n, axis=0)
        self._mu = np.full(n, 1.0 / n)
        self._rejected[:] = 0
        self.resets += 1
        logger.warning("push IMM re-initialised: %s.", reason)

    def _output(
        self, nis: float, e: np.ndarray, used: np.ndarray, dropped: int, gated: int, reinit: bool
    ) -> Estimate:
        nx, mu = self.nx, self._mu
        y = mu @ self._ys
        dy = self._ys - y
        var = mu @ (np.diagonal(self._Ps, axis1=1, axis2=2) + dy * dy)
        return Estimate(
            x=y[:nx].copy(),
            p=float(y[nx]),
            r=min(max(float(y[nx + 1]), 0.0), self.r_max),
            y=y,
            P_diag=var,
            nis=nis,
            innovation=np.where(np.isfinite(e), e, 0.0),
            used=used.copy(),
            dropped=dropped,
            gated=gated,
            outliers=self.outliers,
            reinitialised=reinit,
            resets=self.resets,
        )


# ------------------------------------------------------------ compiled kernels
#
# The IMM's covariance algebra on (modes, ny, ny) stacks: a few dozen NumPy
# calls per step on 6 x 6 matrices cost their call overhead, not their
# arithmetic. Loops over modes, rows and columns, in the notation of the
# module docstring.


@numba.njit(cache=True)
def _mix_kernel(
    pi: np.ndarray,
    mu: np.ndarray,
    ys: np.ndarray,
    Ps: np.ndarray,
    c: np.ndarray,
    ys0: np.ndarray,
    Ps0: np.ndarray,
) -> None:
    """IMM mixing into ``c`` (n,), ``ys0`` (n, ny), ``Ps0`` (n, ny, ny).

    ``c_j = sum_i pi_ij mu_i``, ``mu_i|j = pi_ij mu_i / c_j``, ``y_0j = sum_i
    mu_i|j y_i``, ``P_0j = sum_i mu_i|j (P_i + (y_i - y_0j)(y_i - y_0j)')``.
    """
    n, ny = ys.shape
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += pi[i, j] * mu[i]
        c[j] = acc
    for j in range(n):
        ys0[j, :] = 0.0
        Ps0[j, :, :] = 0.0
        for i in range(n):
            w = pi[i, j] * mu[i] / c[j]
            for a in range(ny):
                ys0[j, a] += w * ys[i, a]
        for i in range(n):
            w = pi[i, j] * mu[i] / c[j]
            for a in range(ny):
                da = ys[i, a] - ys0[j, a]
                for b in range(ny):
                    Ps0[j, a, b] += w * (Ps[i, a, b] + da * (ys[i, b] - ys0[j, b]))


@numba.njit(cache=True)
def _propagate_kernel(
    F: np.ndarray,
    S: np.ndarray,
    locations: np.ndarray,
    anchor_var: float,
    ys: np.ndarray,
    Ps: np.ndarray,
) -> None:
    """``P <- F P F' + S`` (eq. 16) per mode, then the anchor ``r = r_j``, in place."""
    for j in range(ys.shape[0]):
        Ps[j] = predict_anchored(F[j], Ps[j], S, ys[j], locations[j], anchor_var)


@numba.njit(cache=True)
def _nis_kernel(
    Ps: np.ndarray, H: np.ndarray, T: np.ndarray, e: np.ndarray, idx: np.ndarray
) -> float:
    """The smallest normalised innovation squared of the modes on the components ``idx``.

    A mode whose innovation covariance is not positive definite counts as ``inf``.
    """
    best = math.inf
    for j in range(Ps.shape[0]):
        _, Sn = innovation_covariance(Ps[j], H[j], T, idx)
        L, ok = cholesky(Sn)
        if ok:
            eu = e[j][idx].reshape(-1, 1)
            best = min(best, np.sum(eu * cho_solve(L, eu)))
    return best


@numba.njit(cache=True)
def _gate_kernel(
    c: np.ndarray,
    Ps: np.ndarray,
    H: np.ndarray,
    T: np.ndarray,
    e: np.ndarray,
    idx: np.ndarray,
    gate1: float,
    gated: np.ndarray,
) -> None:
    """Mark in ``gated`` (nz,) the components ``idx`` whose mixed innovation fails the gate.

    Each component alone, ``e_mix_i^2 > gate1 s_mix_i`` with the mixture's
    innovation ``e_mix = sum_j c_j e_j`` and variance ``s_mix = sum_j c_j
    (H_j P_j H_j' + T + (e_j - e_mix)^2)_ii`` (c: the predicted mode
    probabilities; Ps, H, e: the modes' (n, ny, ny), (n, nz, ny), (n, nz)).
    """
    n = Ps.shape[0]
    for i in idx:
        e_mix = 0.0
        for j in range(n):
            e_mix += c[j] * e[j, i]
        s_mix = 0.0
        for j in range(n):
            d = e[j, i] - e_mix
            s_mix += c[j] * (H[j, i] @ Ps[j] @ H[j, i] + T[i, i] + d * d)
        gated[i] = e_mix * e_mix > gate1 * s_mix


@numba.njit(cache=True)
def _update_kernel(
    ys: np.ndarray,
    Ps: np.ndarray,
    H: np.ndarray,
    T: np.ndarray,
    e: np.ndarray,
    idx: np.ndarray,
    c: np.ndarray,
    r_max: float,
    mode_floor: float,
    mu: np.ndarray,
) -> float:
    """Eqs. (17)-(20) per mode on the components ``idx``, ``r`` onto the link, and ``mu``.

    In place on ``ys`` (n, ny) and ``Ps`` (n, ny, ny): the Joseph form
    ``(I - K H) P (I - K H)' + K T K'``, symmetrised; ``r`` projected onto
    ``[0, r_max]`` along each covariance (the estimate projection of
    constrained Kalman filtering, as the EKF's). The mode probabilities ``mu``
    (n,) come from ``c`` and the innovations' likelihoods, floored at
    ``mode_floor``. Returns the NIS mixed by ``c`` (``nan`` if an innovation
    covariance is not positive definite; 0 with no component).
    """
    n = ys.shape[0]
    loglik = np.zeros(n)
    nis_out = 0.0
    for j in range(n):
        P = Ps[j]
        if idx.size:
            y, P, nis, logdet = joseph_update(ys[j], P, H[j], T, e[j], idx)
            if not math.isfinite(nis):
                return math.nan
            ys[j] = y
            loglik[j] = -0.5 * (nis + logdet)
            nis_out += c[j] * nis
        else:
            P = 0.5 * (P + P.T)
        Ps[j] = P
        onto_interval(ys[j], P, 0.0, r_max)
    for j in range(n):
        loglik[j] += math.log(max(c[j], 1e-300))
    w = np.exp(loglik - loglik.max())
    w = np.maximum(w / w.sum(), mode_floor)
    mu[:] = w / w.sum()
    return nis_out
