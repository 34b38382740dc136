"""Controllers: eq. (7) through the library, LQR gain scheduling, the optimal controller,
bad sensor values, and step timing."""

import math
import time

import numpy as np
import pytest

import rt_balance as rb
from rt_balance.controllers import (
    BalanceController,
    Controller,
    LqrGainScheduling,
    OptimalController,
    PushToldLate,
)
from rt_balance.cost import Cost, lqr
from rt_balance.estimator import Ekf
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.loop import quiet_gc, run
from rt_balance.plant import PushProfile, SimulatedRobot, Truth
from rt_balance.torque_qp import TorqueQP
from rt_balance.trajopt.problem import F_Z_MIN

ROBOT = rb.Robot.paper()
HEAD = ROBOT.head


def lqr_library(pushes=(-20.0, 0.0, 20.0), knots=150):
    """A small library whose trajectories are LQR closed-loop rollouts (fast to build)."""
    cost = Cost.paper(ROBOT)
    trajs = []
    for p in pushes:
        law = lqr(ROBOT, ROBOT.equilibrium(p, HEAD), cost)
        xs, us = [np.zeros(ROBOT.nx)], []
        for _ in range(knots):
            u = law.eq.u - law.K @ (xs[-1] - law.eq.x)
            us.append(u)
            xs.append(ROBOT.step(xs[-1], u, p, HEAD))
        trajs.append((np.array(xs), np.array(us), np.tile(law.K, (knots, 1, 1))))
    p = np.array(pushes)
    edges = np.concatenate(([p[0] - 10], 0.5 * (p[1:] + p[:-1]), [p[-1] + 10]))
    regions = [[edges[i], edges[i + 1], 0.0, HEAD] for i in range(len(p))]
    return TrajectoryLibrary.from_trajectories(ROBOT, trajs, [(q, HEAD) for q in p], regions)


@pytest.fixture(scope="module")
def small_library():
    return lqr_library()


def within_limits(u, x, p, r):
    _, fz = ROBOT.ankle_force(x, u, p, r)
    return (
        np.all(np.isfinite(u))
        and np.all(np.abs(u) <= ROBOT.u_max)
        and fz >= F_Z_MIN - 1e-7
        and ROBOT.foot.heel * fz - 1e-7 <= u[0] <= ROBOT.foot.toe * fz + 1e-7
    )


@pytest.mark.parametrize("continuity", [None, 4.0])
def test_library_controller_applies_eq_7_through_the_qp(small_library, continuity):
    ctrl = BalanceController(
        ROBOT, small_library, use_truth=True, law="nearest", continuity=continuity
    )
    assert isinstance(ctrl, Controller)
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, HEAD), seed=0)
    z = sim.reset()
    followed = 0
    last = (-1, -1)
    weights = np.array([1.0, 1.0, 0.1, 0.1])
    for _ in range(60):
        truth = sim.truth
        u = ctrl.step(z, truth)
        info = ctrl.last
        look = small_library.lookup(truth.x, truth.p, truth.r)
        assert info.traj == look.traj
        xs, us, gains = small_library.trajectory(info.traj)
        if continuity is None or info.traj != last[0]:
            assert info.knot == look.knot
        elif info.knot != look.knot:
            # The next knot along the trajectory, kept while it is near enough.
            assert info.knot == min(last[1] + 1, len(us) - 1)
            d_next = weights @ (xs[info.knot] - truth.x) ** 2
            assert d_next <= continuity * (weights @ (look.x_bar - truth.x) ** 2) + 1e-4
            followed += 1
        j = info.knot
        assert np.allclose(info.u_des, us[j] - gains[j] @ (truth.x - xs[j]))
        assert np.allclose(info.x_bar, xs[j]) and np.allclose(info.u_bar, us[j])
        assert within_limits(u, truth.x, truth.p, truth.r)
        if not info.active:
            assert np.allclose(u, info.u_des)
        last = (info.traj, info.knot)
        z = sim.apply(u)
    assert info.traj == 2  # the 20 N trajectory's region holds 15 N
    assert sim.fallen is None
    assert (followed > 0) is (continuity is not None)


