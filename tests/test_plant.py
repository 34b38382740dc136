"""Simulated robot: RK4 accuracy, push profiles, the measurement timing, noise, falls, replay."""

import math

import numpy as np
import pytest

import rt_balance as rb
from rt_balance.plant import Backend, PushProfile, ReplayBackend, SimulatedRobot, Truth

ROBOT = rb.Robot.paper()
HEAD = ROBOT.head


def one_step(substeps, x0, u, push):
    sim = SimulatedRobot(ROBOT, push, noise_std=0.0, substeps=substeps, x0=x0)
    sim.reset()
    sim.apply(u)
    return sim.x


def test_rk4_converges_at_fourth_order():
    x0 = np.array([0.1, -0.3, 0.8, -1.5])
    u = np.array([10.0, -30.0])
    push = PushProfile.constant(30.0, 0.4)
    exact = one_step(400, x0, u, push)
    e1 = np.abs(one_step(2, x0, u, push) - exact).max()
    e2 = np.abs(one_step(4, x0, u, push) - exact).max()
    assert e1 / e2 == pytest.approx(16.0, rel=0.3)
    # At 1 kHz the step is exact to far below the sensor noise.
    assert np.abs(one_step(10, x0, u, push) - exact).max() < 1e-8


@pytest.mark.parametrize("name", ["two_link", "three_link_human"])
def test_substeps_are_rk4_of_the_public_model(name):
    """The compiled substeps against RK4 written with :meth:`Robot.acceleration`.

    Each stage takes the push at its own time: a pulse ending inside a substep
    (at 4.5 ms, so the stages at 5 ms see no push) and one starting inside
    another; the second control step has one push throughout (looked up once).
    To 1e-12 of the state's largest entry over the two steps.
    """
    robot = rb.Robot.from_urdf(rb.robot.bundled_urdf(name))
    nq = robot.nq
    rng = np.random.default_rng(3)
    push = PushProfile(((0.0, 0.0045, 30.0, 0.3), (0.0062, 1.0, -20.0, 0.2)))
    for _ in range(5):
        x0 = np.concatenate((0.1 * rng.standard_normal(nq), rng.standard_normal(nq)))
        u = 10.0 * rng.standard_normal(robot.nu)
        sim = SimulatedRobot(robot, push, noise_std=0.0, x0=x0, tilt_tolerance=1.0)
        sim.reset()
        sim.apply(u)
        sim.apply(u)

        def rate(s, t):
            return np.concatenate((s[nq:], robot.acceleration(s, u, *push.at(t))))

        x, h = x0.copy(), robot.T / sim.substeps
        for j in range(2 * sim.substeps):
            t = (j // sim.substeps) * robot.T + (j % sim.substeps) * h
            k1 = rate(x, t)
            k2 = rate(x + 0.5 * h * k1, t + 0.5 * h)
            k3 = rate(x + 0.5 * h * k2, t + 0.5 * h)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + rate(x + h * k3, t + h))
        assert np.abs(sim.x - x).max() <= 1e-12 * np.abs(x).max()


def test_the_compiled_fall_screen_misses_no_fall():
    """:func:`rt_balance.plant._fall_kernel` flags every point :meth:`Robot.fell` calls a fall.

    Random points about the sole's edges and the joint limits. The screen may
    flag a standing point within 1e-9 m of an edge (the exact check decides;
    none of these is that near) and must never miss a fall: here it flags the
    425 falls of the 2000 points and nothing else.
    """
    from rt_balance.plant import _fall_kernel

    rng = np.random.default_rng(11)
    sim = SimulatedRobot(ROBOT, noise_std=0.0)
    flagged, falls = 0, 0
    for _ in range(2000):
        q = rng.uniform(ROBOT.q_lower - 0.05, ROBOT.q_upper + 0.05)
        x = np.concatenate((q, rng.standard_normal(ROBOT.nv)))
        u = rng.uniform(-ROBOT.u_max, ROBOT.u_max) * rng.choice([0.05, 0.3, 1.0])
        p, r = rng.uniform(-80.0, 80.0), rng.uniform(0.0, HEAD)
        a = ROBOT.acceleration(x, u, p, r)
        flag = _fall_kernel(q, x[ROBOT.nq :], a, u, p, sim._edge(), sim._fall_args)
        fell = ROBOT.fell(x, u, p, r) is not None
        assert flag or not fell, (x, u, p, r)
        flagged += flag
        falls += fell
    assert falls > 200 and flagged == falls


