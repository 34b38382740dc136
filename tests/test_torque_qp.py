"""Torque QP: every limit met, checked independently of the QP, also when the QP fails."""

import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize

import rt_balance as rb
from rt_balance.plant import PushProfile, SimulatedRobot
from rt_balance.torque_qp import TorqueQP, foot_rows, foot_rows_end
from rt_balance.trajopt.problem import F_Z_MIN

ROBOT = rb.Robot.paper()
TOL = 1e-7


def independent_rows(x, p, r, margin=0.0):
    """Foot limits G u <= h built from ankle_force at the unit torques (f is affine in u)."""
    foot = ROBOT.foot
    h_a = foot.ankle_height
    nu = ROBOT.nu
    f0 = ROBOT.ankle_force(x, np.zeros(nu), p, r)
    J = np.column_stack([ROBOT.ankle_force(x, np.eye(nu)[i], p, r) - f0 for i in range(nu)])
    e0 = np.eye(nu)[0]
    # moment = tau_a - h f_x
    m_u, m_c = e0 - h_a * J[0], -h_a * f0[0]
    toe, heel = foot.toe - margin, foot.heel + margin
    G = np.vstack((m_u - toe * J[1], heel * J[1] - m_u, -J[1]))
    h = np.array([toe * f0[1] - m_c, m_c - heel * f0[1], f0[1] - F_Z_MIN])
    return G, h


def end_state(x, u, p, r, u_prev):
    """The QP's state at the end of the step: the Taylor step with u_prev held
    (Robot.predict_derivatives), moved by the slopes of the step with the
    accelerations held, dq1/du = T^2/2 M^-1 and dv1/du = T M^-1 (Robot.acceleration
    at u and u_prev: the accelerations are exactly affine in u)."""
    T = ROBOT.T
    x1 = ROBOT.predict_derivatives(x, u_prev, p, r, integrator="taylor").x_next
    da = ROBOT.acceleration(x, u, p, r) - ROBOT.acceleration(x, u_prev, p, r)
    return x1 + np.concatenate((0.5 * T * T * da, T * da))


def end_rows(x, p, r, margin, u_prev):
    """The same rows at the end of the step, f(x1(u), u) on the QP's end state, by
    central differences at u_prev."""
    foot = ROBOT.foot
    nu = ROBOT.nu

    def force(u):
        return ROBOT.ankle_force(end_state(x, u, p, r, u_prev), u, p, r)

    f0 = force(u_prev)
    eps = 1e-4
    J = np.column_stack(
        [(force(u_prev + eps * e) - force(u_prev - eps * e)) / (2 * eps) for e in np.eye(nu)]
    )
    c = f0 - J @ u_prev
    e0 = np.eye(nu)[0]
    m_u, m_c = e0 - foot.ankle_height * J[0], -foot.ankle_height * c[0]
    toe, heel = foot.toe - margin, foot.heel + margin
    G = np.vstack((m_u - toe * J[1], heel * J[1] - m_u, -J[1]))
    h = np.array([toe * c[1] - m_c, m_c - heel * c[1], c[1] - F_Z_MIN])
    return G, h


def stopping_speed(room, brake, T):
    """Largest |v+| from which a joint stops within room [rad] after a step of T, by bisection.

    The condition of the joint rows, ``v+^2 <= 2 brake (room - T |v+|)``, solved
    numerically (the QP uses the closed-form root).
    """
    if room <= 0.0:
        return 0.0
    lo, hi = 0.0, room / T
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid * mid <= 2.0 * brake * (room - T * mid) else (lo, mid)
    return lo