@pytest.mark.parametrize("band", [0.0, 3.0])
def test_library_controller_keeps_its_strategy_while_the_push_wobbles_at_a_switch(band):
    """The shipped library switches from its 40 N to its 46.25 N head trajectory at 42.5 N
    (they are not blended). A push that wobbles between 42 and 43 N from step to step
    flips the law at every step without the hysteresis and keeps the first with 3 N."""
    library = TrajectoryLibrary.default(ROBOT)
    ctrl = BalanceController(ROBOT, library, use_truth=True, switch_band=band)
    sim = SimulatedRobot(ROBOT, PushProfile.constant(42.0, HEAD), seed=0)
    z, x = sim.reset(), np.zeros(ROBOT.nx)
    pushes = [42.0, 43.0] * 4
    used = []
    for p in pushes:
        ctrl.step(z, Truth(x, p, HEAD))
        used.append(float(library.arrays["push"][ctrl.last.traj, 0]))
    if band:
        assert used == [40.0] * len(pushes)
    else:
        assert used == [40.0, 46.25] * 4
    ctrl.reset()  # forgets the trajectory it kept
    ctrl.step(z, Truth(x, 43.0, HEAD))
    assert library.arrays["push"][ctrl.last.traj, 0] == 46.25


def test_library_controller_rejects_a_bad_switch_band(small_library):
    for band in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="switch_band"):
            BalanceController(ROBOT, small_library, switch_band=band)
    with pytest.raises(ValueError, match="blend law only"):
        BalanceController(ROBOT, small_library, law="nearest", switch_band=3.0)


@pytest.mark.parametrize("continuity", [None, 4.0])
def test_blend_law_applies_eq_7_on_the_blend_of_the_two_pushes_around(small_library, continuity):
    """15 N lies between the 0 and 20 N trajectories: the law is 1/4 of one and 3/4 of the
    other, and the robot runs along the blend in time (knot k at step k), where the 20 N
    trajectory alone runs ahead of it."""
    ctrl = BalanceController(ROBOT, small_library, use_truth=True, continuity=continuity)
    assert ctrl.law == "blend"
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, HEAD), seed=0)
    z = sim.reset()
    (x1, u1, K1), (x2, u2, K2) = small_library.trajectory(1), small_library.trajectory(2)
    for k in range(60):
        truth = sim.truth
        u = ctrl.step(z, truth)
        info = ctrl.last
        look = small_library.lookup(truth.x, truth.p, truth.r, blend=True)
        assert look.pair == (1, 2) and look.weight == pytest.approx(0.75)
        assert info.traj == look.traj == 2
        assert info.knot == look.knot == k
        x_bar, u_bar, K_bar = (0.25 * a[k] + 0.75 * b[k] for a, b in ((x1, x2), (u1, u2), (K1, K2)))
        assert np.allclose(info.x_bar, x_bar) and np.allclose(info.u_bar, u_bar)
        assert np.allclose(info.u_des, u_bar - K_bar @ (truth.x - x_bar))
        assert within_limits(u, truth.x, truth.p, truth.r)
        z = sim.apply(u)
    assert sim.fallen is None
    # The paper's law takes the 20 N trajectory alone: another torque from the first step.
    nearest = BalanceController(ROBOT, small_library, use_truth=True, law="nearest")
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, HEAD), seed=0)
    nearest.step(sim.reset(), sim.truth)
    assert np.allclose(nearest.last.u_des, u2[0])
    assert not np.allclose(nearest.last.u_des, 0.25 * u1[0] + 0.75 * u2[0], atol=0.1)