def test_fine_integration_is_close_to_the_controllers_discrete_model():
    x0 = np.array([0.05, 0.1, 0.2, -0.3])
    u = np.array([3.0, 5.0])
    fine = one_step(10, x0, u, PushProfile.constant(20.0, 0.5))
    euler = ROBOT.step(x0, u, 20.0, 0.5)
    assert 0.0 < np.abs(fine - euler).max() < 2e-3


def test_push_profiles():
    c = PushProfile.constant(42.0, HEAD)
    assert c.at(0.0) == (42.0, HEAD) and c.at(100.0) == (42.0, HEAD)
    pulse = PushProfile.pulse(50.0, HEAD, 0.5)
    assert pulse.at(0.0) == (50.0, HEAD)
    assert pulse.at(0.49) == (50.0, HEAD)
    assert pulse.at(0.5) == (0.0, HEAD)
    seq = PushProfile.sequence((15.0, 45.0, 25.0), HEAD, hold=2.0)
    assert [seq.at(t)[0] for t in (0.0, 1.99, 2.0, 3.99, 4.0, 50.0)] == [15, 15, 45, 45, 25, 25]
    late = PushProfile.pulse(10.0, 0.3, 1.0, start=1.0)
    assert late.at(0.5) == (0.0, 0.3) and late.at(1.5) == (10.0, 0.3)
    assert late.steady(0.0, 0.99) and late.steady(1.0, 1.5) and late.steady(2.0, 9.0)
    assert not late.steady(0.99, 1.0) and not late.steady(1.5, 2.0)
    imp = PushProfile.impulse((-0.5, 0.2))
    assert imp.at(0.0) == (0.0, 0.0)
    sim = SimulatedRobot(ROBOT, imp, noise_std=0.0)
    assert np.allclose(sim.x, [0.0, 0.0, -0.5, 0.2])


@pytest.mark.parametrize(
    "pulses",
    [
        ((0.0, 1.0, 10.0, 0.3), (0.5, 2.0, 10.0, 0.3)),
        ((1.0, 0.5, 10.0, 0.3),),
        ((0.0, 1.0, math.nan, 0.3),),
    ],
)
def test_bad_profiles_are_refused(pulses):
    with pytest.raises(ValueError):
        PushProfile(pulses)


def test_push_off_the_link_is_refused():
    with pytest.raises(ValueError, match="off the torso"):
        SimulatedRobot(ROBOT, PushProfile.constant(10.0, 2.0))


def test_measurement_timing_convention():
    """z(k) = (q(k), f(x(k), u(k-1), p(k), r(k))), u(-1) = 0."""
    push = PushProfile.pulse(30.0, HEAD, 0.02)
    sim = SimulatedRobot(ROBOT, push, noise_std=0.0)
    z0 = sim.reset()
    assert np.allclose(z0, [0.0, 0.0, *ROBOT.ankle_force(np.zeros(4), np.zeros(2), 30.0, HEAD)])
    u = np.array([5.0, -8.0])
    for k in range(1, 4):
        z = sim.apply(u)
        p, r = push.at(k * ROBOT.T)
        assert np.allclose(z[:2], sim.x[:2])
        assert np.allclose(z[2:], ROBOT.ankle_force(sim.x, u, p, r))
        assert sim.truth.p == p
        u = u + 1.0


def test_force_offset_is_added_to_every_force_reading():
    """A sensor's offset: the measured force moves by it, the angles and the robot do not."""
    push = PushProfile.constant(20.0, HEAD)
    plain = SimulatedRobot(ROBOT, push, noise_std=0.0)
    biased = SimulatedRobot(ROBOT, push, noise_std=0.0, force_offset=(0.5, -2.0))
    za, zb = plain.reset(), biased.reset()
    u = np.array([3.0, -4.0])
    for _ in range(3):
        np.testing.assert_allclose(zb - za, [0.0, 0.0, 0.5, -2.0], atol=1e-12)
        za, zb = plain.apply(u), biased.apply(u)
    np.testing.assert_array_equal(plain.x, biased.x)
    for bad in ((1.0,), (0.0, math.nan)):
        with pytest.raises(ValueError, match="force_offset"):
            SimulatedRobot(ROBOT, push, force_offset=bad)


