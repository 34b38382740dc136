"""optimal_trajectory (cold and warm), grids of pushes and initial velocities, the push limit."""

import numpy as np
import pytest

from rt_balance.robot import Robot, bundled_urdf
from rt_balance.trajopt.limits import _largest_recoverable, max_recoverable_push, push_profile
from rt_balance.trajopt.optimal import optimal_trajectory
from rt_balance.trajopt.problem import Problem, Status

HORIZON = 150


@pytest.fixture(scope="module")
def robot():
    return Robot.paper()


def assert_meets_limits(robot, res, x0):
    """Every limit of a trajectory called feasible, checked independently of the solver."""
    problem = Problem.build(robot, x0, res.push, res.push.shape[0])
    v = problem.violation(res.xs, res.us)
    assert v["dynamics"] <= 1e-6 and v["torque"] <= 1e-9 and v["foot"] <= 1e-6, v
    assert v["angle"] <= 1e-4 and v["velocity"] <= 1e-4, v
    for k in range(problem.N):
        # Standing: no joint beyond its limit (checked above), the CoP on the sole.
        assert robot.tilt_margin(res.xs[k], res.us[k], *res.push[k]) >= -1e-8
    assert np.all(np.isfinite(res.K)) and np.isfinite(res.cost)


def check_push(robot, p):
    res = optimal_trajectory(robot, np.zeros(4), (p, 0.4), HORIZON)
    assert res.message
    if abs(p) <= 30.0:
        assert res.feasible, res.message  # mild pushes must be recovered
    if abs(p) >= 160.0:
        assert not res.feasible  # far beyond what the foot can resist
    if res.feasible:
        assert_meets_limits(robot, res, np.zeros(4))
    for a in (res.xs, res.us, res.K):
        assert np.all(np.isfinite(a))


@pytest.mark.parametrize("p", [-30.0, 15.0, 40.0])
def test_grid_of_constant_torso_pushes(robot, p):
    check_push(robot, p)


@pytest.mark.slow
@pytest.mark.parametrize("p", [-80.0, -60.0, -45.0, 25.0, 55.0, 70.0, 160.0, -160.0])
def test_wide_grid_of_constant_torso_pushes(robot, p):
    check_push(robot, p)


def check_velocity(robot, v):
    x0 = np.array([0.0, 0.0, *v])
    res = optimal_trajectory(robot, x0, (0.0, 0.0), HORIZON)
    if np.abs(v).max() <= 0.6:
        assert res.feasible, res.message
    if res.feasible:
        assert_meets_limits(robot, res, x0)
        assert np.abs(res.xs[-1]).max() < 0.1  # on its way back to upright
    else:
        assert res.status is not Status.FEASIBLE and res.message


@pytest.mark.parametrize("v", [(0.5, 0.0), (-0.6, 0.6), (1.0, -1.5)])
def test_grid_of_initial_velocities(robot, v):
    check_velocity(robot, v)


@pytest.mark.slow
@pytest.mark.parametrize("v", [(-1.0, 0.0), (0.0, 3.0), (2.0, -2.0), (4.0, 4.0)])
def test_wide_grid_of_initial_velocities(robot, v):
    check_velocity(robot, v)


def test_warm_start_reaches_the_cold_optimum(robot):
    near = optimal_trajectory(robot, np.zeros(4), (20.0, robot.head), HORIZON)
    cold = optimal_trajectory(robot, np.zeros(4), (25.0, robot.head), HORIZON)
    warm = optimal_trajectory(robot, np.zeros(4), (25.0, robot.head), HORIZON, warm_start=near)
    assert near.feasible and cold.feasible and warm.feasible, (cold.message, warm.message)
    assert warm.solver == "ddp" and "warm" in warm.message
    assert abs(warm.cost - cold.cost) <= 1e-3 * cold.cost
    assert_meets_limits(robot, warm, np.zeros(4))
    # The start was the eq. (4) rollout of the neighbour: DDP only improved on it.
    problem = Problem.build(robot, np.zeros(4), (25.0, robot.head), HORIZON)
    xs = np.empty_like(near.xs)
    us = np.empty_like(near.us)
    xs[0] = 0.0
    for k in range(HORIZON):
        us[k] = np.clip(near.us[k] - near.K[k] @ (xs[k] - near.xs[k]), -robot.u_max, robot.u_max)
        xs[k + 1] = robot.step(xs[k], us[k], 25.0, robot.head)
    assert warm.cost <= problem.total_cost(xs, us) + 1e-9