def stop_rows(x, p, r, u_prev, brake=30.0, margin=0.01):
    """Joint rows G u <= h: accelerations from Robot.acceleration at unit torques (affine in u)."""
    nq, nu, T = ROBOT.nq, ROBOT.nu, ROBOT.T
    a0 = ROBOT.acceleration(x, np.zeros(nu), p, r)
    J = np.column_stack([ROBOT.acceleration(x, np.eye(nu)[i], p, r) - a0 for i in range(nu)])
    G, h = [], []
    for j in range(nq):
        q, v = x[j], x[nq + j]
        v_low = -stopping_speed(q - ROBOT.q_lower[j] - margin, brake, T)
        v_high = stopping_speed(ROBOT.q_upper[j] - margin - q, brake, T)
        # v+ = v + T (a0 + J u) within [v_low, v_high]
        G += [-J[j], J[j]]
        h += [a0[j] - (v_low - v) / T, (v_high - v) / T - a0[j]]
    return np.array(G), np.array(h)


def all_rows(x, p, r, margin, u_prev, joints=True):
    G0, h0 = independent_rows(x, p, r, margin)
    G1, h1 = end_rows(x, p, r, margin, u_prev)
    if not joints:
        return np.vstack((G0, G1)), np.concatenate((h0, h1))
    G2, h2 = stop_rows(x, p, r, u_prev)
    return np.vstack((G0, G1, G2)), np.concatenate((h0, h1, h2))


def feasible(x, p, r, margin, u_prev=None, joints=False):
    """True if some torque in the box meets the foot rows (an LP, scipy's HiGHS).

    With u_prev, the end-of-step rows too; with joints, the joint rows as well.
    """
    if u_prev is None:
        G, h = independent_rows(x, p, r, margin)
    else:
        G, h = all_rows(x, p, r, margin, u_prev, joints)
    bounds = [(-m, m) for m in ROBOT.u_max]
    res = linprog(np.zeros(ROBOT.nu), A_ub=G, b_ub=h - 1e-5, bounds=bounds, method="highs")
    return res.status == 0


def check_limits(u, x, p, r):
    """Every limit, from Robot.ankle_force at the command itself (not the QP's rows)."""
    assert u.shape == (ROBOT.nu,)
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= ROBOT.u_max + 1e-12)
    fx, fz = ROBOT.ankle_force(x, u, p, r)
    assert fz >= F_Z_MIN - TOL
    moment = u[0] - ROBOT.foot.ankle_height * fx
    assert ROBOT.foot.heel * fz - TOL <= moment <= ROBOT.foot.toe * fz + TOL


def reference_projection(u_des, x, p, r, margin, u_prev, joints=True):
    """Nearest torque inside the limits by scipy's SLSQP (an independent solver)."""
    G, h = all_rows(x, p, r, margin, u_prev, joints)
    cons = [{"type": "ineq", "fun": lambda u: h - G @ u, "jac": lambda u: -G}]
    bounds = [(-m, m) for m in ROBOT.u_max]
    start = np.clip(u_des, -ROBOT.u_max, ROBOT.u_max)
    res = minimize(
        lambda u: float((u - u_des) @ (u - u_des)),
        start,
        jac=lambda u: 2 * (u - u_des),
        bounds=bounds,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 200},
    )
    return res.x


finite = {"allow_nan": False, "allow_infinity": False}
states = st.tuples(
    st.floats(ROBOT.q_lower[0], ROBOT.q_upper[0], **finite),
    st.floats(ROBOT.q_lower[1], ROBOT.q_upper[1], **finite),
    st.floats(-ROBOT.v_max[0], ROBOT.v_max[0], **finite),
    st.floats(-ROBOT.v_max[1], ROBOT.v_max[1], **finite),
).map(np.array)
torques = st.tuples(st.floats(-400, 400, **finite), st.floats(-400, 400, **finite)).map(np.array)
pushes = st.tuples(st.floats(-80, 80, **finite), st.floats(0.0, ROBOT.head, **finite))


def failing(qp):
    """``qp`` with proxsuite made to fail at every call (a non-finite answer)."""
    qp._proxsuite = lambda u, A, b: (np.full(ROBOT.nu, np.nan), "non_finite")
    return qp