def test_noise_has_the_papers_covariance_and_is_seeded():
    x0 = np.zeros(ROBOT.nx)
    zs = []
    sim = SimulatedRobot(ROBOT, PushProfile(), seed=3, x0=x0)
    zs.append(sim.reset())
    for _ in range(999):
        zs.append(sim.apply(np.zeros(ROBOT.nu)))  # upright is an exact (unstable) equilibrium
    err = np.array(zs) - np.array([0.0, 0.0, 0.0, ROBOT.total_mass * ROBOT.g])
    assert np.allclose(err.std(axis=0), 0.01, rtol=0.1)
    assert np.all(np.abs(err.mean(axis=0)) < 0.002)
    again = SimulatedRobot(ROBOT, PushProfile(), seed=3, x0=x0).reset()
    other = SimulatedRobot(ROBOT, PushProfile(), seed=4, x0=x0).reset()
    assert np.array_equal(again, zs[0]) and not np.array_equal(other, zs[0])


def test_an_unheld_push_makes_it_fall():
    sim = SimulatedRobot(ROBOT, PushProfile.constant(42.0, HEAD), noise_std=0.0)
    sim.reset()
    for _ in range(300):
        sim.apply(np.zeros(ROBOT.nu))
        if sim.fallen:
            break
    assert sim.fallen is not None and 0.0 < sim.fall_time < 3.0
    assert "angle" in sim.fallen or "foot" in sim.fallen


def test_equilibrium_torque_holds_the_equilibrium():
    eq = ROBOT.equilibrium(42.0, HEAD)
    sim = SimulatedRobot(ROBOT, PushProfile.constant(42.0, HEAD), noise_std=0.0, x0=eq.x)
    sim.reset()
    for _ in range(20):
        sim.apply(eq.u)
    assert sim.fallen is None
    assert np.abs(sim.x - eq.x).max() < 1e-6


def test_joint_limit_and_foot_tilt_are_falls():
    x0 = np.array([ROBOT.q_upper[0] - 0.01, 0.0, 3.0, 0.0])
    sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0, x0=x0)
    sim.reset()
    sim.apply(np.zeros(ROBOT.nu))
    assert "ankle angle" in sim.fallen
    sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0)
    sim.reset()
    sim.apply(np.array([ROBOT.u_max[0], 0.0]))  # 50 N m pushes the CoP past the 0.1 m toe
    assert "foot" in sim.fallen and sim.fall_time == 0.0


def test_non_finite_torque_is_not_applied():
    sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0)
    sim.reset()
    z = sim.apply(np.array([np.nan, 1.0]))
    assert np.all(np.isfinite(z)) and np.allclose(sim.u_prev, 0.0)


def test_replay_backend_plays_back_and_records():
    zs = np.arange(12.0).reshape(3, 4)
    truths = [Truth(np.zeros(4), float(k), 0.3) for k in range(3)]
    replay = ReplayBackend(zs, truths=truths)
    assert isinstance(replay, Backend) and isinstance(SimulatedRobot(ROBOT), Backend)
    assert np.array_equal(replay.reset(), zs[0])
    assert not replay.done
    assert np.array_equal(replay.apply(np.ones(2)), zs[1]) and replay.truth.p == 1.0
    assert np.array_equal(replay.apply(np.ones(2)), zs[2])
    assert replay.done and len(replay.commands) == 2 and replay.fallen is None
    with pytest.raises(ValueError):
        ReplayBackend(np.zeros(4))


def test_tilt_tolerance_forgives_only_small_cop_excursions():
    u = np.array([0.1 * ROBOT.total_mass * ROBOT.g + 0.5, 0.0])  # CoP ~1 mm past the toe
    for tol, falls in ((0.0, True), (0.003, False)):
        sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0, tilt_tolerance=tol)
        sim.reset()
        sim.apply(u)
        assert (sim.fallen is not None) is falls
    sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0, tilt_tolerance=0.003)
    sim.tilt_tolerance = 0.0  # the tolerance of the moment, not of the construction
    sim.reset()
    sim.apply(u)
    assert sim.fallen is not None
    sim = SimulatedRobot(ROBOT, PushProfile(), noise_std=0.0, tilt_tolerance=0.003)
    sim.reset()
    sim.apply(np.array([ROBOT.u_max[0], 0.0]))  # 2 mm is not 50 N m
    assert "foot tilted" in sim.fallen
    with pytest.raises(ValueError, match="tilt_tolerance"):
        SimulatedRobot(ROBOT, tilt_tolerance=-1.0)