def test_blend_law_keeps_the_next_knot_of_the_blend_when_the_state_lags(small_library):
    """Knot continuity on the blend: a robot at half the blend's pace (the state of knot
    k // 2 at step k) gets the next knot of the blend while it is near enough."""
    ctrl = BalanceController(ROBOT, small_library, use_truth=True)
    (x1, u1, K1), (x2, u2, K2) = small_library.trajectory(1), small_library.trajectory(2)
    blend = [0.25 * a + 0.75 * b for a, b in ((x1, x2), (u1, u2), (K1, K2))]
    weights = np.array([1.0, 1.0, 0.1, 0.1])
    z = np.array([0.0, 0.0, -15.0, ROBOT.total_mass * ROBOT.g])
    followed, last = 0, -1
    for k in range(80):
        x = blend[0][k // 2] + 1e-3 * np.array([1.0, -1.0, 2.0, 3.0])
        ctrl.step(z, Truth(x, 15.0, HEAD))
        info = ctrl.last
        closest = small_library.lookup(x, 15.0, HEAD, blend=True).knot
        d_next = weights @ (blend[0][last + 1] - x) ** 2 if last >= 0 else math.inf
        d_closest = weights @ (blend[0][closest] - x) ** 2
        expected = last + 1 if d_next <= 4.0 * d_closest + 1e-4 else closest
        assert info.knot == expected
        followed += expected != closest
        x_bar, u_bar, K_bar = (b[expected] for b in blend)
        assert np.allclose(info.u_des, u_bar - K_bar @ (x - x_bar))
        last = info.knot
    assert followed > 10


def test_an_unknown_law_is_refused(small_library):
    with pytest.raises(ValueError, match="law must be one of blend, nearest"):
        BalanceController(ROBOT, small_library, law="closest")


def test_library_controller_with_the_ekf_keeps_a_small_push(small_library):
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, HEAD), seed=0)
    ctrl = BalanceController(ROBOT, small_library)
    summary = run(sim, ctrl, 300, robot=ROBOT)
    assert summary.balanced, summary.reason
    assert summary.p_hat == pytest.approx(15.0, abs=2.0)
    assert ctrl.estimate.x.shape == (ROBOT.nx,)


@pytest.mark.parametrize(
    "z",
    [
        np.full(4, np.nan),
        np.array([np.inf, 0.0, 0.0, 480.0]),
        np.array([0.0, 0.0, 1e9, -1e9]),
        np.zeros(3),
        np.array([0.0, 0.0, 0.0, -500.0]),
    ],
)
def test_bad_sensor_values_never_raise_nor_give_bad_torques(small_library, z):
    for ctrl in (BalanceController(ROBOT, small_library), LqrGainScheduling(ROBOT)):
        good = np.array([0.0, 0.0, 0.0, ROBOT.total_mass * ROBOT.g])
        for k in range(30):
            u = ctrl.step(z if 10 <= k < 20 else good)
            assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= ROBOT.u_max)
            est = ctrl.estimate
            assert math.isfinite(est.p) and math.isfinite(est.r)
            assert np.all(np.isfinite(est.x))


def test_lqr_gain_scheduling_is_the_lqr_of_the_push():
    ctrl = LqrGainScheduling(ROBOT, use_truth=True)
    law = ctrl.gain(30.2, HEAD)
    eq = ROBOT.equilibrium(30.0, HEAD)  # rounded to the 0.5 N grid, r clipped to the head
    assert np.allclose(law.eq.x, eq.x)
    assert np.allclose(law.K, lqr(ROBOT, eq, Cost.paper(ROBOT)).K)
    assert ctrl.gain(30.1, HEAD) is law  # cached
    sim = SimulatedRobot(ROBOT, PushProfile.constant(30.0, HEAD), seed=0)
    z = sim.reset()
    u = ctrl.step(z, sim.truth)
    assert np.allclose(ctrl.last.u_des, eq.u - law.K @ (sim.truth.x - eq.x))
    assert within_limits(u, sim.truth.x, 30.0, HEAD)


@pytest.mark.parametrize("push, holds", [(25.0, True), (36.0, False)])
def test_lqr_given_the_truth_falls_at_36_n_at_the_head(push, holds):
    """Section VI: gain scheduling falls for constant forward head pushes of 36 N."""
    sim = SimulatedRobot(ROBOT, PushProfile.constant(push, HEAD), seed=0)
    summary = run(sim, LqrGainScheduling(ROBOT, use_truth=True), 400, robot=ROBOT)
    assert summary.balanced is holds, summary.reason
    if not holds:
        assert "foot" in summary.reason or "angle" in summary.reason


def test_use_truth_without_a_truth_is_a_wiring_error(small_library):
    ctrl = BalanceController(ROBOT, small_library, use_truth=True)
    with pytest.raises(ValueError, match="no truth"):
        ctrl.step(np.zeros(4))