def _check_case(qp, u_des, x, push, u_prev):
    p, r = push
    res = qp.solve(u_des, x, p, r, u_prev)
    assert np.all(np.isfinite(res.u))
    assert np.all(np.abs(res.u) <= ROBOT.u_max)
    if feasible(x, p, r, qp.cop_margin):
        # Every limit at the estimate is met whenever some torque meets them.
        assert res.status != "infeasible"
        check_limits(res.u, x, p, r)
    for joints in (True, False):
        if feasible(x, p, r, qp.cop_margin, u_prev, joints):
            # With the end-of-step rows too (and the joint rows, when they admit a
            # torque): optimal, no farther from u_des than an independent solver's answer.
            bad = ("infeasible", "end_infeasible") + (("joint_infeasible",) if joints else ())
            assert res.status not in bad
            G, h = all_rows(x, p, r, qp.cop_margin, u_prev, joints)
            assert np.all(G @ res.u <= h + 1e-5)
            ref = reference_projection(u_des, x, p, r, qp.cop_margin, u_prev, joints)
            assert np.linalg.norm(res.u - u_des) <= np.linalg.norm(ref - u_des) + 1e-4
            break
    return res


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u_des=torques, x=states, push=pushes, u_prev=torques)
def test_qp_output_meets_every_limit(u_des, x, push, u_prev):
    qp = TorqueQP(ROBOT, relinearise=False)  # the reference's end rows are linearised at u_prev
    _check_case(qp, u_des, x, push, np.clip(u_prev, -ROBOT.u_max, ROBOT.u_max))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u_des=torques, x=states, push=pushes)
def test_fallback_meets_every_limit_when_the_qp_fails(u_des, x, push):
    qp = failing(TorqueQP(ROBOT, relinearise=False))
    res = _check_case(qp, u_des, x, push, np.zeros(ROBOT.nu))
    inside = np.all(np.abs(u_des) <= ROBOT.u_max) and res.status == "solved"
    assert res.fallback or inside
    assert qp.fallbacks == (1 if res.fallback else 0)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u_des=torques, x=states, push=pushes)
def test_fallback_when_proxsuite_stops_at_its_iteration_limit(u_des, x, push):
    qp = TorqueQP(ROBOT, max_iter=1, relinearise=False)
    _check_case(qp, u_des, x, push, np.zeros(ROBOT.nu))


def test_active_limits_are_named():
    qp = TorqueQP(ROBOT, relinearise=False)  # (linearised at the answer, toe_end binds first)
    x = np.zeros(ROBOT.nx)
    res = qp.solve(np.array([200.0, 0.0]), x, 0.0, ROBOT.head, np.zeros(2))
    assert res.status == "solved" and not res.fallback
    assert "toe" in res.active and not {"heel", "lift", "ankle_max"} & set(res.active)
    check_limits(res.u, x, 0.0, ROBOT.head)
    # The CoP sits at the toe less the margin.
    assert ROBOT.cop(x, res.u, 0.0, ROBOT.head) == pytest.approx(
        ROBOT.foot.toe - qp.cop_margin, abs=1e-6
    )
    res = qp.solve(np.array([-200.0, 400.0]), x, 0.0, ROBOT.head, np.zeros(2))
    assert {"heel", "hip_max"} <= set(res.active) and "toe" not in res.active
    inside = qp.solve(np.array([3.0, -5.0]), x, 0.0, ROBOT.head, np.zeros(2))
    assert inside.active == () and np.allclose(inside.u, [3.0, -5.0])


def test_infeasible_limits_keep_the_box():
    """A state falling so fast that no torque in the box keeps the CoP on the sole."""
    x = np.array([0.0, 0.0, -4.5, -2.0])
    p, r = 0.0, ROBOT.head
    assert not feasible(x, p, r, 0.002)
    qp = TorqueQP(ROBOT)
    res = qp.solve(np.array([10.0, 10.0]), x, p, r, np.zeros(2))
    assert res.status == "infeasible" and res.fallback
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= ROBOT.u_max)


