"""Robot model: dynamics against a closed-form Lagrangian, Jacobians against finite differences."""

import math
from pathlib import Path

import numpy as np
import pytest

import rt_balance as rb
from rt_balance.robot import (
    INTEGRATORS,
    RobotModelError,
    _bank_force_kernel,
    _bank_terms_kernel,
    bundled_urdf,
)

# Table I of the paper, written out independently of the URDF.
L1, L2, LC1, LC2 = 0.661, 0.653, 0.430, 0.141
M1, M2, I1, I2 = 19.474, 29.492, 0.696, 1.03356
G = 9.81


def lagrangian_acceleration(x, u, p, r, link=1):
    """Closed-form two-link dynamics M qdd + c + G = u + J^T F, positive angles lean back."""
    q1, q2, v1, v2 = x
    c2, s2 = math.cos(q2), math.sin(q2)
    phi1, phi2 = q1, q1 + q2
    m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
    m22 = I2 + M2 * LC2**2
    h = -M2 * L1 * LC2 * s2
    cor = np.array([h * (2 * v1 * v2 + v2**2), -h * v1**2])
    grav = np.array(
        [
            -M1 * G * LC1 * math.sin(phi1) - M2 * G * (L1 * math.sin(phi1) + LC2 * math.sin(phi2)),
            -M2 * G * LC2 * math.sin(phi2),
        ]
    )
    if link == 1:
        tau_push = p * np.array([-L1 * math.cos(phi1) - r * math.cos(phi2), -r * math.cos(phi2)])
    else:
        tau_push = p * np.array([-r * math.cos(phi1), 0.0])
    mass = np.array([[m11, m12], [m12, m22]])
    return np.linalg.solve(mass, u + tau_push - cor - grav)


def lagrangian_ankle_force(x, u, p, r):
    """Newton on the whole body: f = sum m_i a_ci - F_push + (0, m g)."""
    a = lagrangian_acceleration(x, u, p, r)
    phi = np.array([x[0], x[0] + x[1]])
    w = np.array([x[2], x[2] + x[3]])
    al = np.array([a[0], a[0] + a[1]])

    def acc(k, ell):
        return ell * np.array(
            [
                -math.cos(phi[k]) * al[k] + math.sin(phi[k]) * w[k] ** 2,
                -math.sin(phi[k]) * al[k] - math.cos(phi[k]) * w[k] ** 2,
            ]
        )

    a1 = acc(0, LC1)
    a2 = acc(0, L1) + acc(1, LC2)
    return M1 * a1 + M2 * a2 + np.array([-p, (M1 + M2) * G])


@pytest.fixture(scope="module")
def robot():
    return rb.Robot.paper()


def random_points(robot, rng, n, near_limits=False):
    for _ in range(n):
        if near_limits:
            side = rng.choice([0, 1], size=2)
            q = np.where(side, robot.q_upper - 1e-3, robot.q_lower + 1e-3)
        else:
            q = rng.uniform(robot.q_lower, robot.q_upper)
        v = rng.uniform(-robot.v_max, robot.v_max)
        u = rng.uniform(-robot.u_max, robot.u_max)
        p = rng.uniform(-80, 80)
        r = rng.uniform(0, robot.head)
        yield np.concatenate((q, v)), u, p, r


def test_table_one_loaded(robot):
    assert robot.nq == robot.nv == robot.nu == 2
    np.testing.assert_allclose(robot.lengths, [L1, L2])
    np.testing.assert_allclose(robot.total_mass, M1 + M2)
    np.testing.assert_allclose(robot.q_lower, [-0.52, -2.18])
    np.testing.assert_allclose(robot.q_upper, [0.79, 0.52])
    np.testing.assert_allclose(robot.v_max, [4.6, 7.7])
    np.testing.assert_allclose(robot.u_max, [50, 157])
    assert robot.foot.length == 0.2
    assert robot.head == L2


def test_dynamics_match_lagrangian(robot):
    rng = np.random.default_rng(0)
    for x, u, p, r in random_points(robot, rng, 200):
        np.testing.assert_allclose(
            robot.acceleration(x, u, p, r), lagrangian_acceleration(x, u, p, r), atol=1e-9
        )
        np.testing.assert_allclose(
            robot.ankle_force(x, u, p, r), lagrangian_ankle_force(x, u, p, r), atol=1e-9
        )


