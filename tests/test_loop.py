"""The 100 Hz loop: both clocks, absolute deadlines without bursts, the cost, falls."""

import time

import numpy as np
import pytest

import rt_balance as rb
from rt_balance.controllers import LqrGainScheduling, StepInfo
from rt_balance.cost import Cost
from rt_balance.loop import run
from rt_balance.plant import PushProfile, SimulatedRobot, Truth

ROBOT = rb.Robot.paper()


class FakeBackend:
    """A backend with a known truth: the state never changes."""

    T = ROBOT.T

    def __init__(self, x, p, r, fall_after=None):
        self.x, self.p, self.r, self.fall_after = np.asarray(x, float), p, r, fall_after
        self.k = 0

    def reset(self):
        self.k = 0
        return np.zeros(ROBOT.nq + 2)

    def apply(self, u):
        self.k += 1
        return np.zeros(ROBOT.nq + 2)

    @property
    def truth(self):
        return Truth(self.x, self.p, self.r)

    @property
    def fallen(self):
        return "fake fall" if self.fall_after is not None and self.k >= self.fall_after else None

    @property
    def done(self):
        return False


class FakeController:
    """A constant torque; optionally late on some steps; records when each step starts."""

    name = "fake"

    def __init__(self, u, late=None, late_by=0.0):
        self.u, self.late, self.late_by = np.asarray(u, float), late or set(), late_by
        self.starts = []
        self.last = None
        self.k = 0

    def reset(self):
        self.starts, self.k = [], 0

    def step(self, z, truth=None):
        self.starts.append(time.perf_counter())
        if self.k in self.late:
            time.sleep(self.late_by)
        nx, nu = ROBOT.nx, ROBOT.nu
        self.last = StepInfo(
            self.k,
            z,
            truth.x,
            np.zeros(nx + 2),
            truth.p,
            truth.r,
            0.0,
            np.ones(nu + 2, bool),
            0,
            0,
            False,
            -1,
            -1,
            np.zeros(nx),
            np.zeros(nu),
            self.u,
            self.u,
            (),
            "solved",
            False,
            0.0,
        )
        self.k += 1
        return self.u.copy()

    @property
    def estimate(self):
        return Truth(np.zeros(ROBOT.nx), 1.5, 0.25)


def test_simulated_clock_runs_every_step_and_sums_the_cost():
    x = np.array([0.1, -0.2, 0.3, 0.0])
    u = np.array([2.0, -1.0])
    p, r = 20.0, ROBOT.head
    summary = run(FakeBackend(x, p, r), FakeController(u), 50, robot=ROBOT)
    assert summary.balanced and summary.steps == 50 and summary.duration == pytest.approx(0.5)
    x_d = ROBOT.equilibrium(p, r).x
    expected = 50 * ROBOT.T * (np.sum((x - x_d) ** 2) + np.sum(u**2))
    assert summary.cost == pytest.approx(expected, rel=1e-12)
    assert summary.cost == pytest.approx(50 * float(Cost.paper(ROBOT).running(x, u, x_d)))
    assert summary.missed == 0 and summary.clock == "sim"
    assert summary.p_hat == 1.5 and summary.r_hat == 0.25 and summary.p_true == p
    assert 0.0 <= summary.step_p50 <= summary.step_p99


def test_realtime_clock_keeps_100_hz():
    ctrl = FakeController(np.zeros(2))
    t0 = time.perf_counter()
    summary = run(FakeBackend(np.zeros(4), 0.0, 0.3), ctrl, 40, robot=ROBOT, clock="realtime")
    elapsed = time.perf_counter() - t0
    assert 0.38 < elapsed < 0.6
    periods = np.diff(ctrl.starts)
    assert np.median(periods) == pytest.approx(ROBOT.T, abs=2e-3)
    # A guard only: the machine is shared, and a descheduled cycle is a real miss.
    assert summary.missed <= 8 and summary.clock == "realtime"


def test_the_first_steps_loading_happens_before_the_first_deadline():
    """A controller whose first step ever is slow (compiled code loaded on first
    use: 100-130 ms for the three-link human's IMM) is stepped once and reset
    before the loop, so no cycle of the run pays for it."""

    class Cold(FakeController):
        loaded = False

        def step(self, z, truth=None):
            if not self.loaded:
                time.sleep(0.05)
                self.loaded = True
            return super().step(z, truth)

    ctrl = Cold(np.zeros(2))
    summary = run(FakeBackend(np.zeros(4), 0.0, 0.3), ctrl, 20, robot=ROBOT)
    assert ctrl.loaded and len(ctrl.starts) == 20  # the warm-up's step was reset away
    assert summary.step_p99 < 0.02, summary.step_p99


def test_a_late_cycle_is_counted_and_skipped_not_caught_up():
    ctrl = FakeController(np.zeros(2), late={10}, late_by=0.035)
    summary = run(FakeBackend(np.zeros(4), 0.0, 0.3), ctrl, 30, robot=ROBOT, clock="realtime")
    starts = np.array(ctrl.starts)
    # Step 10 overran by 3.5 periods: three or four deadlines missed (more on a busy machine)...
    assert 3 <= summary.missed <= 10
    assert summary.slack_min < -0.02
    # ...and skipped, not caught up in a burst: every later cycle starts at least
    # three periods later than it would have on the original grid.
    j = np.arange(11, 30)
    assert np.all(starts[11:] - starts[0] >= (j + 3) * ROBOT.T - 1e-3)
    assert starts[-1] - starts[0] >= (29 + summary.missed - 1) * ROBOT.T - 1e-3


def test_the_loop_stops_at_a_fall():
    summary = run(
        FakeBackend(np.zeros(4), 0.0, 0.3, fall_after=7),
        FakeController(np.zeros(2)),
        100,
        robot=ROBOT,
    )
    assert not summary.balanced and summary.steps == 7
    assert summary.reason == "fake fall" and summary.fell_at == pytest.approx(0.07)
    assert "fell at 0.07 s: fake fall" in summary.text()


def test_lqr_with_the_truth_holds_a_small_push_in_the_loop():
    sim = SimulatedRobot(ROBOT, PushProfile.constant(15.0, ROBOT.head), seed=1)
    summary = run(sim, LqrGainScheduling(ROBOT, use_truth=True), 200, robot=ROBOT)
    assert summary.balanced and summary.qp_fallbacks == 0
    eq = ROBOT.equilibrium(15.0, ROBOT.head)
    assert np.abs(sim.x - eq.x).max() < 0.01
    assert np.isfinite(summary.cost) and summary.cost > 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least one step"):
        run(FakeBackend(np.zeros(4), 0, 0.3), FakeController(np.zeros(2)), 0, robot=ROBOT)
    with pytest.raises(ValueError, match="clock"):
        run(
            FakeBackend(np.zeros(4), 0, 0.3),
            FakeController(np.zeros(2)),
            5,
            robot=ROBOT,
            clock="wall",
        )