@pytest.mark.parametrize(
    "u_des, x, p, r",
    [
        (np.array([np.nan, 1.0]), np.zeros(4), 0.0, 0.3),
        (np.array([np.inf, -np.inf]), np.zeros(4), 10.0, 0.3),
        (np.array([1.0, 2.0]), np.array([np.nan, 0, 0, 0]), 0.0, 0.3),
        (np.array([100.0, 2.0]), np.zeros(4), np.nan, 0.3),
        (np.array([1.0, 2.0]), np.zeros(4), 0.0, 5.0),
        (np.array([1.0, 2.0, 3.0]), np.zeros(4), 0.0, 0.3),
    ],
)
def test_bad_input_gives_a_finite_torque_inside_the_box(u_des, x, p, r):
    qp = TorqueQP(ROBOT)
    res = qp.solve(u_des, x, p, r, np.zeros(2))
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= ROBOT.u_max)
    if math.isfinite(p) and np.all(np.isfinite(x)):
        check_limits(res.u, x, p, min(r, ROBOT.head))


def test_warm_started_solves_track_a_moving_target(yardstick):
    """Each warm-started answer is the cold answer (proxsuite's stale warm start is caught)."""
    qp = TorqueQP(ROBOT)
    rng = np.random.default_rng(5)
    x = np.array([0.05, 0.2, 0.1, -0.2])
    times = []
    for k in range(300):
        u_des = np.array([60.0 * math.sin(0.05 * k), 200.0 * math.cos(0.03 * k)])
        x = x + 0.02 * rng.standard_normal(4) * [0.1, 0.1, 1.0, 1.0]
        t0 = time.perf_counter()
        res = qp.solve(u_des, x, 20.0, ROBOT.head, np.zeros(2))
        times.append(time.perf_counter() - t0)
        yardstick.tick()
        cold = TorqueQP(ROBOT).solve(u_des, x, 20.0, ROBOT.head, np.zeros(2))
        assert res.status == "solved" and not res.fallback
        assert np.allclose(res.u, cold.u, atol=1e-5), k
        check_limits(res.u, x, 20.0, ROBOT.head)
    assert qp.fallbacks == 0
    # Guard: 5 reference workloads (tests/conftest.py), about 3x the 1.6 measured
    # (2.1 before the preallocated linearisation, 6.3 before the numba kernels).
    ratio = np.median(times) / yardstick.unit
    assert ratio < 5.0, f"{ratio:.1f} reference workloads"


def test_rejects_a_margin_wider_than_the_sole():
    with pytest.raises(ValueError, match="cop_margin"):
        TorqueQP(ROBOT, cop_margin=0.06)


def test_the_measured_force_anchors_the_foot_rows():
    """With a wrong estimate, the measured ankle force keeps the true CoP on the sole."""
    x_true = np.array([0.05, 0.3, -0.4, -1.5])
    x_hat = x_true + np.array([0.01, -0.02, 0.5, -3.0])
    p_true, p_hat = 42.0, 20.0
    u_prev = np.array([20.0, -30.0])
    f_meas = ROBOT.ankle_force(x_true, u_prev, p_true, ROBOT.head)
    u_des = np.array([200.0, 0.0])
    qp = TorqueQP(ROBOT, end_rows=False)  # the rows at the estimate only
    blind = qp.solve(u_des, x_hat, p_hat, ROBOT.head, u_prev)
    anchored = qp.solve(u_des, x_hat, p_hat, ROBOT.head, u_prev, f_meas)
    true_cop = ROBOT.cop(x_true, anchored.u, p_true, ROBOT.head)
    assert true_cop == pytest.approx(ROBOT.foot.toe - qp.cop_margin, abs=2e-4)
    assert ROBOT.cop(x_true, blind.u, p_true, ROBOT.head) < true_cop - 0.01
    # A non-finite measurement is ignored, not trusted.
    ignored = qp.solve(u_des, x_hat, p_hat, ROBOT.head, u_prev, np.array([np.nan, 1.0]))
    assert np.allclose(ignored.u, blind.u)