def test_push_on_the_leg(robot):
    leg = rb.Robot.paper(push_link="leg")
    rng = np.random.default_rng(1)
    for x, u, p, r in random_points(robot, rng, 50):
        r = r * L1 / L2
        np.testing.assert_allclose(
            leg.acceleration(x, u, p, r), lagrangian_acceleration(x, u, p, r, link=0), atol=1e-9
        )


def test_push_matches_pinocchio_external_force(robot):
    """The generalised push equals what a world-horizontal Pinocchio fext produces."""
    import pinocchio as pin

    rng = np.random.default_rng(2)
    model, data = robot.model, robot.model.createData()
    for x, u, p, r in random_points(robot, rng, 20):
        q, v = x[:2], x[2:]
        pin.forwardKinematics(model, data, q)
        oMi = data.oMi[2]
        point_local = np.array([0.0, 0.0, r])
        f_local = oMi.rotation.T @ np.array([p, 0.0, 0.0])
        fext = pin.StdVec_Force()
        for _ in range(model.njoints):
            fext.append(pin.Force.Zero())
        fext[2] = pin.Force(f_local, np.cross(point_local, f_local))
        a = pin.aba(model, data, q, v, u, fext)
        np.testing.assert_allclose(robot.acceleration(x, u, p, r), a, atol=1e-9)


def central_difference(fun, z, h=1e-6):
    """Central differences, each step scaled to its variable (h * max(1, |z_i|))."""
    z = np.atleast_1d(np.asarray(z, dtype=float))
    cols = []
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = h * max(1.0, abs(z[i]))
        cols.append((fun(z + e) - fun(z - e)) / (2 * e[i]))
    return np.stack(cols, axis=-1)


def assert_jacobian(analytic, numeric, what):
    analytic = np.asarray(analytic).reshape(numeric.shape)
    err = np.linalg.norm(analytic - numeric) / max(np.linalg.norm(numeric), 1e-3)
    assert err <= 1e-6, f"{what}: relative error {err:.2e}"


@pytest.mark.parametrize("near_limits", [False, True])
def test_step_jacobians(robot, near_limits):
    rng = np.random.default_rng(3 + near_limits)
    for x, u, p, r in random_points(robot, rng, 30, near_limits):
        r = min(r, robot.head - 1e-5)
        d = robot.step_derivatives(x, u, p, r)
        np.testing.assert_allclose(d.x_next, robot.step(x, u, p, r), atol=1e-14)
        assert_jacobian(d.fx, central_difference(lambda z: robot.step(z, u, p, r), x), "fx")
        assert_jacobian(d.fu, central_difference(lambda z: robot.step(x, z, p, r), u), "fu")
        assert_jacobian(d.fp, central_difference(lambda z: robot.step(x, u, z[0], r), p), "fp")
        assert_jacobian(d.fr, central_difference(lambda z: robot.step(x, u, p, z[0]), r), "fr")


@pytest.mark.parametrize("near_limits", [False, True])
def test_ankle_force_jacobians(robot, near_limits):
    rng = np.random.default_rng(5 + near_limits)
    for x, u, p, r in random_points(robot, rng, 30, near_limits):
        r = min(r, robot.head - 1e-5)
        d = robot.ankle_force_derivatives(x, u, p, r)
        np.testing.assert_allclose(d.f, robot.ankle_force(x, u, p, r), atol=1e-10)
        f = robot.ankle_force
        assert_jacobian(d.dx, central_difference(lambda z: f(z, u, p, r), x), "dx")
        assert_jacobian(d.du, central_difference(lambda z: f(x, z, p, r), u), "du")
        assert_jacobian(d.dp, central_difference(lambda z: f(x, u, z[0], r), p), "dp")
        assert_jacobian(d.dr, central_difference(lambda z: f(x, u, p, z[0]), r), "dr")


