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

    y_i = (x, b, p, r)           (nx + 3,)  mode i: state, offset of f_z [N], push [N],
                                            location [m]; the estimate's y is (x, p, r)
    z   = (q, f_x, f_z + b)      (nz,)      as for the EKF (eqs. 9, 12), f_z offset by b
    y_i(k+1) = g(y_i, u) + w,  w ~ N(0, S)             eqs. (8), (11)
    anchor:  r_i = r + n,  n ~ N(0, (spacing / 2)^2)    each step, before the update
    mixing:  y_0j = sum_i mu_i|j y_i,  P_0j = sum_i mu_i|j (P_i + dy dy')
    mu_j(k) ~ likelihood_j(z(k))^w sum_i pi_ij mu_i(k-1),  w = min(1, s^2 / locate^2)
    output:  y = sum_j mu_j y_j

Six further departures from the paper's filter, each measured in closed loop
with the library controller (the 42 N head push from t = 0, the 50 N pulse and
the 15/45/25 N sequence all fall under the paper's filter; see the README):

* The prediction integrates the continuous dynamics over T
  (:meth:`Robot.predict_derivatives`) instead of the optimiser's semi-implicit
  Euler step, which errs by up to 9e-3 rad and 4e-2 rad/s per step: the ankle
  force measures the ankle angle to 2e-5 rad (444 N/rad against 0.01 N of
  noise), so that model error alone would hide the push. Which step is the
  model's (``integrator="auto"``): the Taylor step (the jerk from the ABA
  derivatives the covariance needs anyway, no further ABA call; the bank's
  step about 30 % cheaper) where the stance's fastest mode is slow,
  ``omega T <= 0.1`` (:meth:`Robot.fastest_mode`), elsewhere the Taylor step
  carried to the snap, which one more ABA call at its mid-step gives
  (``"taylor_mid"``: within 6e-8 rad and 5e-5 rad/s of the plant along the
  three-link human's recoveries; RK4, with three more calls, 3e-7 rad and
  3e-5 rad/s). On the paper's robot (``omega T`` = 0.066) the Taylor step
  errs by up to 7e-4 rad/s a step along recoveries and the library
  controller holds exactly the runs it holds with RK4 (134 of 160: 42, 55, 60
  and -30 N at the head, the 50 N pulse, the sequence, 45 and -35 N at 0.353
  m; seeds 0-19). On the three-link human (0.21, its knee) it errs by up to
  7e-3 rad/s, seven times ``S``'s velocity noise, and the library controller
  fell at 5 N on 2 of 3 seeds (RK4: none). With the snap it holds what it
  holds with RK4, the bank's step 35-40 us cheaper (150-160 us against
  180-200 in a slow phase of this machine): its held set (benchmarks/
  held_runs.py) 233 of 252 runs against 234 on seeds 0-35 (seeds 12-35 run
  for run alike), and the same largest head pushes on seed 0 (35 N forward,
  31 N backward).