def test_a_loosening_limit_does_not_leave_a_stale_warm_start():
    """proxsuite accepts its previous point when a limit loosens; the QP must not."""
    qp = TorqueQP(ROBOT, end_rows=False, one_row=False)  # proxsuite at every step
    base = np.array([0.05, 0.3, -0.4, -1.5])
    u_prev = np.array([20.0, -30.0])
    for k in range(30):
        x = base + np.array([0.0, 0.0, 0.5, -3.0 + 0.1 * k])  # f_z grows: the toe row loosens
        res = qp.solve(np.array([200.0, 0.0]), x, 20.0, ROBOT.head, u_prev)
        cold = TorqueQP(ROBOT, end_rows=False, one_row=False).solve(
            np.array([200.0, 0.0]), x, 20.0, ROBOT.head, u_prev
        )
        assert np.allclose(res.u, cold.u, atol=1e-6), k
        assert "toe" in res.active
    assert qp.stale_warm_starts > 0


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u_des=torques, x=states, push=pushes, u_prev=torques)
def test_the_one_active_row_closed_form_gives_proxsuites_answer(u_des, x, push, u_prev):
    p, r = push
    u_prev = np.clip(u_prev, -ROBOT.u_max, ROBOT.u_max)
    closed = TorqueQP(ROBOT).solve(u_des, x, p, r, u_prev)
    prox = TorqueQP(ROBOT, one_row=False).solve(u_des, x, p, r, u_prev)
    assert np.allclose(closed.u, prox.u, rtol=0.0, atol=1e-6)


def test_a_single_active_row_skips_proxsuite():
    qp = TorqueQP(ROBOT, relinearise=False)  # one solve
    x = np.zeros(ROBOT.nx)
    res = qp.solve(np.array([200.0, 0.0]), x, 0.0, ROBOT.head, np.zeros(2))
    assert res.status == "solved" and not res.fallback and "toe" in res.active
    assert qp.closed_forms == 1 and not qp._initialised  # proxsuite never ran
    check_limits(res.u, x, 0.0, ROBOT.head)


@pytest.mark.parametrize(
    "x, within",
    [(np.zeros(4), 1e-5), (np.array([0.02, -0.3, 0.4, -2.0]), 1e-4)],
)
def test_the_end_rows_see_the_centre_of_pressure_the_plant_reaches(x, within):
    """The end-of-step rows at the torque they are linearised at put the centre of
    pressure where the 1 kHz plant holding that torque puts it: from standing
    under the 62.5 N head push at the library's first torque 0.003 mm off, from
    a state moving fast 0.05 mm; the optimiser's Euler step would put it 1.1 and
    4.0 mm off."""
    p, r = 62.5, ROBOT.head
    u = np.array([46.5946, -103.5016])  # the library's first torque under 62.5 N
    A, b = foot_rows_end(ROBOT, x, u, p, r)
    f_z = b[2] - A[2] @ u + F_Z_MIN
    cop_rows = ROBOT.foot.toe - (b[0] - A[0] @ u) / f_z
    plant = SimulatedRobot(ROBOT, PushProfile.constant(p, r), noise_std=0.0, x0=x)
    plant.apply(u)
    cop_plant = ROBOT.cop(plant.truth.x, u, p, r)
    assert cop_rows == pytest.approx(cop_plant, abs=within)
    assert abs(ROBOT.cop(ROBOT.step(x, u, p, r), u, p, r) - cop_plant) > 1e-3