def test_ankle_force_hessian_matches_the_closed_form(robot):
    """Second differences of the closed-form Newton force (no Pinocchio), step 1e-4.

    Their own error is about 1e-5 N per unit^2 (rounding over h^2), against
    Hessian entries up to about 900 (the ankle angle's in f_z).
    """
    rng = np.random.default_rng(8)
    h = 1e-4
    for x, u, p, r in random_points(robot, rng, 8):
        hessian = robot.ankle_force_hessian(x, u, p, r)
        assert hessian.shape == (2, 4, 4)
        np.testing.assert_array_equal(hessian, hessian.transpose(0, 2, 1))
        expected = np.empty_like(hessian)
        for i in range(4):
            for j in range(4):
                di, dj = h * np.eye(4)[i], h * np.eye(4)[j]
                expected[:, i, j] = (
                    lagrangian_ankle_force(x + di + dj, u, p, r)
                    - lagrangian_ankle_force(x + di - dj, u, p, r)
                    - lagrangian_ankle_force(x - di + dj, u, p, r)
                    + lagrangian_ankle_force(x - di - dj, u, p, r)
                ) / (4 * h * h)
        np.testing.assert_allclose(hessian, expected, atol=1e-3)


def test_ankle_force_is_affine_in_u(robot):
    rng = np.random.default_rng(7)
    for x, u, p, r in random_points(robot, rng, 10):
        d = robot.ankle_force_derivatives(x, u, p, r)
        u2 = rng.uniform(-robot.u_max, robot.u_max)
        np.testing.assert_allclose(robot.ankle_force(x, u2, p, r), d.f + d.du @ (u2 - u), atol=1e-9)


def test_equilibrium_check_value(robot):
    eq = robot.equilibrium(42.0, 0.653)
    np.testing.assert_allclose(eq.x[:2], [0.1012, 0.4907], atol=5e-5)
    np.testing.assert_array_equal(eq.x[2:], 0.0)
    np.testing.assert_allclose(eq.u, 0.0, atol=1e-9)
    np.testing.assert_allclose(robot.step(eq.x, eq.u, 42.0, 0.653), eq.x, atol=1e-12)


def test_equilibrium_at_a_joint_limit_holds_least_torque(robot):
    """Past 42 N or so the zero-torque hip angle would break the 0.52 rad limit."""
    p, r = 60.0, robot.head
    eq = robot.equilibrium(p, r)
    assert eq.x[1] == pytest.approx(robot.q_upper[1])
    assert np.linalg.norm(eq.u) > 0.1
    np.testing.assert_allclose(robot.step(eq.x, eq.u, p, r), eq.x, atol=1e-12)
    # No posture inside the limits holds the push with less torque.
    grid = np.stack(np.meshgrid(np.linspace(-0.52, 0.79, 131), np.linspace(-2.18, 0.52, 271)), -1)
    best = min(np.linalg.norm(robot.static_torque(q, p, r)[0]) for q in grid.reshape(-1, 2))
    assert np.linalg.norm(eq.u) <= best + 1e-9


def test_ankle_force_check_values(robot):
    x0, u0 = np.zeros(4), np.zeros(2)
    np.testing.assert_allclose(robot.ankle_force(x0, u0), [0.0, (M1 + M2) * G], atol=1e-9)
    for p, r in [(42.0, 0.653), (-30.0, 0.3), (20.0, 0.1)]:
        eq = robot.equilibrium(p, r)
        np.testing.assert_allclose(
            robot.ankle_force(eq.x, eq.u, p, r), [-p, (M1 + M2) * G], atol=1e-9
        )


def test_cop_and_fall(robot):
    x0 = np.zeros(4)
    fz = (M1 + M2) * G
    assert robot.cop(x0, np.zeros(2)) == pytest.approx(0.0)
    assert robot.tilt_margin(x0, np.array([0.05 * fz, 0.0])) == pytest.approx(0.05)
    assert robot.fell(x0, np.zeros(2)) is None
    assert "foot tilted" in robot.fell(x0, np.array([0.11 * fz, 0.0]))
    assert "ankle" in robot.fell(np.array([0.8, 0, 0, 0]), np.zeros(2))
    assert "hip" in robot.fell(np.array([0, -2.2, 0, 0]), np.zeros(2))


