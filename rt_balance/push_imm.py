"""Interacting multiple-model estimator of the state and the push, over push locations.

The EKF of section V.B (:class:`rt_balance.estimator.Ekf`) carries the push
location ``r`` in its state, and the push enters the model as the product
``p r``. At a push's onset that product is ambiguous: a forward push at the head
and a backward push near the hip give the same ankle force, the filter's prior
``r`` (mid-link) sits on the wrong side of the sign change of ``df_x/dp``, and
its first updates move ``p`` the wrong way. A controller acting on that estimate
picks a trajectory for the wrong push and falls. This estimator removes the
product: one EKF per location ``r_i`` on a fixed grid, each over
``y_i = (x, p)`` with ``r = r_i`` known, mixed as an interacting multiple-model
(IMM) filter (Blom and Bar-Shalom) whose mode probabilities ``mu_i`` come from
the innovations' likelihoods. Notation::

    y_i = (x, p)                 (nx + 1,)  mode i: state and push [N] at r = r_i
    z   = (q, f_x, f_z)          (nz,)      as for the EKF (eqs. 9, 12)
    y_i(k+1) = g(y_i, u; r_i) + w,  w ~ N(0, S)        eqs. (8), (11) at r = r_i
    mixing:  y_0j = sum_i mu_i|j y_i,  P_0j = sum_i mu_i|j (P_i + dy dy')
    mu_j(k) ~ likelihood_j(z(k)) sum_i pi_ij mu_i(k-1)
    output:  y = sum_j mu_j y_j,  r = sum_j mu_j r_j

Three further departures from the paper's filter, each measured in closed loop
with the library controller (see benchmarks/bench_estimator.py):

* ``S`` is sized to the model, not the paper's ``0.01^2`` per step: the filter's
  semi-implicit Euler step errs against a 1 kHz RK4 plant by about 3e-4 rad and
  2e-3 rad/s per step. With the paper's ``S`` every angle random-walks as much as
  its sensor noise, the velocities are barely observed and the onset's ankle
  force is explained by an ankle angle jump instead of the push.
* The force rows get a linearisation allowance of 0.05 N (the sensor is exact to
  0.01 N; the ankle angle moves the force by 444 N/rad, so the force measures
  the ankle angle to 2e-5 rad and ``f_z``'s ``v^2`` terms measure the speeds).
* Onset (manoeuvre) detection: when even the best mode's normalised innovation
  squared exceeds ``onset_nis`` (the 0.9999 chi-square quantile by default) the
  update is redone with the push variance of every mode inflated by
  ``onset_std^2`` and the mode probabilities reset to uniform. A push starting
  then is found in that step (42 N at the head 0.5 s after standing, under the
  library controller: 43.6 +- 1.7 N, r at the head, after one step) instead of
  being crept up to at 1 N per step, or gated and the filter re-initialised.

Known limits (measured, not yet fixed): under the unclipped LQR of
tests/test_estimator.py the same 42 N onset is taken for a push at r = 0.435 m
(the grid point nearest the sign change of ``df_x/dp``) of 70-116 N for 0.5 s
before the head wins; a push between grid points biases ``p`` (25 N at 0.3 m:
8 N off); the state is over-confident against the 1 ms plant (86% inside 3
sigma, the EKF's test asks 99%); a push from t = 0 (no standing first) is still
mistaken for an ankle lean; and four modes cost about four EKF steps.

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

import numpy as np

from rt_balance.estimator import Estimate, SensorScreen, chi2_quantile, step_arguments
from rt_balance.robot import Robot

__all__ = ["PushImm", "PushImmSettings"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PushImmSettings:
    """Settings of :class:`PushImm` (defaults: tuned in closed loop on the paper's robot).

    Attributes:
        locations: Number of grid points ``r_i``, evenly spaced on the pushed link
            from its joint to its end (>= 1).
        angle_std: Process noise per step on the angles [rad].
        velocity_std: Process noise per step on the velocities [rad/s].
        push_std: Process noise per step on the push [N] (random walk).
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
    angle_std: float = 5e-4
    velocity_std: float = 2e-3
    push_std: float = 1.0
    angle_noise: float = 0.01
    force_noise: float = 0.01
    force_model_std: float = 0.05
    initial_std: tuple[float, float, float] = (0.01, 0.05, 20.0)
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
    """IMM over push locations; each mode an EKF over ``(x, p)`` at a fixed ``r_i``.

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
        nm = nx + 1
        self.S = np.diag(
            np.concatenate(
                (np.full(nq, s.angle_std**2), np.full(nx - nq, s.velocity_std**2), [s.push_std**2])
            )
        )
        force_var = s.force_noise**2 + s.force_model_std**2
        self.T = np.diag(np.concatenate((np.full(nq, s.angle_noise**2), [force_var] * 2)))
        q0, v0, p0 = s.initial_std
        self.P0 = np.diag(np.concatenate((np.full(nq, q0), np.full(nx - nq, v0), [p0])) ** 2)
        self._pi = np.full((n, n), s.switch / max(n - 1, 1))
        np.fill_diagonal(self._pi, 1.0 - s.switch if n > 1 else 1.0)
        self._onset = chi2_quantile(s.onset_probability, self.nz)
        self._gate1 = chi2_quantile(s.gate_probability, 1)
        self._eye = np.eye(nm)
        self._H = np.zeros((self.nz, nm))
        self._H[:nq, :nq] = np.eye(nq)
        vmax = 5.0 * robot.v_max
        self._lo = np.concatenate((robot.q_lower - 1.0, -vmax, [-s.push_limit]))
        self._hi = np.concatenate((robot.q_upper + 1.0, vmax, [s.push_limit]))
        self._var_max = 1e4 * np.diag(self.P0)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Start again upright at rest, no push, every location equally likely."""
        n, nm = len(self.locations), self.nx + 1
        self._ys = np.zeros((n, nm))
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
        robot, nq, nx = self.robot, self.nq, self.nx
        n = len(self.locations)
        # IMM mixing.
        c = self._pi.T @ self._mu
        W = self._pi * self._mu[:, None] / c[None, :]
        ys0 = W.T @ self._ys
        Ps0 = np.empty_like(self._Ps)
        for j in range(n):
            dy = self._ys - ys0[j]
            Ps0[j] = np.einsum("i,ijk->jk", W[:, j], self._Ps + dy[:, :, None] * dy[:, None, :])
        # Prediction (eqs. 13, 15, 16 at r = r_j) and the linearised measurement (eq. 14).
        preds = []
        for j, r in enumerate(self.locations.tolist()):
            y, P = ys0[j], Ps0[j]
            d = robot.step_derivatives(y[:nx], u, y[nx], r)
            F = self._eye.copy()
            F[:nx, :nx] = d.fx
            F[:nx, nx] = d.fp
            P = F @ P @ F.T + self.S
            y = np.concatenate((d.x_next, y[nx:]))
            a = robot.ankle_force_derivatives(y[:nx], u, y[nx], r)
            H = self._H.copy()
            H[nq:, :nx] = a.dx
            H[nq:, nx] = a.dp
            e = z - np.concatenate((y[:nq], a.f))
            preds.append((y, P, H, np.where(usable, e, 0.0)))
        idx = np.flatnonzero(usable)
        best = min(_nis(P, H, self.T, e, idx) for _, P, H, e in preds) if idx.size else 0.0
        if best > self._onset:
            # An onset: the push jumped. Open its variance in every mode.
            self.onsets += 1
            logger.debug("push onset: best mode NIS %.1f", best)
            for _, P, _, _ in preds:
                P[nx, nx] += self.settings.onset_std**2
            c = np.full(n, 1.0 / n)
        # Per-component gate on the mode-combined innovation covariance.
        gated_mask = np.zeros(self.nz, dtype=bool)
        if idx.size:
            e_mix = sum(m * e for m, (_, _, _, e) in zip(c, preds, strict=True))
            s_mix = sum(
                m * (np.einsum("ij,jk,ik->i", H, P, H) + self.T.diagonal() + (e - e_mix) ** 2)
                for m, (_, P, H, e) in zip(c, preds, strict=True)
            )
            gated_mask = usable & (e_mix * e_mix > self._gate1 * s_mix)
        used = usable & ~gated_mask
        self._rejected = np.where(gated_mask, self._rejected + 1, 0)
        gated = int(gated_mask.sum())
        self.outliers += gated
        idx = np.flatnonzero(used)
        loglik = np.zeros(n)
        nis_out = 0.0
        ys, Ps = np.empty_like(self._ys), np.empty_like(self._Ps)
        T = self.T[np.ix_(idx, idx)]
        for j, (y, P, H, e) in enumerate(preds):
            if idx.size:
                Hu, eu = H[idx], e[idx]
                PHt = P @ Hu.T
                Sn = Hu @ PHt + T
                Sinv = np.linalg.inv(Sn)
                K = PHt @ Sinv
                y = y + K @ eu
                A = self._eye - K @ Hu
                P = A @ P @ A.T + K @ T @ K.T  # Joseph form
                nis = float(eu @ Sinv @ eu)
                sign, logdet = np.linalg.slogdet(Sn)
                loglik[j] = -0.5 * (nis + logdet) if sign > 0 else -math.inf
                nis_out += c[j] * nis
            ys[j], Ps[j] = y, 0.5 * (P + P.T)
        lw = np.log(np.maximum(c, 1e-300)) + loglik
        lw -= lw.max()
        mu = np.exp(lw)
        mu = np.maximum(mu / mu.sum(), self.settings.mode_floor)
        self._mu = mu / mu.sum()
        self._ys, self._Ps = ys, Ps
        if used[:nq].all():
            self._q_good = z[:nq].copy()
        e_out = sum(m * e for m, (_, _, _, e) in zip(self._mu, preds, strict=True))
        return float(nis_out), np.asarray(e_out), used, gated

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
        self._Ps = np.repeat(self.P0[None], n, axis=0)
        self._mu = np.full(n, 1.0 / n)
        self._rejected[:] = 0
        self.resets += 1
        logger.warning("push IMM re-initialised: %s.", reason)

    def _output(
        self, nis: float, e: np.ndarray, used: np.ndarray, dropped: int, gated: int, reinit: bool
    ) -> Estimate:
        nx, mu = self.nx, self._mu
        ym = mu @ self._ys
        r = float(mu @ self.locations)
        dy = self._ys - ym
        var = mu @ (np.diagonal(self._Ps, axis1=1, axis2=2) + dy * dy)
        r_var = float(mu @ (self.locations - r) ** 2)
        y = np.concatenate((ym, [r]))
        return Estimate(
            x=y[:nx].copy(),
            p=float(y[nx]),
            r=min(max(r, 0.0), self.r_max),
            y=y,
            P_diag=np.concatenate((var, [r_var])),
            nis=nis,
            innovation=np.where(np.isfinite(e), e, 0.0),
            used=used.copy(),
            dropped=dropped,
            gated=gated,
            outliers=self.outliers,
            reinitialised=reinit,
            resets=self.resets,
        )


def _nis(P: np.ndarray, H: np.ndarray, T: np.ndarray, e: np.ndarray, idx: np.ndarray) -> float:
    """Normalised innovation squared of the components ``idx``."""
    Hu = H[idx]
    Sn = Hu @ P @ Hu.T + T[np.ix_(idx, idx)]
    eu = e[idx]
    return float(eu @ np.linalg.solve(Sn, eu))