def test_relinearised_end_rows_keep_the_plants_foot_flat_at_a_recoverys_first_torque():
    """From standing under the 62.5 N head push the library's first torque moves the
    torque by 100 N m: the end rows linearised at u_prev pass it, and the 1 kHz
    plant's centre of pressure ends the step past the toe; linearised again at that
    answer (relinearise) the command keeps it on the sole."""
    p, r = 62.5, ROBOT.head
    x, u_prev = np.zeros(4), np.zeros(2)
    u_des = np.array([46.5946, -103.5016])

    def end_cop(u):
        plant = SimulatedRobot(ROBOT, PushProfile.constant(p, r), noise_std=0.0)
        plant.apply(u)
        return ROBOT.cop(plant.truth.x, u, p, r)

    once = TorqueQP(ROBOT, relinearise=False).solve(u_des, x, p, r, u_prev)
    twice = TorqueQP(ROBOT).solve(u_des, x, p, r, u_prev)
    assert np.array_equal(once.u, u_des) and end_cop(once.u) > ROBOT.foot.toe
    assert "toe_end" in twice.active and not twice.fallback
    assert ROBOT.foot.toe - 0.002 < end_cop(twice.u) <= ROBOT.foot.toe
    check_limits(twice.u, x, p, r)


@pytest.mark.parametrize("qp_fails", [False, True])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u_des=torques, x=states, push=pushes, u_prev=torques)
def test_relinearised_output_meets_every_limit_at_the_estimate(qp_fails, u_des, x, push, u_prev):
    """The default QP (its end rows linearised again at the answer), also when
    proxsuite fails at every call."""
    p, r = push
    u_prev = np.clip(u_prev, -ROBOT.u_max, ROBOT.u_max)
    qp = failing(TorqueQP(ROBOT)) if qp_fails else TorqueQP(ROBOT)
    res = qp.solve(u_des, x, p, r, u_prev)
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= ROBOT.u_max)
    if feasible(x, p, r, 0.001):
        assert res.status != "infeasible"
        check_limits(res.u, x, p, r)