def test_bad_input(robot):
    near = optimal_trajectory(robot, np.zeros(4), (0.0, 0.0), 20)
    with pytest.raises(ValueError, match="warm_start"):
        optimal_trajectory(robot, np.zeros(4), (5.0, 0.3), 30, warm_start=near)
    with pytest.raises(ValueError, match="x0"):
        optimal_trajectory(robot, np.array([np.nan, 0, 0, 0]), (5.0, 0.3), 20)
    with pytest.raises(ValueError, match="push"):
        optimal_trajectory(robot, np.zeros(4), (5.0, 3.0), 20)
    with pytest.raises(ValueError, match="direction"):
        max_recoverable_push(robot, 0.3, direction=2)
    with pytest.raises(ValueError, match="duration"):
        max_recoverable_push(robot, 0.3, duration=-1.0)


def test_push_profile(robot):
    pulse = push_profile(robot, 50.0, 0.653, 0.5, 100)
    assert pulse.shape == (100, 2) and np.all(pulse[:50, 0] == 50.0) and np.all(pulse[50:, 0] == 0)
    assert np.all(pulse[:, 1] == 0.653)
    assert np.all(push_profile(robot, -3.0, 0.2, None, 10)[:, 0] == -3.0)


@pytest.mark.slow
def test_max_recoverable_push_is_a_sharp_boundary(robot):
    """Feasible at the returned limit, infeasible a tolerance above it (judged as it does)."""
    tol, horizon, duration = 4.0, 80, 0.2
    limit = max_recoverable_push(robot, robot.head, duration=duration, tol=tol, horizon=horizon)
    assert limit > 20.0

    def solve(p, warm):
        profile = push_profile(robot, p, robot.head, duration, horizon)
        res = optimal_trajectory(robot, np.zeros(4), profile, warm_start=warm)
        return res if res.feasible else optimal_trajectory(robot, np.zeros(4), profile)

    inside = optimal_trajectory(
        robot, np.zeros(4), push_profile(robot, 0.5 * limit, robot.head, duration, horizon)
    )
    assert inside.feasible, inside.message
    at = solve(limit, inside)
    assert at.feasible, at.message
    assert_meets_limits(robot, at, np.zeros(4))
    above = solve(limit + tol, at)
    assert not above.feasible


@pytest.mark.slow
def test_held_rows_limit_the_three_link_human_below_its_knot_limit():
    """Judged with the foot flat at each held step's end too, the limit falls well below.

    The three-link human's knot optima for large head pushes put the centre of
    pressure past the toe by the end of a held step; the held limit (a lower
    bound, its every verdict a trajectory) is far below the knot rows' limit,
    and a trajectory meeting the held rows exists there: the held SQP from the
    knot optimum, judged here by the robot's own tilt margin at each step's end.
    """
    three = Robot.from_urdf(bundled_urdf("three_link_human"))
    tol, horizon = 4.0, 80
    knot = max_recoverable_push(three, three.head, tol=tol, horizon=horizon)
    held, res = _largest_recoverable(three, three.head, 1, None, tol, horizon, True)
    assert 20.0 < held < knot - 10.0, (held, knot)
    problem = Problem.build(three, np.zeros(three.nx), (held, three.head), horizon, held_rows=True)
    np.testing.assert_array_equal(res.push, problem.push)
    assert max(problem.violation(res.xs, res.us).values()) <= 1e-6
    for k in range(horizon):
        assert three.tilt_margin(res.xs[k], res.us[k], held, three.head) >= -1e-8
        assert three.tilt_margin(res.xs[k + 1], res.us[k], held, three.head) >= -1e-8


@pytest.mark.parametrize(
    ("x0", "push"),
    [
        ((0.0, 0.0, 4.5, 0.0), (0.0, 0.0)),
        ((0.7, 0.0, 2.0, 0.0), (0.0, 0.0)),
        ((0.0,) * 4, (300.0, 0.653)),
    ],
)
def test_infeasible_problems_are_reported_as_such(robot, x0, push):
    """Falling too fast, leaning too far, pushed too hard: infeasible, said so, no NaN."""
    res = optimal_trajectory(robot, np.array(x0), push, 30)
    assert res.status is Status.INFEASIBLE and "infeasible" in res.message
    for a in (res.xs, res.us, res.K):
        assert np.all(np.isfinite(a))
    # The DDP alone, warm-started from a feasible neighbour, does not claim it either.
    near = optimal_trajectory(robot, np.zeros(4), (0.0, 0.0), 30)
    ddp = optimal_trajectory(robot, np.array(x0), push, 30, warm_start=near, max_iter=30)
    assert not ddp.feasible and ddp.message
    for a in (ddp.xs, ddp.us, ddp.K):
        assert np.all(np.isfinite(a))
    assert max(ddp.violation.values()) > 1e-6