@pytest.mark.parametrize("delay", [0, 2])
def test_push_told_late_is_told_a_zero_push_for_its_delay(small_library, delay):
    """PushToldLate: the first ``delay`` steps see the true state with a zero push at
    the head, and give the command the true-state controller gives for that; from
    then on the true push."""
    late = PushToldLate(ROBOT, small_library, delay)
    told = BalanceController(ROBOT, small_library, use_truth=True)
    x = np.array([0.01, -0.02, 0.05, 0.1])
    for k in range(delay + 2):
        truth = Truth(x, 15.0, 0.4)
        u = late.step(np.zeros(4), truth)
        est = late.estimate
        seen = Truth(x, 0.0, HEAD) if k < delay else truth
        assert (est.p, est.r) == (seen.p, seen.r)
        np.testing.assert_array_equal(u, told.step(np.zeros(4), seen))
        x = ROBOT.step(x, u, 15.0, 0.4)


def test_push_told_late_refuses_a_bad_delay(small_library):
    for delay in (-1, 0.5):
        with pytest.raises(ValueError, match="delay"):
            PushToldLate(ROBOT, small_library, delay)


def test_one_step_of_doubt_costs_a_push_the_true_state_holds(default_library):
    """The estimator's yardstick: 65 N at the head, held with the true state from
    the first step (the report's scan holds every push to 66.5 N, seed 0), falls
    when the push is told one step late (every push to 64.5 N)."""
    push = PushProfile.constant(65.0, HEAD)
    on_time = run(
        SimulatedRobot(ROBOT, push, seed=0),
        BalanceController(ROBOT, default_library, use_truth=True),
        500,
        robot=ROBOT,
    )
    late = run(
        SimulatedRobot(ROBOT, push, seed=0),
        PushToldLate(ROBOT, default_library, 1),
        500,
        robot=ROBOT,
    )
    assert on_time.balanced, on_time.reason
    assert not late.balanced


def test_the_end_rows_keep_two_sigmas_of_the_estimates_error(default_library):
    """52 N at the head with the default estimator (seed 0): at 0.72 s the law's hip
    torque jumps by 170 N m, and the end rows, linearised again at that answer,
    put the end centre of pressure on the margin at the estimate; the estimate's
    error puts the plant's past the toe unless the rows keep two standard
    deviations of it (TorqueQP's end_sigmas, the default)."""
    push = PushProfile.constant(52.0, HEAD)
    runs = {
        sigmas: run(
            SimulatedRobot(ROBOT, push, seed=0),
            BalanceController(ROBOT, default_library, qp=TorqueQP(ROBOT, end_sigmas=sigmas)),
            500,
            robot=ROBOT,
        )
        for sigmas in (0.0, 2.0)
    }
    assert runs[2.0].balanced, runs[2.0].reason
    assert not runs[0.0].balanced and "foot tilted" in runs[0.0].reason


class FakePlan:
    """A stand-in for the optimiser's result: a fixed law per solve."""

    def __init__(self, x0, push, horizon):
        self.xs = np.tile(x0, (horizon + 1, 1))
        self.us = np.tile([push[0] * 0.1, 0.0], (horizon, 1))
        self.K = np.zeros((horizon, ROBOT.nu, ROBOT.nx))
        self.push = push
        self.status = "feasible"


def test_optimal_controller_follows_its_plan_and_solves_again_on_a_push_change():
    calls = []

    def fake_solve(robot, x0, push, horizon, warm_start=None, **options):
        calls.append((x0.copy(), push, warm_start))
        return FakePlan(x0, push, horizon)

    ctrl = OptimalController(ROBOT, horizon=50)
    ctrl._solve = fake_solve
    sim = SimulatedRobot(ROBOT, PushProfile.pulse(20.0, HEAD, 0.05), seed=0, noise_std=0.0)
    z = sim.reset()
    for k in range(10):
        truth = sim.truth
        u = ctrl.step(z, truth)
        assert np.allclose(ctrl.last.u_des, [truth.p * 0.1, 0.0])
        assert ctrl.last.knot == (k if k < 5 else k - 5)
        z = sim.apply(u)
    assert [c[1][0] for c in calls] == [20.0, 0.0]  # solved at the start and when it ended
    assert calls[1][2] is not None  # warm-started from the previous plan
    assert np.allclose(calls[1][0], ctrl.last.x_bar)


