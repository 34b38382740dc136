"""The paper's scenarios in the 100 Hz loop with estimation: library controller, default estimator.

No ground truth inside the controller: it sees the noisy angles and ankle force
of the simulated robot (RK4 at 1 kHz, the paper's sensor noise) and estimates
the state and the push itself.
"""

import pytest

import rt_balance as rb
from rt_balance.loop import run
from rt_balance.mismatch import scaled_masses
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


# Backward constant head pushes (negative p), 5 s, as the README's held-push figures
# are measured. The bisection over optimal trajectories recovers from 40.9 N; the
# library holds 38.7 N with the true state (seed 0) but only 34.5 N with the
# estimator: the estimate needs two steps to tell a backward push at the head
# from a forward one low on the torso (+3.2, +11.1 N for -36 N), and from the
# state such steps leave no trajectory recovers from -38 N (the optimiser's
# verdict), from -37 N one does. These guard today's figures, 1 N below them.
BACKWARD_HELD_WITH_ESTIMATOR = -33.5
BACKWARD_HELD_WITH_TRUTH = -38.0


@pytest.mark.parametrize("seed", [0, 1])
def test_library_and_estimator_hold_a_backward_head_push(library, seed):
    push = PushProfile.constant(BACKWARD_HELD_WITH_ESTIMATOR, HEAD)
    ctrl = rb.BalanceController(ROBOT, library)
    summary = run(SimulatedRobot(ROBOT, push, seed=seed), ctrl, 500, robot=ROBOT)
    assert summary.balanced, f"fell at {summary.fell_at} s, {summary.reason}"
    assert abs(summary.p_hat - BACKWARD_HELD_WITH_ESTIMATOR) <= 2.0
    assert abs(summary.r_hat - HEAD) <= 0.05


def test_library_on_the_true_state_holds_a_backward_head_push(library):
    push = PushProfile.constant(BACKWARD_HELD_WITH_TRUTH, HEAD)
    ctrl = rb.BalanceController(ROBOT, library, use_truth=True)
    summary = run(SimulatedRobot(ROBOT, push, seed=0), ctrl, 500, robot=ROBOT)
    assert summary.balanced, f"fell at {summary.fell_at} s, {summary.reason}"


@pytest.mark.parametrize("p", [0.0, 42.0])
@pytest.mark.parametrize(
    "plant",
    [
        "f_z reads 2 N more",
        "f_z reads 2 N less",
        "f_z reads 5 N more",
        "1 % heavier",
        "1 % lighter",
    ],
)
def test_holds_on_a_robot_that_is_not_its_model(library, plant, p):
    """Standing, and the paper's 42 N head push, when the robot is not the model.

    A force sensor's offset and a weight error (a mass or ``g`` off) move the
    measured ``f_z``, which upright at rest the model says to within its 0.1 N
    allowance; without the bank's offset state a 0.5 N offset, or ``g`` =
    9.80665 against the model's 9.81, made the controller fall standing still
    (rt_balance/push_imm.py). Here the offset is estimated to 0.3 N (the
    weight error of 1 % is 4.80 N). With 5 N more the 42 N push held only
    once the torque QP's force took the offset off the measured one (the
    foot tilted at 0.06 s on seeds 0-2).
    """
    push = PushProfile.constant(p, HEAD)
    if plant.startswith("f_z"):
        bias = float(plant.split()[2]) * (1.0 if "more" in plant else -1.0)
        backend = SimulatedRobot(ROBOT, push, seed=0, force_offset=(0.0, bias))
    else:
        scale = 1.01 if "heavier" in plant else 0.99
        body = scaled_masses(ROBOT, scale)
        bias = (scale - 1.0) * ROBOT.total_mass * ROBOT.g
        backend = SimulatedRobot(body, push, seed=0)
    ctrl = rb.BalanceController(ROBOT, library)
    summary = run(backend, ctrl, 300, robot=ROBOT)
    assert summary.balanced, f"{plant}, {p} N: fell at {summary.fell_at} s, {summary.reason}"
    assert ctrl.estimator.force_bias[0] == pytest.approx(bias, abs=0.3)
    assert abs(summary.p_hat - p) <= 2.0


def test_scaled_masses_scale_the_weight_and_nothing_else():
    body = scaled_masses(ROBOT, 1.02)
    assert body.total_mass == pytest.approx(1.02 * ROBOT.total_mass, rel=1e-9)
    for a, b in zip(ROBOT.model.inertias[1:], body.model.inertias[1:], strict=True):
        assert b.mass == pytest.approx(1.02 * a.mass, rel=1e-9)
        assert b.lever == pytest.approx(a.lever, abs=1e-12)
        assert b.inertia == pytest.approx(1.02 * a.inertia, rel=1e-9)
    assert list(body.lengths) == list(ROBOT.lengths) and body.model_hash != ROBOT.model_hash
    with pytest.raises(ValueError, match="mass scale"):
        scaled_masses(ROBOT, 0.0)