def test_points(robot):
    pts = robot.points(np.zeros(2))
    np.testing.assert_allclose(pts["hip"], [0, L1])
    np.testing.assert_allclose(pts["head"], [0, L1 + L2])
    np.testing.assert_allclose(pts["com_torso"], [0, L1 + LC2])
    back = robot.points(np.array([0.1, 0.0]))
    assert back["head"][0] < 0  # positive angles lean back


def test_model_hash_changes_with_the_model(robot):
    assert robot.model_hash == rb.Robot.paper().model_hash
    assert robot.model_hash != rb.Robot.paper(foot=rb.Foot(length=0.25)).model_hash


# ------------------------------------------------------------------- bad input


def write(tmp_path, text):
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    return path


def paper_text():
    return Path(bundled_urdf("two_link")).read_text()


def test_missing_urdf(tmp_path):
    with pytest.raises(RobotModelError, match="not found"):
        rb.Robot.from_urdf(tmp_path / "nope.urdf")


def test_malformed_urdf(tmp_path):
    with pytest.raises(RobotModelError, match="could not be parsed"):
        rb.Robot.from_urdf(write(tmp_path, "<robot name='x'><link name='a'>"))


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        (
            '<axis xyz="0 -1 0"/>\n    <limit lower="-2.18"',
            '<axis xyz="1 0 0"/>\n    <limit lower="-2.18"',
            "about -y",
        ),
        ('<parent link="leg"/>', '<parent link="foot"/>', "stack"),
        (
            'type="fixed"',
            'type="revolute"><axis xyz="0 -1 0"/>'
            '<limit lower="-1" upper="1" velocity="1" effort="1"/',
            "head",
        ),
        ('<origin xyz="0 0 0.653"', '<origin xyz="0.1 0 0.653"', "head"),
        ('lower="-0.52" upper="0.79"', 'lower="0.1" upper="0.79"', "limits"),
        ('<origin xyz="0 0 0" rpy="0 0 0"/>', '<origin xyz="0 0 0" rpy="0 0.2 0"/>', "unrotated"),
        ('<origin xyz="0 0 0" rpy="0 0 0"/>', '<origin xyz="0 0.1 0" rpy="0 0 0"/>', "sagittal"),
    ],
)
def test_urdf_not_the_expected_chain(tmp_path, old, new, match):
    text = paper_text()
    assert old in text
    with pytest.raises(RobotModelError, match=match):
        rb.Robot.from_urdf(write(tmp_path, text.replace(old, new, 1)))


def test_push_off_the_link(robot):
    with pytest.raises(ValueError, match="off the torso"):
        robot.step(np.zeros(4), np.zeros(2), 10.0, 0.7)
    with pytest.raises(ValueError, match="off the torso"):
        robot.equilibrium(10.0, -0.1)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_inputs(robot, bad):
    with pytest.raises(ValueError, match="not finite"):
        robot.step(np.array([0, bad, 0, 0]), np.zeros(2))
    with pytest.raises(ValueError, match="not finite"):
        robot.step_derivatives(np.zeros(4), np.array([bad, 0]))
    with pytest.raises(ValueError, match="not finite"):
        robot.ankle_force(np.zeros(4), np.zeros(2), bad, 0.3)