def test_optimal_controller_plans_with_the_margins_it_is_given():
    """Margins given reach the optimiser (the report's optimal_truth keeps the
    library's); without, the optimiser's own defaults apply."""
    seen = []

    def fake_solve(robot, x0, push, horizon, warm_start=None, **margins):
        seen.append(margins)
        return FakePlan(x0, push, horizon)

    sim = SimulatedRobot(ROBOT, PushProfile.constant(20.0, HEAD), seed=0, noise_std=0.0)
    for kw in ({"cop_margin": 0.003, "angle_margin": 0.03}, {}):
        ctrl = OptimalController(ROBOT, horizon=20, **kw)
        ctrl._solve = fake_solve
        ctrl.step(sim.reset(), sim.truth)
        assert seen[-1] == {**kw, "min_increment": 1.0 / 16.0}


@pytest.mark.slow
def test_optimal_controller_holds_a_pulse():
    ctrl = OptimalController(ROBOT, horizon=150)
    sim = SimulatedRobot(ROBOT, PushProfile.pulse(20.0, HEAD, 0.3), seed=0)
    summary = run(sim, ctrl, 120, robot=ROBOT)
    assert summary.balanced, summary.reason
    assert ctrl.solves == 2  # at the start, and when the pulse ends
    assert ctrl.last.traj == 1


def test_controller_step_time(small_library, yardstick):
    """Guard with headroom: the goal (benchmarks/bench_controller.py) is p99 <= 0.5 ms.

    2000 closed-loop steps with the paper's EKF, inside quiet_gc as in the loop.
    The wall-time median and the p99 of the thread's CPU time are guarded in
    reference workloads (tests/conftest.py): 15 and 30, about 3x the 5.0-5.2 and
    8-11 measured (13-14 and 30-34 before the estimators' and the step's own
    speed-ups). On a shared 2-core machine a wall-time p99 measures the
    other jobs' time slices as much as the step (the benchmark reports it). The
    default estimator (the IMM, four EKFs) has its own guard below.
    """
    ctrl = BalanceController(ROBOT, small_library, estimator=Ekf(ROBOT))
    wall, cpu = _step_times(ctrl, 2000, yardstick)
    assert wall < 15.0 and cpu < 30.0, f"median {wall:.1f}, CPU p99 {cpu:.1f} reference workloads"


def test_default_controller_step_time(small_library, yardstick):
    """Guard for the default controller (IMM estimator), whose estimator is most of the step.

    Four EKF modes cost about four single EKF steps (benchmarks/
    bench_estimator.py); median and CPU p99 are guarded at 25 and 40 reference
    workloads, about 3x the 7.6-8.3 and 10.5-13.7 measured (20 and 25 before
    the estimators' and the step's own speed-ups): a gross regression fails, the
    0.5 ms p99 goal itself is the benchmark's.
    """
    wall, cpu = _step_times(BalanceController(ROBOT, small_library), 1000, yardstick)
    assert wall < 25.0 and cpu < 40.0, f"median {wall:.1f}, CPU p99 {cpu:.1f} reference workloads"


def _step_times(ctrl, steps, yardstick):
    """Median wall and p99 thread-CPU time of closed-loop steps on a 15 N head push.

    Returns both in reference workloads (tests/conftest.py), timed between the steps.
    """
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, HEAD), seed=0)
    z = sim.reset()
    wall, cpu = [], []
    with quiet_gc():
        for _ in range(steps):
            c0, t0 = time.thread_time(), time.perf_counter()
            u = ctrl.step(z)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            yardstick.tick()
            z = sim.apply(u)
    unit = yardstick.unit
    return np.median(wall) / unit, np.percentile(cpu, 99) / unit


PAPER_SCENARIOS = {
    "42 N constant at the head": PushProfile.constant(42.0, HEAD),
    "50 N for 0.5 s at the head": PushProfile.pulse(50.0, HEAD, 0.5),
    "15/45/25 N sequence at the head": PushProfile.sequence((15.0, 45.0, 25.0), HEAD),
}


@pytest.fixture(scope="module")
def default_library():
    return TrajectoryLibrary.default(ROBOT)


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_the_papers_scenarios_keep_balance_with_the_ekf(default_library, name):
    """Section VI, with the EKF (no ground truth inside the controller), 6 s each."""
    sim = SimulatedRobot(ROBOT, PAPER_SCENARIOS[name], seed=0)
    summary = run(sim, BalanceController(ROBOT, default_library), 600, robot=ROBOT)
    assert summary.balanced, f"{name}: fell at {summary.fell_at} s, {summary.reason}"