* ``S`` is sized to what the model may still miss (1e-4 rad, 1e-3 rad/s per
  step: a push between grid points, a plant that is not exactly the model),
  not the paper's ``0.01^2``. With the paper's ``S`` every angle random-walks
  as much as its sensor noise, and linearised along the true motion the push
  stays uncertain by more than 10 N for the first 0.25 s; with this one it is
  within 3 N after 20 ms. ``P0`` says the robot starts at rest (3 mrad, 0.01
  rad/s), a step before the first measurement: the first step predicts from
  it, so a push acting from z(0) on (every experiment's) is taken to have
  acted for a step already, and the push estimate creeps up over-confident for
  the first steps. ``predict_first=False`` updates ``P0`` unpredicted at the
  first step instead (consistent from the first step; the README's Status
  measures both, and why it is not the default). The force rows get a
  linearisation allowance of 0.1 N. With 0.05 N the library controller lost
  the 50 N head pulse on 4 of 14 seeds and the 55 N head push on 2 of 6; with
  0.1 N both hold on every seed (0.2 N loses the 60 N push). On a model whose
  fastest mode is fast (the integrator's criterion, ``omega T >
  taylor_below``: the three-link human) the default is 0.3 N. There ``f_z``'s
  innovations in closed loop are about three times the paper's robot's (0.11 N
  rms under a 10 N head push, against 0.04 N under 30 N), and with 0.1 N the
  estimate of the hip drifted over seconds (to 7 sigma in angle and 13 in
  velocity before a fall at 3 s under a 10 N head push, seed 0). With its
  default library the library controller held 60 of 84 five-second runs with
  0.1 N and 71 with 0.3 N (head pushes of 5, 10, 20, 30, -10 and -20 N and 20
  N at 0.4 m, seeds 0-11; 0.2 and 0.5 N: 68 in 3 s runs), and the largest head
  push it holds on seed 0 rose from 4.4 to 26.6 N (``rt-balance reproduce``).
* The force rows are second-order in the angles (the second-order filter of
  Gelb's *Applied Optimal Estimation*, ch. 6, on the angle block): each mode
  predicts the force as ``f(y) + tr(C_i P_qq) / 2`` and adds
  ``tr(C_i P_qq C_k P_qq) / 2`` to its noise, ``C_i`` the Hessian of ``f_i``
  in the angles at the unpushed equilibrium (:meth:`Robot.ankle_force_hessian`)
  and ``P_qq`` the mode's predicted angle covariance. ``C`` is held fixed:
  under a 30 N head push its entries move by 4 % (three-link human) to 8 %
  (paper's robot). Upright, ``f_x``'s curvature in the angles is zero on both
  robots, so in practice it is the ``f_z`` row that is corrected. With three joints the
  two force components see two combinations of the angles, the third is
  known to the angle sensors' 0.01 rad, and at fixed torques a bent knee
  drops the centre of mass with an acceleration quadratic in the bend
  (``d2 f_z / d q_knee^2`` is -1.0e4 N/rad^2 on the three-link human,
  -890 N/rad^2 the largest on the paper's robot), so the first-order filter
  took that drop of ``f_z`` for motion: with the
  three-link human's default library, seeds 0-11, the library controller
  held 38 of 84 runs (head pushes of 5, 10, 20, 30, -10 and -20 N and
  20 N at 0.4 m), 63 with these terms. On the paper's robot they change
  nothing measurable (139 and 140 of 160 runs: 42, 55, 60 and -30 N at the
  head, the 50 N pulse, the sequence, 45 and -35 N at 0.353 m, seeds
  0-19). The velocity block too (the centripetal terms) gave 70 of 84 on
  the three-link human but 101 of 160 on the paper's robot, and is left
  out: one step after an onset the push variance opened there (30 N) has
  spread into the velocities (about 0.15 rad/s), which makes that term
  about 0.7 N, more than the allowance, on a heuristic variance.
* The measured ``f_z`` carries an offset ``b`` [N], a state of its own: ``P0``
  gives it 5 N (``force_bias_std``: a weight error of 1 % is 4.8 N on the
  paper's robot) and it random-walks by 0.001 N a step
  (``force_bias_walk``). It stands for a force sensor's offset and for the
  model's weight error (a mass or ``g`` off), which a standing robot cannot
  tell apart. Without it the bank trusted the model's weight to its 0.1 N
  allowance, and the library controller fell standing still on a robot that
  was not exactly its model. Measured on the paper's robot simulated
  independently (Pinocchio's ABA with the push as an external force, its own
  RK4 and ankle force), seeds 0-2, standing and under the 42 N head push:
  an ``f_z`` reading 0.5 N high held 3 of 6 runs before and 6 now, 2 N low 0
  and 6, ``g`` = 9.80665 m/s^2 (the model's 9.81) 3 and 6, a robot 1 %
  heavier or lighter 1 of 12 and 12; on the three-link human (standing) 0
  of 3 before for each of those, 3 of 3 now. Upright at rest ``f_z``'s other
  terms are of second order, so the first update takes the offset whole; a
  horizontal push changes ``f_z`` only through the motion, so the offset does
  not compete with the push. ``f_x``'s offset would (``f_x = -p`` at rest)
  and is left to the push, as a push of that size. The controller's torque
  QP anchors its force to the measured one less the offset when it is
  positive (the smaller of the two readings, the tighter for every foot row).
  A re-initialisation keeps the offset's estimate and opens its variance to
  ``P0``'s again. Not held yet on the independent robot: 2 % of mass error
  under the 42 N push (1 and 0 of 3), its centre of mass 2 % higher (0 of 3,
  as before), and an ``f_x`` reading 2 N high under it holds 7 of seeds 0-9
  (9 before). The price on the nominal robot: 134 of 160 runs held instead
  of 140 (the runs of the curvature's bullet above; a change of 0.0001 N to
  the force allowance alone gives 138-139). On the three-link human, with
  the paper's robot's allowance of 0.1 N, 61 of 84 instead of 63 in those
  3 s runs, but in 5 s runs at 7 and 13 N (seeds 0-5) 6 of 12 instead of
  10, and the largest head push held on seed 0 fell from 18.5 to 4.4 N; with
  its own 0.3 N (the allowance's bullet above) 12 of 12 and 26.6 N, and
  standing and under a 20 N head push it holds every case of the report's
  robot that is not its model (seeds 0-2) but 2 % of mass under 20 N (1 of
  3).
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
* The likelihoods weigh the modes by what they say about the location. The
  modes differ only through their ``p r`` terms, so without a significant
  push their likelihoods differ by noise and linearisation, and the mode
  probabilities wandered onto wrong locations ([0.01, 0.72, 0.26, 0.01]
  after 0.5 s without a push); at an onset the inflated push variance ranks
  the modes by how far it spreads their force (the largest ``df/dp`` wins),
  and the bank took a backward push low on the torso for a forward one at the
  head, lost the right mode to the mixing and re-initialised 70 ms later. So
  the log-likelihoods are scaled by ``w``: 0 at an onset step, else the
  push's squared significance ``s^2 = sum_j c_j p_j^2 / P_j,pp`` (updated
  modes, ``c`` the predicted mode probabilities) over ``locate_significance^2``
  (1.75 sigma), at most 1. Without a push the probabilities relax toward
  uniform at the switching rate. Over 50 Monte-Carlo runs of the bank's own
  model from standing (tests/test_estimator.py, ``imm_nees_runs``; seeds
  0-23; the truth's ``f_z`` offset drawn from ``P0`` and walking as ``S``
  says) the time-averaged ANEES of ``(x, p, r)`` is 5.00-6.99 against 6 for a
  consistent filter and the 95 % bounds [5.08, 7.00], inside them on 22 of
  the 24 seeds (seeds 3 and 23: 5.00 and 5.05, on the conservative side; a
  consistent filter is outside on 5 %); before the offset state 5.3-7.0, and
  7.9-9.2 without the weight (seeds 0-7).
  The threshold is a compromise measured both ways: at 2 sigma the ANEES
  stays within 5.5-6.4 but the library controller lost the 55 N head push
  on seed 0 (12 of seeds 0-13 held it, as without the weight, on other
  seeds); at 1.5 sigma one of the 16 sets reached 14 (one run settled on the
  wrong side of a 5 N push). At 1.75 sigma the controller holds 55 N on 13
  and 60 N on 12 of seeds 0-13 (without the weight 12 and 11).

Measured on the paper's three scenarios (tests/test_estimator.py, paper
noise, seeds 1-4): from 0.5 s after each change ``p`` stays within 1.3 N and
``r`` within 0.03 m, the state lies within 3 sigma 98-100 % of the time, and
no run re-initialises (with the likelihoods weighed fully: 90-99 %, and one
re-initialisation at the onset of 7 of the 8 runs of the 42 N push and the 50 N
pulse). Started with a push already acting (``P0``'s 20 N), the first steps
are over-confident: the ANEES of 50 runs from a push drawn from ``P0`` is
8-12, from the ankle force's velocity-squared terms while the push is still
tens of newtons off. Four modes cost less than two EKF steps
(benchmarks/bench_estimator.py; about 50 us with the Taylor step): a third
of it the bank's two Pinocchio calls (ABA's derivatives at the mixed and
at the predicted modes, every mode at once; the snap's mid-step adds one,
RK4 one per further stage), the rest this module's compiled algebra and the calls into it.
Measured in place, each NumPy call and attribute look-up between the kernels
cost several times what it costs in a loop of its own, so the kernels take
their fixed arguments from tuples made once (:meth:`_attach_bank`), the
sensor screen runs inside the mixing and the estimate's fields come out of
the update kernel.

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

from rt_balance.estimator import (
    Estimate,
    SensorScreen,
    _screen_kernel,
    chi2_quantile,
    step_arguments,
)
from rt_balance.kalman import (
    cholesky_into,
    innovation_covariance_into,
    joseph_step_into,
    onto_interval,
    picks_into,
    predict_anchored_into,
)
from rt_balance.robot import (
    INTEGRATORS,
    Robot,
    _bank_force_kernel,
    _bank_step_kernel,
    _bank_terms_kernel,
)

__all__ = ["PushImm", "PushImmSettings"]

_SLOW_ALLOWANCE, _STIFF_ALLOWANCE = 0.1, 0.3
"""The force rows' allowance [N] by default on a model whose fastest mode is slow, and fast."""

_TAYLOR, _MID, _RK4 = (INTEGRATORS.index(name) for name in ("taylor", "taylor_mid", "rk4"))
"""The integrators' indices the propagation kernel takes (constants when compiled)."""

_STAGED = ("taylor_mid", "rk4")
"""The integrators that call the dynamics again within the step (made before the propagation)."""

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PushImmSettings:
    """Settings of :class:`PushImm` (defaults: tuned in closed loop on the paper's robot).

    Attributes:
        locations: Number of grid points ``r_i``, evenly spaced on the pushed link
            from its joint to its end (>= 1).
        integrator: The prediction of :meth:`Robot.predict_derivatives`:
            ``"rk4"`` (within 1e-7 rad of the continuous dynamics per step;
            three ABA calls per mode beyond the derivatives),
            ``"taylor_mid"`` (the Taylor step to the snap: one ABA call per
            mode beyond the derivatives; 6e-8 rad and 5e-5 rad/s on the
            three-link human), ``"taylor"`` (from the ABA derivatives alone;
            2e-5 rad and 7e-3 rad/s on the three-link human, too coarse
            there, see the module docstring), ``"euler"`` (the optimiser's
            semi-implicit step of eq. (2), up to 9e-3 rad off) or
            ``"auto"``: the Taylor step where the stance's fastest mode
            ``omega`` (:meth:`Robot.fastest_mode`) has ``omega T <=
            taylor_below``, ``"taylor_mid"`` elsewhere.
        taylor_below: See ``integrator`` [-] (the paper's robot: ``omega T`` =
            0.066, Taylor; the three-link human: 0.21, to the snap); it also
            picks the default ``force_model_std``.
        angle_std: Process noise per step on the angles [rad].
        velocity_std: Process noise per step on the velocities [rad/s].
        push_std: Process noise per step on the push [N] (random walk).
        location_std: Process noise per step on each mode's push location [m]
            (the paper's 0.01).
        angle_noise: Measurement noise of the angles [rad] (the paper's 0.01).
        force_noise: Measurement noise of the ankle force [N] (the paper's 0.01).
        force_model_std: Linearisation allowance added to the force rows [N], or
            None: the model's, 0.1 N where the integrator ``"auto"`` takes the
            Taylor step (``omega T <= taylor_below``: the paper's robot) and
            0.3 N where it does not (the three-link human); see the module
            docstring.
        fx_model_std: The ``f_x`` row's own allowance [N], or None: the same as
            ``f_z``'s. Tried on the three-link human, whose ``f_x`` moves by
            only 0.011 N per N of a head push at its onset (README, Status): 0
            holds 24-32 N at the head on seed 0 where the default falls at
            0.1 s, but its held set as many runs (71 of 84).
        force_bias_std: Standard deviation [N] of ``P0``'s offset of ``f_z`` (the
            sensor's offset and the model's weight error, which a standing robot
            cannot tell apart; module docstring).
        force_bias_walk: Process noise per step on that offset [N] (random walk).
        angle_curvature: Correct the predicted ankle force, and its variance,
            for the force's curvature in the joint angles (second-order
            filter; module docstring).
        initial_std: Standard deviations of ``P0`` for (angles [rad],
            velocities [rad/s], push [N]).
        switch: Probability per step of leaving a mode (IMM transition matrix).
        mode_floor: Lower bound of a mode probability, so a mode can come back.
        locate_significance: The push's significance ``|p| / sigma_p`` from
            which the innovations' likelihoods weigh the modes fully; below it
            their log-likelihoods are scaled by ``(|p| / sigma_p)^2`` over its
            square (the modes differ only through ``p r``).
        onset_probability: Chi-square probability of the onset test on the best
            mode's NIS (nz degrees of freedom).
        onset_std: Push standard deviation [N] added at an onset.
        gate_probability: Per-component gate, as the EKF's ``"component"`` gate.
        predict_first: The first step after a reset predicts from ``P0`` as
            every later step does (``P0`` a step before the first measurement;
            the default) or, False, updates ``P0`` itself (``P0`` at the first
            measurement: consistent for a push acting from z(0) on, the
            module docstring's ``S`` bullet and the README's Status).
        reinit_after: Re-initialise after a component was rejected this many
            consecutive steps.
        stuck_after: A component repeating exactly this many steps is dropped (0: never).
        push_limit: Divergence when ``|p|`` exceeds this [N].

    """

    locations: int = 4
    integrator: str = "auto"
    taylor_below: float = 0.1
    angle_std: float = 1e-4
    velocity_std: float = 1e-3
    push_std: float = 1.0
    location_std: float = 0.01
    angle_noise: float = 0.01
    force_noise: float = 0.01
    force_model_std: float | None = None
    fx_model_std: float | None = None
    force_bias_std: float = 5.0
    force_bias_walk: float = 0.001
    angle_curvature: bool = True
    initial_std: tuple[float, float, float] = (0.003, 0.01, 20.0)
    switch: float = 0.01
    mode_floor: float = 1e-4
    locate_significance: float = 1.75
    onset_probability: float = 0.9999
    onset_std: float = 30.0
    gate_probability: float = 0.9999
    predict_first: bool = True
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
            self.locate_significance,
            self.push_limit,
            self.force_bias_std,
            self.force_bias_walk,
            *self.initial_std,
        )
        if not all(math.isfinite(v) and v > 0.0 for v in positive) or len(self.initial_std) != 3:
            raise ValueError(
                "PushImmSettings: noise, initial, significance and limit values must be positive."
            )
        if self.locations < 1 or self.reinit_after < 1 or self.stuck_after < 0:
            raise ValueError("PushImmSettings: locations, reinit_after >= 1, stuck_after >= 0.")
        if not (0.0 <= self.switch < 1.0 and 0.0 < self.mode_floor < 1.0):
            raise ValueError("PushImmSettings: switch in [0, 1), mode_floor in (0, 1).")
        for prob in (self.onset_probability, self.gate_probability):
            if not 0.0 < prob < 1.0:
                raise ValueError("PushImmSettings: probabilities must be in (0, 1).")
        if self.integrator not in (*INTEGRATORS, "auto"):
            raise ValueError(
                f"PushImmSettings: integrator must be one of {(*INTEGRATORS, 'auto')}."
            )
        if not self.taylor_below >= 0.0:
            raise ValueError("PushImmSettings: taylor_below must be >= 0.")
        allowance = self.force_model_std
        if allowance is not None and not (math.isfinite(allowance) and allowance >= 0.0):
            raise ValueError("PushImmSettings: force_model_std must be finite and >= 0, or None.")
        fx = self.fx_model_std
        if fx is not None and not (math.isfinite(fx) and fx >= 0.0):
            raise ValueError("PushImmSettings: fx_model_std must be finite and >= 0, or None.")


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
        self.nm = nx + 3  # a mode's state (x, b, p, r)
        self.r_max = float(robot.lengths[robot.push_link])
        slow = True  # the stance's fastest mode, found only where a default needs it
        if s.integrator == "auto" or s.force_model_std is None:
            slow = robot.fastest_mode() * robot.T <= s.taylor_below
        self._integrator = s.integrator
        if s.integrator == "auto":
            self._integrator = "taylor" if slow else "taylor_mid"
        n = s.locations
        self.locations = np.array([self.r_max]) if n == 1 else np.linspace(0.0, self.r_max, n)
        nm = self.nm
        spacing = self.r_max / max(n - 1, 1)
        self._anchor_var = (0.5 * spacing) ** 2
        self._S = np.diag(
            np.concatenate(
                (
                    np.full(nq, s.angle_std**2),
                    np.full(nx - nq, s.velocity_std**2),
                    [s.force_bias_walk**2, s.push_std**2, s.location_std**2],
                )
            )
        )
        allowance = s.force_model_std
        if allowance is None:
            allowance = _SLOW_ALLOWANCE if slow else _STIFF_ALLOWANCE
        self._force_model_std = float(allowance)
        fx = allowance if s.fx_model_std is None else s.fx_model_std
        force_var = [s.force_noise**2 + fx**2, s.force_noise**2 + allowance**2]
        self._T = np.diag(np.concatenate((np.full(nq, s.angle_noise**2), force_var)))
        # The force's curvature in the angles (2, nq, nq), at the unpushed equilibrium.
        self._curvature = np.zeros((2, nq, nq))
        if s.angle_curvature:
            upright = robot.equilibrium(0.0)
            self._curvature[:] = robot.ankle_force_hessian(upright.x, upright.u)[:, :nq, :nq]
        q0, v0, p0 = s.initial_std
        self.P0 = np.diag(
            np.concatenate(
                (np.full(nq, q0), np.full(nx - nq, v0), [s.force_bias_std, p0, 0.5 * spacing])
            )
            ** 2
        )
        self._pi = np.full((n, n), s.switch / max(n - 1, 1))
        np.fill_diagonal(self._pi, 1.0 - s.switch if n > 1 else 1.0)
        self._onset = chi2_quantile(s.onset_probability, self.nz)
        self._gate1 = chi2_quantile(s.gate_probability, 1)
        self._onset_var = s.onset_std**2
        self._F = np.repeat(np.eye(nm)[None], n, axis=0)
        self._Hs = np.zeros((n, self.nz, nm))
        self._Hs[:, :nq, :nq] = np.eye(nq)
        self._Hs[:, -1, nx] = 1.0  # f_z's offset
        vmax = 5.0 * robot.v_max
        bias_max = 0.25 * robot.total_mass * robot.g
        # Divergence bounds (3, nm): y from below, y from above, the variances from above.
        self._limits = np.stack(
            (
                np.concatenate((robot.q_lower - 1.0, -vmax, [-bias_max, -s.push_limit, 0.0])),
                np.concatenate((robot.q_upper + 1.0, vmax, [bias_max, s.push_limit, self.r_max])),
                1e4 * np.diag(self.P0),
            )
        )
        # The modes and their probabilities, and per step, all written in place:
        # the modes before the mixing, the pushes and clamped locations the
        # robot is called at, its outputs (x+ and [fx | fu | fp | fr]; the ankle
        # force and its Jacobian), the mixing's predicted mode probabilities c.
        width = nx + robot.nu + 2
        self._ys, self._Ps, self._mu = np.empty((n, nm)), np.empty((n, nm, nm)), np.empty(n)
        self._rejected, self._q_good = np.zeros(self.nz, dtype=int), np.zeros(nq)
        self._screen = SensorScreen(self.nz, s.stuck_after)
        self._usable = np.empty(self.nz, dtype=bool)  # the screen's verdict on this step's z
        self._ys_prev, self._Ps_prev = np.empty((n, nm)), np.empty((n, nm, nm))
        self._p, self._r = np.empty(n), np.empty(n)
        self._x_next, self._step_jac = np.empty((n, nx)), np.empty((n, nx, width))
        self._force, self._force_jac = np.empty((n, 2)), np.empty((n, 2, width))
        self._c = np.empty(n)
        self._cov = np.empty((self.ny, self.ny))  # the mixture's covariance, per step
        self._attach_bank()
        self.reset()

    def _attach_bank(self) -> None:
        """The robot's bank for the modes, and what the kernels pass to its compiled code.

        The bank is the robot's scratch for n points (one Pinocchio tree of n
        copies of the chain); the kernels split the modes into it
        (``_bank_terms_kernel``) and take the ankle force from ABA's
        derivatives there (``_bank_force_kernel``).
        """
        robot = self.robot
        b = self._bank = robot._bank(len(self.locations))
        self._terms = (robot._chain, robot.push_link, robot._r_limit, b.u, b.q, b.v, b.tau, b.w)
        self._forces = (robot._segments, robot._weight, b.q, b.v, b.ddq, b.a_q, b.a_v, b.minv)
        self._forces += (b.w, b.jac_a)
        self._steps = (b.ddq, b.a_q, b.a_v, b.minv, b.w, robot.T, b.jac_a)
        # The kernels' arguments but the step's own (a 100 Hz loop pays for
        # every attribute looked up).
        s, ys, Ps, p, r, c = self.settings, self._ys, self._Ps, self._p, self._r, self._c
        self._mix_args = (self._screen.state, self._usable, self._pi, self.r_max, self._terms)
        self._mix_args += (self._ys_prev, self._Ps_prev, c, p, r, self._mu, ys, Ps)
        # The integrator as its index in INTEGRATORS (a bool argument costs a
        # compiled call from Python twice what an int does).
        self._propagate_args = (self._steps, INTEGRATORS.index(self._integrator))
        self._propagate_args += (self._x_next, self._step_jac, self._F, self._S, self.locations)
        self._propagate_args += (self._anchor_var, self.r_max, self._terms, ys, Ps, p, r)
        self._update_args = (self._forces, p, self._force, self._force_jac, self._Hs, self._T)
        self._update_args += (self._curvature, c, self._gate1, self._onset, self._onset_var)
        self._update_args += (self.r_max, s.mode_floor, s.locate_significance, s.reinit_after)
        self._update_args += (self._limits, ys, Ps, self._rejected, self._q_good, self._mu)
        self._update_args += (self._usable, self._cov)

    def __getstate__(self) -> dict:
        """The filter without its robot's bank (views into Pinocchio's data, which a copy loses)."""
        state = self.__dict__.copy()
        for name in ("_bank", "_terms", "_forces", "_steps"):
            del state[name]
        for name in ("_mix_args", "_propagate_args", "_update_args"):  # they hold the bank's
            del state[name]
        return state

    def __setstate__(self, state: dict) -> None:
        """A copied or unpickled filter takes its own robot's bank."""
        state.setdefault("_first", False)  # a state pickled before predict_first
        self.__dict__.update(state)
        if "_cov" not in state:  # nor the mixture's covariance kept
            self._cov = np.empty((self.ny, self.ny))
            self._mixture(np.empty(self.nx), np.empty(self.ny), np.empty(self.ny))
        self._attach_bank()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Start again upright at rest, no push, every location equally likely."""
        self._ys[:] = 0.0
        self._ys[:, -1] = self.locations
        self._Ps[:] = self.P0
        self._mu[:] = 1.0 / len(self.locations)
        self.outliers = 0
        self.resets = 0
        self.onsets = 0
        self._rejected[:] = 0
        self._screen.reset()
        self._q_good[:] = 0.0
        self._dropped = 0
        self._first = not self.settings.predict_first  # the next step updates P0 unpredicted
        x, y, var = np.empty(self.nx), np.empty(self.ny), np.empty(self.ny)
        self._mixture(x, y, var)
        e, used = np.zeros(self.nz), np.zeros(self.nz, bool)
        pr = self._pr
        self._estimate = Estimate(x, pr[0], pr[1], y, var, 0.0, e, used, 0, 0, 0, False, 0, 0.0)

    @property
    def estimate(self) -> Estimate:
        """The latest estimate."""
        return self._estimate

    @property
    def integrator(self) -> str:
        """The prediction's integrator, ``"auto"`` resolved (:class:`PushImmSettings`)."""
        return self._integrator

    @property
    def force_model_std(self) -> float:
        """The force rows' linearisation allowance [N], the settings' ``None`` resolved."""
        return self._force_model_std

    @property
    def S(self) -> np.ndarray:
        """(nm, nm) each mode's process noise per step, of ``(x, b, p, r)`` (from the settings).

        This property, :attr:`T` and :attr:`integrator` are fixed at
        construction: the kernels hold them.
        """
        return self._S

    @property
    def T(self) -> np.ndarray:
        """(nz, nz) the measurement noise, the force rows' allowance included."""
        return self._T

    @property
    def mode_probabilities(self) -> np.ndarray:
        """(locations,) the probability of each push location ``r_i`` (a copy)."""
        return self._mu.copy()

    @property
    def covariance(self) -> np.ndarray:
        """(ny, ny) the mixture's covariance ``sum_j mu_j (P_j + dy_j dy_j')`` of ``(x, p, r)``.

        A copy of the latest estimate's (:func:`_combine_kernel`).
        """
        return self._cov.copy()

    @property
    def force_bias(self) -> tuple[float, float]:
        """The mixture's offset of ``f_z`` [N] and its standard deviation [N]."""
        return self._bias

    # ------------------------------------------------------------------- step

    def step(self, u_prev: np.ndarray, z: np.ndarray) -> Estimate:
        """Mix, predict with ``u(k-1)``, test for an onset, update with ``z(k)``, combine.

        With ``PushImmSettings.predict_first=False`` the first step after
        :meth:`reset` has no prediction: ``P0`` is the state at that step's
        measurement.

        Args:
            u_prev: (nu,) the torque ``u(k-1)`` [N m] applied while ``z`` was measured.
            z: (nz,) the measurement (angles [rad], ankle force [N]); non-finite
                components are dropped.

        Raises:
            ValueError: ``u_prev`` or ``z`` of the wrong shape, or ``u_prev`` not finite.

        """
        u, z = step_arguments(u_prev, z, self.robot.nu, self.nz)
        nz, ny = self.nz, self.ny
        x, e, used = np.empty(self.nx), np.empty(nz), np.empty(nz, bool)
        y, var = np.empty(ny), np.empty(ny)
        try:
            nis, gated, reason = self._filter(u, z, x, e, used, y, var)
        except (ValueError, np.linalg.LinAlgError) as err:
            reason = f"the model or the update failed ({err})"
        self._first = False
        reinit = reason is not None
        if reinit:
            self._reinitialise(z, self._usable, reason)
            nis, gated, e[:], used[:] = 0.0, 0, 0.0, False
            self._mixture(x, y, var)
        self._estimate = Estimate(  # positional, in the order of the fields
            x,
            self._pr[0],
            self._pr[1],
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
            self._bias[0],
        )
        return self._estimate

    def _filter(
        self,
        u: np.ndarray,
        z: np.ndarray,
        x: np.ndarray,
        e: np.ndarray,
        used: np.ndarray,
        y: np.ndarray,
        var: np.ndarray,
    ) -> tuple[float, int, str | None]:
        """Screen, mix, predict, test for an onset, gate and update every mode; check them.

        Pinocchio is called once for the bank at the mixed modes (ABA's
        derivatives, for the step; ``taylor_mid`` calls ABA again at the
        mid-step, RK4 for its further stages)
        and once at the predicted ones (for the ankle force); around those
        calls the compiled kernels below split the modes into the robot's bank
        and do the algebra, on (modes, ny, ny) stacks. Writes the innovation
        ``e`` (nz,), the components ``used`` (nz,) and, when no divergence is
        found, the mixture (:meth:`_mixture`: ``x`` (nx,), ``y`` and the
        variances ``var`` (ny,)); returns the NIS, the components gated and
        the divergence found (None: none).
        """
        robot, bank = self.robot, self._bank
        ok, self._dropped = _mix_kernel(*self._mix_args, z, u)
        if not ok:
            robot._check_many(self._ys[:, : self.nx], u, self._p, self._r)
        # Prediction (eqs. 13, 15, 16): one step from ABA's derivatives at the
        # mixed modes (the staged integrators call Pinocchio within it, the
        # others are compiled in the propagation), the anchor r = r_j (a scalar
        # update per mode), then eq. (14) at the result. Without
        # predict_first, the first step after a reset updates P0 itself, the
        # state at z(0): no process noise and no anchor that step (P0's
        # location variance is the anchor's), and the mixing left the modes
        # in the bank.
        if not self._first:
            bank.derivatives()
            if self._integrator in _STAGED:
                xs, p, r = self._ys[:, : self.nx], self._p, self._r
                robot._bank_predict(
                    bank, xs, u, p, r, self._integrator, self._x_next, self._step_jac
                )
            if not _propagate_kernel(*self._propagate_args, u):
                robot._check_many(self._ys[:, : self.nx], u, self._p, self._r)
        bank.derivatives()
        status, nis, gated, best, first_gated, bias, pr = _update_all_kernel(
            *self._update_args, z, e, used, x, y, var
        )
        if best > self._onset or first_gated:
            # An onset: the push jumped, and the kernel opened its variance in
            # every mode. (A gate alone rejected the ankle force of a push that
            # grew past what an over-confident mode expected, and the push was
            # never found: the 50 N head push held at 42 N with the force gated.)
            self.onsets += 1
            logger.debug("push onset: best mode NIS %.1f, %d gated", best, first_gated)
        self.outliers += gated
        if status == _SINGULAR:
            raise np.linalg.LinAlgError("an innovation covariance is not positive definite")
        reason = None
        if status == _REJECTED:
            reason = "a measurement component was rejected on consecutive steps"
        elif status == _DIVERGED:
            reason = "the estimate or its covariance diverged"
        else:  # the mixture's offset outlives a re-initialisation: only a good one is kept
            self._bias, self._pr = bias, pr
        return nis, gated, reason

    def _reinitialise(self, z: np.ndarray, usable: np.ndarray, reason: str) -> None:
        """Every mode back to the latest good angles, zero velocity and push, ``P0``."""
        nq = self.nq
        q = np.where(usable[:nq], z[:nq], self._q_good)
        q = np.clip(np.where(np.isfinite(q), q, 0.0), self.robot.q_lower, self.robot.q_upper)
        self._ys[:] = 0.0
        self._ys[:, :nq] = q
        self._ys[:, self.nx] = self._bias[0]  # the sensor's offset outlives a divergence
        self._ys[:, -1] = self.locations
        self._Ps[:] = self.P0
        self._mu[:] = 1.0 / len(self.locations)
        self._rejected[:] = 0
        self.resets += 1
        logger.warning("push IMM re-initialised: %s.", reason)

    def _mixture(self, x: np.ndarray, y: np.ndarray, var: np.ndarray) -> None:
        """The modes' mixture into ``x`` (nx,), ``y``, ``var`` (ny,); its ``p``, ``r``, offset.

        ``y`` and the variances are ``(x, p, r)``'s (:func:`_combine_kernel`);
        the offset of ``f_z`` goes to :attr:`force_bias`, ``(p, r)`` (``r``
        on the link) to ``_pr``.
        """
        self._bias = _combine_kernel(self._mu, self._ys, self._Ps, self.nx, y, var, self._cov)
        self._pr = _estimate_kernel(y, self.r_max, x)


# ------------------------------------------------------------ compiled kernels
#
# The IMM's covariance algebra on (modes, nm, nm) stacks (written ny below: a
# mode's state, x, b, p, r, with the push second to last): a few dozen NumPy
# calls per step on 6 x 6 matrices cost their call overhead, not their
# arithmetic. Loops over modes, rows and columns, in the notation of the
# module docstring.


_SINGULAR, _REJECTED, _DIVERGED = 1, 2, 3
"""The bank update kernel's outcomes (0: a good update)."""


@numba.njit(cache=True)
def _mix_kernel(
    screen: tuple,
    usable: np.ndarray,
    pi: np.ndarray,
    r_max: float,
    terms: tuple,
    ys_prev: np.ndarray,
    Ps_prev: np.ndarray,
    c: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    mu: np.ndarray,
    ys0: np.ndarray,
    Ps0: np.ndarray,
    z: np.ndarray,
    u: np.ndarray,
) -> tuple[bool, int]:
    """The measurement's screen, then IMM mixing of the modes in place, then the robot's bank.

    First :func:`rt_balance.estimator._screen_kernel` of ``z`` (nz,) into
    ``usable`` (nz,) bool (``screen``: :attr:`SensorScreen.state`). The modes
    ``ys0`` (n, ny), ``Ps0`` (n, ny, ny) are mixed in place:

    ``c_j = sum_i pi_ij mu_i`` into ``c`` (n,), ``mu_i|j = pi_ij mu_i / c_j``,
    ``y_0j = sum_i mu_i|j y_i``, ``P_0j = sum_i mu_i|j (P_i + (y_i -
    y_0j)(y_i - y_0j)')``, the modes ``y_i``, ``P_i`` first copied to
    ``ys_prev``, ``Ps_prev``. The mixed modes' pushes go to ``p`` (n,) [N],
    their locations clamped onto ``[0, r_max]`` to ``r`` (n,) [m] (as
    np.clip: NaN stays), and the modes with the torque ``u`` (nu,) [N m]
    into the robot's bank (:func:`_bank_points`). Returns whether every mode
    passed its checks and the number of components the screen dropped.
    """
    dropped = _screen_kernel(z, screen[0], screen[1], screen[2], screen[3], usable)
    ys_prev[:] = ys0
    Ps_prev[:] = Ps0
    ys, Ps = ys_prev, Ps_prev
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
                for b in range(a, ny):  # symmetric: the upper triangle, mirrored below
                    Ps0[j, a, b] += w * (Ps[i, a, b] + da * (ys[i, b] - ys0[j, b]))
        for a in range(ny):
            for b in range(a):
                Ps0[j, a, b] = Ps0[j, b, a]
    _push_arguments(ys0, r_max, p, r)
    return _bank_points(ys0, u, p, r, terms), dropped


@numba.njit(cache=True)
def _bank_points(ys: np.ndarray, u: np.ndarray, p: np.ndarray, r: np.ndarray, terms: tuple) -> bool:
    """The modes' states ``ys[:, :nx]``, the torque ``u`` and their pushes into the robot's bank.

    ``terms``: the robot's chain, pushed link and location limit, then the
    bank's torques, joint vectors and push terms (:attr:`PushImm._terms`), as
    :func:`rt_balance.robot._bank_terms_kernel` takes them; False when a mode
    fails its checks (a non-finite value, a push off the link).
    """
    chain, link, r_limit, us, q, v, tau, w = terms
    for j in range(us.shape[0]):
        us[j, :] = u
    return _bank_terms_kernel(ys[:, : 2 * q.shape[1]], us, p, r, chain, link, r_limit, q, v, tau, w)


@numba.njit(cache=True)
def _push_arguments(ys: np.ndarray, r_max: float, p: np.ndarray, r: np.ndarray) -> None:
    """The modes' pushes ``p`` (n,) [N] and locations ``r`` (n,) [m] clamped onto ``[0, r_max]``."""
    last = ys.shape[1] - 1
    for j in range(ys.shape[0]):
        p[j] = ys[j, last - 1]
        value = ys[j, last]
        r[j] = 0.0 if value < 0.0 else (r_max if value > r_max else value)


@numba.njit(cache=True)
def _propagate_kernel(
    steps: tuple,
    integrator: int,
    x_next: np.ndarray,
    jac: np.ndarray,
    F: np.ndarray,
    S: np.ndarray,
    locations: np.ndarray,
    anchor_var: float,
    r_max: float,
    terms: tuple,
    ys: np.ndarray,
    Ps: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    u: np.ndarray,
) -> bool:
    """Per mode ``y <- (x+, p, r)``, ``P <- F P F' + S`` (eq. 16), then the anchor ``r = r_j``.

    In place on ``ys`` (n, ny) and ``Ps`` (n, ny, ny), from the robot's
    ``x_next`` (n, nx) and ``jac`` (n, nx, nx + nu + 2) ``[fx | fu | fp |
    fr]``, which fill ``F`` (n, ny, ny) of eq. (13). Unless the
    ``integrator`` (its index in :data:`rt_balance.robot.INTEGRATORS`) is
    one of :data:`_STAGED`, whose step is made before, they are first made here from the
    bank's ABA derivatives at the modes (``steps``: :attr:`PushImm._steps`,
    as :func:`rt_balance.robot._bank_step_kernel` takes them; the Taylor step
    or Euler's). The anchored modes' pushes and clamped locations go to
    ``p``, ``r`` (n,) and the modes into the robot's bank, as in
    :func:`_mix_kernel`.
    """
    if integrator != _MID and integrator != _RK4:
        ddq, a_q, a_v, minv, w, h, jac_a = steps
        xs = ys[:, : x_next.shape[1]]
        taylor = integrator == _TAYLOR
        _bank_step_kernel(xs, ddq, a_q, a_v, minv, w, h, jac_a, x_next, jac, taylor)
    n, nx = x_next.shape
    width, nm = jac.shape[2], F.shape[1]
    FP, row = np.empty((nx, nm)), np.empty(nm)  # predict_anchored_into's scratch
    for j in range(n):
        for a in range(nx):
            for b in range(nx):
                F[j, a, b] = jac[j, a, b]
            F[j, a, nm - 2] = jac[j, a, width - 2]
            F[j, a, nm - 1] = jac[j, a, width - 1]
            ys[j, a] = x_next[j, a]
        predict_anchored_into(F[j, :nx], Ps[j], S, ys[j], locations[j], anchor_var, FP, row)
    _push_arguments(ys, r_max, p, r)
    return _bank_points(ys, u, p, r, terms)


@numba.njit(cache=True)
def _innovations_kernel(
    Ps: np.ndarray, H: np.ndarray, Ts: np.ndarray, e: np.ndarray, idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each mode's innovation terms on the components ``idx`` (m of them).

    From the modes' ``Ps`` (n, ny, ny), ``H`` (n, nz, ny), noises ``Ts`` (n,
    nz, nz) and innovations ``e`` (n, nz): ``P H_u'`` (n, ny, m), the Cholesky
    factors ``L`` (n, m, m) of ``S = H_u P H_u' + T_uu``, the diagonals of
    ``S`` (n, m) and the normalised innovations squared ``e_u' S^-1 e_u``
    (n,), ``inf`` for a mode whose ``S`` is not positive definite (or whose
    NIS is not finite); last, the picks (n, m) of each mode's ``H`` on
    ``idx`` (:func:`rt_balance.kalman.picks`), for its update.
    """
    n, ny, m = Ps.shape[0], Ps.shape[1], idx.size
    PHt = np.empty((n, ny, m))
    Ls = np.empty((n, m, m))
    diag = np.empty((n, m))
    nis = np.empty(n)
    w = np.empty(m)
    pick, Sn = np.empty((n, m), dtype=np.int64), np.empty((m, m))
    for j in range(n):
        picks_into(H[j], idx, pick[j])
        innovation_covariance_into(Ps[j], H[j], Ts[j], idx, pick[j], PHt[j], Sn)
        for k in range(m):
            diag[j, k] = Sn[k, k]
        ok = cholesky_into(Sn, Ls[j])
        nis[j] = math.inf
        if ok:
            acc = 0.0
            for k in range(m):  # w = L^-1 e_u, NIS = |w|^2
                v = e[j, idx[k]]
                for t in range(k):
                    v -= Ls[j, k, t] * w[t]
                w[k] = v / Ls[j, k, k]
                acc += w[k] * w[k]
            if math.isfinite(acc):
                nis[j] = acc
    return PHt, Ls, diag, nis, pick


@numba.njit(cache=True)
def _gate_kernel(
    c: np.ndarray, diag: np.ndarray, e: np.ndarray, idx: np.ndarray, gate1: float
) -> np.ndarray:
    """(nz,) bool: the components ``idx`` whose mixed innovation fails the gate.

    Each component alone, ``e_mix_i^2 > gate1 s_mix_i`` with the mixture's
    innovation ``e_mix = sum_j c_j e_j`` and variance ``s_mix = sum_j c_j
    (S_j,ii + (e_j - e_mix)^2)`` (c: the predicted mode probabilities; ``diag``
    (n, m) the modes' ``S`` on ``idx``, :func:`_innovations_kernel`; ``e`` (n,
    nz) their innovations).
    """
    n = e.shape[0]
    gated = np.zeros(e.shape[1], dtype=np.bool_)
    for k in range(idx.size):
        i = idx[k]
        e_mix = 0.0
        for j in range(n):
            e_mix += c[j] * e[j, i]
        s_mix = 0.0
        for j in range(n):
            d = e[j, i] - e_mix
            s_mix += c[j] * (diag[j, k] + d * d)
        gated[i] = e_mix * e_mix > gate1 * s_mix
    return gated


@numba.njit(cache=True)
def _update_kernel(
    ys: np.ndarray,
    Ps: np.ndarray,
    H: np.ndarray,
    Ts: np.ndarray,
    e: np.ndarray,
    idx: np.ndarray,
    PHt: np.ndarray,
    Ls: np.ndarray,
    nis: np.ndarray,
    picks: np.ndarray,
    c: np.ndarray,
    r_max: float,
    mode_floor: float,
    locate: float,
    mu: np.ndarray,
) -> float:
    """Eqs. (17)-(20) per mode on the components ``idx``, ``r`` onto the link, and ``mu``.

    In place on ``ys`` (n, ny) and ``Ps`` (n, ny, ny): the Joseph form
    ``(I - K H) P (I - K H)' + K T K'`` (``T = Ts[j]`` (nz, nz), the mode's
    measurement noise), symmetrised, from the modes' innovation terms on
    ``idx`` (``PHt``, ``Ls``, ``nis``, ``picks``: :func:`_innovations_kernel`); ``r`` projected onto
    ``[0, r_max]`` along each covariance (the estimate projection of
    constrained Kalman filtering, as the EKF's). The mode probabilities ``mu``
    (n,) come from ``c`` and the innovations' likelihoods raised to the
    weight ``min(1, s / locate)``, ``s = sum_j c_j p_j^2 / P_j,pp`` the
    updated push's squared significance (``locate = inf``: weight 0, ``mu =
    c``), floored at ``mode_floor``. Returns the NIS mixed by ``c`` (``nan``
    if an innovation covariance is not positive definite; 0 with no
    component).
    """
    n, ny, m = ys.shape[0], ys.shape[1], idx.size
    loglik = np.zeros(n)
    nis_out = 0.0
    Kt, AP, M = np.empty((m, ny + 1)), np.empty((ny, ny)), np.empty((ny, m))  # shared scratch
    for j in range(n):
        if idx.size:
            if not math.isfinite(nis[j]):
                return math.nan
            work = (picks[j], Kt, AP, M)
            nis_j, logdet = joseph_step_into(
                ys[j], Ps[j], H[j], Ts[j], e[j], idx, PHt[j], Ls[j], work
            )
            loglik[j] = -0.5 * (nis_j + logdet)
            nis_out += c[j] * nis_j
        else:
            Ps[j] = 0.5 * (Ps[j] + Ps[j].T)
        onto_interval(ys[j], Ps[j], 0.0, r_max)
    ip = ys.shape[1] - 2  # the push
    significance = 0.0
    for j in range(n):
        significance += c[j] * ys[j, ip] * ys[j, ip] / Ps[j, ip, ip]
    weight = min(1.0, significance / locate)
    for j in range(n):
        loglik[j] = weight * loglik[j] + math.log(max(c[j], 1e-300))
    w = np.exp(loglik - loglik.max())
    w = np.maximum(w / w.sum(), mode_floor)
    mu[:] = w / w.sum()
    return nis_out


@numba.njit(cache=True)
def _update_all_kernel(
    forces: tuple,
    p: np.ndarray,
    f: np.ndarray,
    force_jac: np.ndarray,
    H: np.ndarray,
    T: np.ndarray,
    curvature: np.ndarray,
    c: np.ndarray,
    gate1: float,
    onset: float,
    onset_var: float,
    r_max: float,
    mode_floor: float,
    locate: float,
    reinit_after: int,
    limits: np.ndarray,
    ys: np.ndarray,
    Ps: np.ndarray,
    rejected: np.ndarray,
    q_good: np.ndarray,
    mu: np.ndarray,
    usable: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    e_mix: np.ndarray,
    used: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    var: np.ndarray,
) -> tuple[int, float, int, float, int, tuple[float, float], tuple[float, float]]:
    """The bank's update: eq. (14), the onset test, the gate, eqs. (17)-(20), the checks.

    First the modes' ankle forces into ``f`` (n, 2) [N] and ``force_jac``
    from the robot's bank (``forces``: :attr:`PushImm._forces`, as
    :func:`rt_balance.robot._bank_force_kernel` takes them, with the modes'
    pushes ``p`` (n,) [N]).
    ``H`` (n, nz, nm) takes the force rows of ``force_jac`` (n, 2, nx + nu +
    2) ``[df/dx | df/du | df/dp | df/dr]`` (its ``f_z`` row keeps the 1 on the
    offset ``b``); the innovations are ``z - (q, f + df + (0, b))`` (f (n, 2)
    [N]), 0 where not ``usable`` (nz,) bool, and each
    mode's noise is ``T`` (nz, nz) plus ``dT`` on the force rows: the
    second-order terms of the force's ``curvature`` (2, nq, nq) ``C_i`` in
    the angles, ``df_i = tr(C_i P_qq) / 2`` and ``dT_ik = tr(C_i P_qq C_k
    P_qq) / 2`` (``P_qq`` the mode's predicted angle covariance). An onset (the
    best mode's NIS above ``onset``, or a component failing the gate ``gate1``,
    :func:`_gate_kernel`) adds ``onset_var`` [N^2] to every mode's push
    variance and gates again, and the likelihoods leave the mode probabilities
    as predicted; otherwise they weigh fully from a push of ``locate``
    standard deviations [-]. ``rejected`` (nz,) int counts each component's
    consecutive rejections in place; ``used`` (nz,) bool gets the components
    used. Then :func:`_update_kernel` in place on ``ys`` (n, nm), ``Ps`` (n,
    nm, nm) and into ``mu`` (n,) (``c`` (n,) the predicted mode
    probabilities); ``e_mix`` (nz,) gets ``mu @ e`` (non-finite entries 0)
    and ``q_good`` (nq,) the angles when all were used. ``limits`` (3, nm):
    the divergence bounds of each mode's y from below and above, of its
    variances from above.

    Last, if status is 0, the mixture into ``x`` (nx,), ``y`` and ``var``
    (ny,) and its covariance into ``cov`` (ny, ny) (:func:`_combine_kernel`,
    :func:`_estimate_kernel`); otherwise
    they are left as they are.

    Returns:
        ``(status, nis, gated, best, first_gated, bias, pr)``: status 0, ``_SINGULAR``
        (no update made), ``_REJECTED`` (a component rejected
        ``reinit_after`` consecutive steps) or ``_DIVERGED``; the mixed NIS;
        the components gated; the best mode's NIS (0 with no component) and
        the components the first gate rejected (an onset when not 0 or when
        best > onset); the offset of ``f_z``'s mean and standard deviation in
        the mixture and its ``(p, r)`` (NaN unless status is 0).
    """
    segments, weight, q, v, ddq, a_q, a_v, minv, w, jac_a = forces
    _bank_force_kernel(q, v, ddq, segments, a_q, a_v, minv, w, p, weight, jac_a, f, force_jac)
    n, nz, ny = H.shape
    nq = nz - 2
    nx, ip = 2 * nq, ny - 2  # the robot's state, then the offset of f_z; the push at ip
    width = force_jac.shape[2]
    e = np.empty((n, nz))
    Ts = np.empty((n, nz, nz))
    CP = np.empty((2, nq, nq))
    df = np.empty(2)
    for j in range(n):
        for row in range(2):
            for b in range(nx):
                H[j, nq + row, b] = force_jac[j, row, b]
            H[j, nq + row, ip] = force_jac[j, row, width - 2]
            H[j, nq + row, ip + 1] = force_jac[j, row, width - 1]
        Ts[j] = T
        for row in range(2):
            for a in range(nq):
                for b in range(nq):
                    acc = 0.0
                    for k in range(nq):
                        acc += curvature[row, a, k] * Ps[j, k, b]
                    CP[row, a, b] = acc
            acc = 0.0
            for a in range(nq):
                acc += CP[row, a, a]
            df[row] = 0.5 * acc
        for row in range(2):
            for col in range(2):
                acc = 0.0
                for a in range(nq):
                    for b in range(nq):
                        acc += CP[row, a, b] * CP[col, b, a]
                Ts[j, nq + row, nq + col] += 0.5 * acc
        for i in range(nz):
            if usable[i]:
                e[j, i] = z[i] - (ys[j, i] if i < nq else f[j, i - nq] + df[i - nq])
            else:
                e[j, i] = 0.0
        if usable[nz - 1]:
            e[j, nz - 1] -= ys[j, nx]  # f_z's offset
    idx = np.flatnonzero(usable)
    PHt, Ls, diag, nis_modes, picks = _innovations_kernel(Ps, H, Ts, e, idx)
    best = nis_modes.min() if idx.size else 0.0
    gated_mask = _gate_kernel(c, diag, e, idx, gate1)
    first_gated = 0
    for i in range(nz):
        first_gated += gated_mask[i]
    if best > onset or first_gated:
        for j in range(n):
            Ps[j, ip, ip] += onset_var
        PHt, Ls, diag, nis_modes, picks = _innovations_kernel(Ps, H, Ts, e, idx)
        gated_mask = _gate_kernel(c, diag, e, idx, gate1)
    gated = 0
    for i in range(nz):
        used[i] = usable[i] and not gated_mask[i]
        rejected[i] = rejected[i] + 1 if gated_mask[i] else 0
        gated += gated_mask[i]
    if gated:
        idx = np.flatnonzero(used)
        PHt, Ls, diag, nis_modes, picks = _innovations_kernel(Ps, H, Ts, e, idx)
    # At an onset the likelihoods rank the modes by how far their vague push
    # prior spreads (the largest df/dp wins), not by the location: they wait.
    locate_now = math.inf if best > onset or first_gated else locate**2
    nis = _update_kernel(
        ys, Ps, H, Ts, e, idx, PHt, Ls, nis_modes, picks, c, r_max, mode_floor, locate_now, mu
    )
    none = (math.nan, math.nan)
    if not math.isfinite(nis):
        return _SINGULAR, nis, gated, best, first_gated, none, none
    for i in range(nz):
        acc = 0.0
        for j in range(n):
            acc += mu[j] * e[j, i]
        e_mix[i] = acc if math.isfinite(acc) else 0.0
    if used[:nq].all():
        q_good[:] = z[:nq]
    if rejected.max() >= reinit_after:
        return _REJECTED, nis, gated, best, first_gated, none, none
    for j in range(n):
        for a in range(ny):
            if not (limits[0, a] <= ys[j, a] <= limits[1, a] and 0.0 < Ps[j, a, a] < limits[2, a]):
                return _DIVERGED, nis, gated, best, first_gated, none, none
    bias = _combine_kernel(mu, ys, Ps, nx, y, var, cov)
    return 0, nis, gated, best, first_gated, bias, _estimate_kernel(y, r_max, x)


@numba.njit(cache=True)
def _estimate_kernel(y: np.ndarray, r_max: float, x: np.ndarray) -> tuple[float, float]:
    """The state of ``y = (x, p, r)`` (ny,) into ``x`` (nx,); returns ``p`` [N], ``r`` [m].

    ``r`` onto the link, ``[0, r_max]``.
    """
    nx = x.shape[0]
    for a in range(nx):
        x[a] = y[a]
    return y[nx], min(max(y[nx + 1], 0.0), r_max)


@numba.njit(cache=True)
def _combine_kernel(
    mu: np.ndarray,
    ys: np.ndarray,
    Ps: np.ndarray,
    skip: int,
    y: np.ndarray,
    var: np.ndarray,
    P: np.ndarray,
) -> tuple[float, float]:
    """The mixture's mean ``sum_j mu_j y_j`` and covariance, component ``skip`` apart.

    ``P = sum_j mu_j (P_j + dy_j dy_j')``, ``dy_j = y_j - y``, from ``mu``
    (n,), ``ys`` (n, nm) and ``Ps`` (n, nm, nm), into ``y``, its diagonal
    ``var`` (nm - 1,) and ``P`` (nm - 1, nm - 1), without component ``skip``
    (the offset of ``f_z``), whose mean and standard deviation are returned.
    """
    n, nm = ys.shape
    mean = np.empty(nm)
    for a in range(nm):
        acc = 0.0
        for j in range(n):
            acc += mu[j] * ys[j, a]
        mean[a] = acc
    skipped = (0.0, 0.0)
    for a in range(nm):
        if a == skip:
            acc = 0.0
            for j in range(n):
                d = ys[j, a] - mean[a]
                acc += mu[j] * (Ps[j, a, a] + d * d)
            skipped = (mean[a], math.sqrt(acc))
            continue
        ka = a if a < skip else a - 1
        y[ka] = mean[a]
        for b in range(a, nm):
            if b == skip:
                continue
            kb = b if b < skip else b - 1
            acc = 0.0
            for j in range(n):
                acc += mu[j] * (Ps[j, a, b] + (ys[j, a] - mean[a]) * (ys[j, b] - mean[b]))
            P[ka, kb] = acc
            P[kb, ka] = acc
        var[ka] = P[ka, ka]
    return skipped