def test_prediction_follows_the_continuous_dynamics(robot):
    """predict_derivatives against the closed-form Lagrangian integrated finely.

    Random states anywhere inside the joint, velocity and torque limits: RK4
    over one 10 ms step stays within 1e-5 (along a recovery, about 1e-7), a
    thousandth of the semi-implicit Euler step's error; the Taylor step's
    angles within 2e-5 rad, a five-hundredth of Euler's, its velocities a tenth;
    with its snap from the mid-step (``taylor_mid``) the angles within 2e-6 rad
    and the velocities a hundredth of Euler's.
    """
    rng = np.random.default_rng(11)
    err_rk4, err_euler, err_taylor, err_mid = [], [], [], []
    for x, u, p, r in random_points(robot, rng, 20, False):
        r = min(r, robot.head)
        fine = x.copy()
        h = robot.T / 200

        def rate(s, u=u, p=p, r=r):
            return np.concatenate((s[2:], lagrangian_acceleration(s, u, p, r)))

        for _ in range(200):  # midpoint rule, 0.05 ms: error ~1e-12
            fine = fine + h * rate(fine + 0.5 * h * rate(fine))
        d = robot.predict_derivatives(x, u, p, r)
        err_rk4.append(np.abs(d.x_next - fine).max())
        err_euler.append(np.abs(robot.step(x, u, p, r) - fine))
        t = robot.predict_derivatives(x, u, p, r, "taylor")
        err_taylor.append(np.abs(t.x_next - fine))
        m = robot.predict_derivatives(x, u, p, r, "taylor_mid")
        err_mid.append(np.abs(m.x_next - fine))
        s = robot.step_derivatives(x, u, p, r)
        for pred in (d, t, m):
            for a, b in ((pred.fx, s.fx), (pred.fu, s.fu), (pred.fp, s.fp), (pred.fr, s.fr)):
                np.testing.assert_array_equal(a, b)
    euler, taylor = np.array(err_euler).max(axis=0), np.array(err_taylor).max(axis=0)
    assert max(err_rk4) < 1e-5
    assert max(err_rk4) < 1e-3 * euler.max()
    nq = robot.nq
    assert taylor[:nq].max() < 2e-5  # measured 8.9e-6 rad (Euler 7.2e-3)
    assert taylor[:nq].max() < 2e-3 * euler[:nq].max()
    assert taylor[nq:].max() < 0.1 * euler[nq:].max()  # 3.5e-3 against 4.6e-2 rad/s
    mid = np.array(err_mid).max(axis=0)
    assert mid[:nq].max() < 2e-6
    assert mid[nq:].max() < 1e-2 * euler[nq:].max()  # 1.5e-4 rad/s; RK4 4e-6


def test_mid_step_snap_on_the_three_link_human():
    """``taylor_mid`` against RK4 of the model's own ABA in 50 substeps, on the stiff knee.

    The three-link human's fastest mode has ``omega T`` = 0.21 (the paper's
    robot 0.066), where the Taylor step alone errs by up to 8e-2 rad/s from
    these random states (0.6 of each joint's range, 0.3 of its velocity
    limit, half its torque, pushes anywhere on the torso); the snap from the
    mid-step brings it to a fifteenth (measured 2.1e-4 to 8.2e-6 rad, 8.3e-2 to
    5.7e-3 rad/s; RK4 1.4e-5 and 4.0e-3).
    """
    robot = rb.Robot.from_urdf(bundled_urdf("three_link_human"))
    nq, n, h = robot.nq, 50, robot.T / 50
    rng = np.random.default_rng(0)
    err = {"taylor": [], "taylor_mid": []}
    for _ in range(40):
        q = rng.uniform(0.6 * robot.q_lower, 0.6 * robot.q_upper)
        v = rng.uniform(-0.3, 0.3, nq) * robot.v_max
        u = rng.uniform(-0.5, 0.5, robot.nu) * robot.u_max
        x, p, r = np.concatenate((q, v)), rng.uniform(-60, 60), rng.uniform(0, robot.head)

        def rate(s, u=u, p=p, r=r):
            return np.concatenate((s[nq:], robot.acceleration(s, u, p, r)))

        fine = x.copy()
        for _ in range(n):
            k1 = rate(fine)
            k2 = rate(fine + 0.5 * h * k1)
            k3 = rate(fine + 0.5 * h * k2)
            fine = fine + h / 6 * (k1 + 2 * k2 + 2 * k3 + rate(fine + h * k3))
        for name, errs in err.items():
            errs.append(np.abs(robot.predict_derivatives(x, u, p, r, name).x_next - fine))
    taylor, mid = (np.array(e).max(axis=0) for e in err.values())
    assert mid[:nq].max() < 0.1 * taylor[:nq].max()
    assert mid[nq:].max() < 0.1 * taylor[nq:].max()


def bank_split(robot, xs, u, p, r):
    """The filters' bank at xs (n, nx): the checked split, then ABA's derivatives (as PushImm)."""
    b = robot._bank(xs.shape[0])
    b.u[:] = u
    args = (robot._chain, robot.push_link, robot._r_limit, b.q, b.v, b.tau, b.w)
    if not _bank_terms_kernel(xs, b.u, p, r, *args):
        robot._check_many(xs, u, p, r)
    b.derivatives()
    return b