@pytest.mark.slow
@pytest.mark.parametrize("push", [45.0, 50.0, 55.0])
def test_library_controller_holds_constant_head_pushes_to_55_n(default_library, push):
    """Section VI: the paper's controller handles constant forward head pushes up to 55 N."""
    sim = SimulatedRobot(ROBOT, PushProfile.constant(push, HEAD), seed=0)
    summary = run(sim, BalanceController(ROBOT, default_library), 500, robot=ROBOT)
    assert summary.balanced, f"{push} N: fell at {summary.fell_at} s, {summary.reason}"


FIG17_R = 0.353
"""Fig. 17's push location on the torso [m]."""


def fig17_excess(library, pushes):
    """Excess total cost over the optimal controller's, per law, for constant torso pushes.

    The true state, 3 s (the optimal controller's 300-knot horizon) from standing,
    costs as in the report (eq. 1 plus the terminal LQR value). Pushes where the
    optimal controller falls are left out, as in the report.
    """
    from rt_balance.experiments import simulate

    excess: dict[str, list[float]] = {"blend": [], "nearest": []}
    for p in pushes:
        push = PushProfile.constant(p, FIG17_R)
        best = simulate(ROBOT, OptimalController(ROBOT, horizon=300), push, 3.0, seed=0).cost
        if not math.isfinite(best):
            continue
        for law, values in excess.items():
            ctrl = BalanceController(ROBOT, library, use_truth=True, law=law)
            values.append(simulate(ROBOT, ctrl, push, 3.0, seed=0).cost / best - 1.0)
    return {law: np.array(values) for law, values in excess.items()}


def test_blend_law_costs_near_the_optimal_between_library_pushes(default_library):
    """The Fig. 17 push worst for the blend, 39.3 N between the library's 30 and 46.25: the
    blend within 15 % of the optimal cost (+12 % here), the nearest trajectory (+58 %)
    worse by 10 points. (The whole grid: the slow test below.)"""
    excess = fig17_excess(default_library, (59.0 * 4 / 6,))
    assert excess["blend"].size == 1
    assert np.all(excess["blend"] < 0.15), excess
    assert np.all(excess["nearest"] > excess["blend"] + 0.10), excess


@pytest.mark.slow
def test_blend_law_meets_the_fig17_goals_with_the_true_state(default_library):
    """Issue 7's goals over the Fig. 17 grid at 0.353 m (six pushes a direction up to 59 N
    forward and 40 N back, about 0.97 of the recoverable limits), where the optimal
    controller stands: mean excess within 5 %, worst within 20 % (+3.2 % and +11.8 %
    here; the nearest trajectory +266 % and +2139 %)."""
    pushes = [59.0 * (i + 1) / 6 for i in range(6)] + [-40.0 * (i + 1) / 6 for i in range(6)]
    excess = fig17_excess(default_library, pushes)
    assert excess["blend"].size >= 10
    assert excess["blend"].mean() <= 0.05 and excess["blend"].max() <= 0.20, excess
    assert excess["nearest"].mean() > 1.0, excess


TRUTH_CHECKS = {
    "42 N constant at the head, 5 s": (PushProfile.constant(42.0, HEAD), 500),
    "50 N for 0.5 s at the head": (PushProfile.pulse(50.0, HEAD, 0.5), 500),
    "15/45/25 N sequence at the head": (
        PushProfile.sequence((15.0, 45.0, 25.0), HEAD, hold=2.0),
        800,
    ),
    "60 N constant at the head": (PushProfile.constant(60.0, HEAD), 500),
    "-38 N constant at the head": (PushProfile.constant(-38.0, HEAD), 500),
}


@pytest.mark.parametrize("name", TRUTH_CHECKS)
def test_blend_law_with_the_true_state_holds_the_papers_pushes(default_library, name):
    """Section VI's scenarios and the constant head pushes held today, forward and back."""
    push, steps = TRUTH_CHECKS[name]
    sim = SimulatedRobot(ROBOT, push, seed=0)
    ctrl = BalanceController(ROBOT, default_library, use_truth=True)
    summary = run(sim, ctrl, steps, robot=ROBOT)
    assert summary.balanced, f"{name}: fell at {summary.fell_at} s, {summary.reason}"