@settings(max_examples=50, deadline=None)
@given(x=states, push=pushes, u_prev=torques, offset=torques)
def test_rows_follow_the_robots_force_and_step_derivatives(x, push, u_prev, offset):
    """The QP's own linearisation gives the rows of Robot.ankle_force_derivatives chained
    with the end state's slopes (the end of the step: df/dx dx1/du + df/du at the Taylor
    step's x1, with dq1/du = T^2/2 M^-1 and dv1/du = T M^-1, half and all of
    Robot.step_derivatives')."""
    p, r = push
    u_prev = np.clip(u_prev, -ROBOT.u_max, ROBOT.u_max)
    f_offset = 0.01 * offset
    x1 = ROBOT.predict_derivatives(x, u_prev, p, r, integrator="taylor").x_next
    x1_du = ROBOT.step_derivatives(x, u_prev, p, r).fu.copy()
    x1_du[: ROBOT.nq] *= 0.5
    for rows, d, du in (
        (foot_rows, ROBOT.ankle_force_derivatives(x, u_prev, p, r), None),
        (foot_rows_end, ROBOT.ankle_force_derivatives(x1, u_prev, p, r), x1_du),
    ):
        slope = d.du if du is None else d.dx @ du + d.du
        c = d.f + f_offset - slope @ u_prev  # f(u) = c + slope u
        h, toe, heel = ROBOT.foot.ankle_height, ROBOT.foot.toe - 0.001, ROBOT.foot.heel + 0.001
        m_u = np.eye(ROBOT.nu)[0] - h * slope[0]
        G = np.vstack((m_u - toe * slope[1], heel * slope[1] - m_u, -slope[1]))
        g = np.array([toe * c[1] + h * c[0], -h * c[0] - heel * c[1], c[1] - F_Z_MIN])
        A, b = rows(ROBOT, x, u_prev, p, r, 0.001, f_offset)
        assert np.allclose(A, G, rtol=1e-10, atol=1e-10)
        assert np.allclose(b, g, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("hip, speed", [(-1.5, -6.5), (-1.8, -5.0), (-2.0, -3.5)])
def test_joint_rows_brake_a_hip_heading_for_its_flexion_limit(hip, speed):
    """A hip flexing fast near its limit gets the extension torque that lets it stop in time."""
    x = np.array([0.05, hip, 0.2, speed])
    zero = np.zeros(ROBOT.nu)
    res = TorqueQP(ROBOT).solve(zero, x, 0.0, ROBOT.head, zero)
    assert res.status == "solved" and "hip_low_stop" in res.active
    check_limits(res.u, x, 0.0, ROBOT.head)
    G, h = stop_rows(x, 0.0, ROBOT.head, zero)
    assert np.all(G @ res.u <= h + 1e-6)
    # After the step the hip can still stop, braking at 30 rad/s^2, 0.01 rad short of its limit.
    v_next = ROBOT.step(x, res.u)[3]
    q_next = ROBOT.step(x, res.u)[1]
    assert v_next**2 <= 2 * 30.0 * (q_next - ROBOT.q_lower[1] - 0.01) + 1e-6
    # Without the joint rows the same u_des is left alone and the hip cannot stop.
    free = TorqueQP(ROBOT, brake=None).solve(zero, x, 0.0, ROBOT.head, zero)
    assert np.allclose(free.u, zero) and not np.all(G @ free.u <= h + 1e-6)


def test_end_sigmas_keep_that_many_standard_deviations_of_the_estimate():
    """Given the estimate's covariance, the end rows keep end_sigmas standard deviations
    of their value at the answer: the first-order spread over (x, p, r) of the toe row
    at the step's end, passing through the force measured with u_prev applied, by
    central differences of foot_rows_end. A recovery's torque, 100 N m from u_prev,
    carries the state's error into that row (two standard deviations here: 0.08 N m,
    3 mm of centre of pressure); without the covariance the answer sits on the row."""
    x, u_prev = np.array([0.02, -0.3, 0.4, -2.0]), np.zeros(2)
    p, r = 62.5, ROBOT.head - 0.02
    u_des = np.array([46.5946, -103.5016])
    f_measured = ROBOT.ankle_force(x, u_prev, p, r)
    spread = np.random.default_rng(0).normal(size=(6, 6)) * np.array(
        [1e-3, 2e-3, 5e-3, 7e-3, 1.5, 0.02]
    )
    P = spread.T @ spread / 6.0
    res = TorqueQP(ROBOT, relinearise=True, end_sigmas=2.0).solve(
        u_des, x, p, r, u_prev, f_measured, P
    )
    assert "toe_end" in res.active and not res.fallback

    def toe_end(y, u=res.u):
        xy, py, ry = y[:4], float(y[4]), float(y[5])
        offset = f_measured - ROBOT.ankle_force(xy, u_prev, py, ry)
        A, b = foot_rows_end(ROBOT, xy, u, py, ry, 0.001, offset)
        return A[0] @ u - b[0]

    y = np.concatenate((x, [p, r]))
    step = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-4, 1e-6])
    g = np.array(
        [(toe_end(y + d) - toe_end(y - d)) / (2.0 * d[i]) for i, d in enumerate(np.diag(step))]
    )
    sigma = math.sqrt(g @ P @ g)
    assert sigma > 0.02
    assert toe_end(y) == pytest.approx(-2.0 * sigma, rel=0.05)
    plain = TorqueQP(ROBOT, relinearise=True).solve(u_des, x, p, r, u_prev, f_measured)
    assert abs(toe_end(y, plain.u)) < 0.1 * sigma
    for covariance in (None, np.full((6, 6), math.nan)):
        same = TorqueQP(ROBOT, relinearise=True, end_sigmas=2.0).solve(
            u_des, x, p, r, u_prev, f_measured, covariance
        )
        assert np.array_equal(same.u, plain.u)
