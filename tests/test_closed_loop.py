"""The paper's scenarios in the 100 Hz loop with estimation: library controller, default estimator.

No ground truth inside the controller: it sees the noisy angles and ankle force
of the simulated robot (RK4 at 1 kHz, the paper's sensor noise) and estimates
the state and the push itself.
"""

import pytest

import rt_balance as rb
from rt_balance.loop import run
from rt_balance.plant import PushProfile, SimulatedRobot
from rt_balance.push_imm import PushImm

ROBOT = rb.Robot.paper()
HEAD = ROBOT.head

SCENARIOS = {
    "42 N constant at the head, 5 s": (PushProfile.constant(42.0, HEAD), 500),
    "50 N for 0.5 s at the head": (PushProfile.pulse(50.0, HEAD, 0.5), 500),
    "15/45/25 N sequence at the head": (PushProfile.sequence((15.0, 45.0, 25.0), HEAD), 700),
}


@pytest.fixture(scope="module")
def library():
    return rb.TrajectoryLibrary.default(ROBOT)


def test_the_default_estimator_is_the_imm(library):
    assert isinstance(rb.BalanceController(ROBOT, library).estimator, PushImm)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_papers_scenarios_keep_balance_with_estimation(library, name, seed):
    push, steps = SCENARIOS[name]
    ctrl = rb.BalanceController(ROBOT, library)
    summary = run(SimulatedRobot(ROBOT, push, seed=seed), ctrl, steps, robot=ROBOT)
    assert summary.balanced, f"{name}: fell at {summary.fell_at} s, {summary.reason}"
    p_true, r_true = push.at(steps * ROBOT.T)
    assert abs(summary.p_hat - p_true) <= 2.0
    if p_true:
        assert abs(summary.r_hat - r_true) <= 0.05