def bank_predict(robot, xs, u, p, r, integrator, x_next, jac):
    """The filters' bank path of predict_derivatives_many."""
    robot._bank_predict(bank_split(robot, xs, u, p, r), xs, u, p, r, integrator, x_next, jac)


def bank_force(robot, xs, u, p, r, f, jac):
    """The filters' bank path of ankle_force_derivatives_many."""
    b = bank_split(robot, xs, u, p, r)
    args = (b.q, b.v, b.ddq, robot._segments, b.a_q, b.a_v, b.minv, b.w, p, robot._weight)
    _bank_force_kernel(*args, b.jac_a, f, jac)


@pytest.mark.parametrize("name", ["two_link", "three_link_human"])
def test_filter_fast_paths_are_the_public_methods(name):
    """The filters' allocation-free paths against the public methods.

    The bank's prediction (:meth:`Robot._bank_predict`, every integrator; one
    Pinocchio call on a tree of copies, whose dense products sum the same
    terms in another order) to 1e-12 of each row's largest entry, at a bank of
    one point (the EKF's) and of twelve (the IMM's); the bank's force (the
    centre of mass in closed form, not Pinocchio's centroidal derivatives) to
    1e-12 as well (measured 1.5e-13 on the three-link model). Including the
    errors: a non-finite value or a push off the link raises the same ValueError.
    """
    robot = rb.Robot.from_urdf(bundled_urdf(name))
    nx, nu = robot.nx, robot.nu
    x_next, step_jac = np.empty(nx), np.empty((nx, nx + nu + 2))
    f, force_jac = np.empty(2), np.empty((2, nx + nu + 2))
    for x, u, p, r in random_points(robot, np.random.default_rng(5), 200):
        r = min(r, float(robot.lengths[robot.push_link]))
        one = x[None], u, np.array([p]), np.array([r])
        d = robot.step_derivatives(x, u, p, r)
        bank_predict(robot, *one, "euler", x_next[None], step_jac[None])
        assert_close_rows(x_next[None], d.x_next[None])
        assert_close_rows(step_jac, np.column_stack((d.fx, d.fu, d.fp, d.fr)))
        a = robot.ankle_force_derivatives(x, u, p, r)
        bank_force(robot, *one, f[None], force_jac[None])
        assert_close_rows(f[None], a.f[None])
        assert_close_rows(force_jac, np.column_stack((a.dx, a.du, a.dp, a.dr)))
    points = list(random_points(robot, np.random.default_rng(6), 12))
    xs = np.array([pt[0] for pt in points])
    p = np.array([pt[2] for pt in points])
    r = np.minimum([pt[3] for pt in points], float(robot.lengths[robot.push_link]))
    u = points[0][1]
    for integrator in INTEGRATORS:
        want = robot.predict_derivatives_many(xs, u, p, r, integrator)
        got = np.empty_like(want[0]), np.empty_like(want[1])
        bank_predict(robot, xs, u, p, r, integrator, *got)
        assert_close_rows(got[0], want[0])
        assert_close_rows(got[1].reshape(-1, nx + nu + 2), want[1].reshape(-1, nx + nu + 2))
    want = robot.ankle_force_derivatives_many(xs, u, p, r)
    got = np.empty_like(want[0]), np.empty_like(want[1])
    bank_force(robot, xs, u, p, r, *got)
    assert_close_rows(got[0], want[0])
    assert_close_rows(got[1].reshape(-1, nx + nu + 2), want[1].reshape(-1, nx + nu + 2))
    for fast, extra in ((bank_predict, ("rk4",)), (bank_force, ())):
        bad = xs.copy()
        bad[3, 1] = math.nan
        with pytest.raises(ValueError, match="not finite"):
            fast(robot, bad, u, p, r, *extra, *got)
        with pytest.raises(ValueError, match="off the"):
            fast(robot, xs, u, p, r + 5.0, *extra, *got)


def assert_close_rows(got, want, tol=1e-12):
    """Each row of ``got`` within ``tol`` of the largest entry of the same row of ``want``."""
    scale = np.abs(want).max(axis=1, keepdims=True)
    assert np.all(np.abs(got - want) <= tol * scale), np.abs(got - want).max()
