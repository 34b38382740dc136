"""The three-link human (ankle, knee, hip): the squat strategy and the report's section."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rt_balance import squat
from rt_balance.robot import Robot, bundled_urdf

SQUAT_PUSH = 30.0
"""A large forward head push for the three-link human [N] (its bisection limit is near 45 N)."""

SHORT = 100
"""Knots of the test's trajectories: 1 s, enough for the knee's excursion (about 0.3 s)."""


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_urdf(bundled_urdf("three_link_human"))


@pytest.fixture(scope="module")
def pushed(robot: Robot) -> list[squat.SquatMeasure]:
    """The optimal trajectories for a small and a large forward head push, measured."""
    pushes = (5.0, SQUAT_PUSH)
    solved = squat.squat_trajectories(robot, pushes, horizon=SHORT)
    return [squat.measure(robot, res, p, robot.head) for p, res in solved]


def test_large_push_bends_the_knee(pushed: list[squat.SquatMeasure]) -> None:
    small, large = pushed
    assert large.status == "feasible"
    # The equilibrium under 30 N barely bends the knee (under 1 degree) ...
    assert abs(large.knee_rest) < math.radians(1.0)
    # ... but the optimal trajectory flexes it by more than 8 degrees on the way: a squat,
    # the shank leaning forward and the hip flexed at that moment, the CoM lowered.
    assert large.knee_bend > math.radians(8.0)
    assert large.ankle_at_peak < 0.0 and large.hip_at_peak < 0.0
    assert large.com_drop > 0.005
    # The bend grows with the push (the small push's is less than half).
    assert small.knee_bend < 0.5 * large.knee_bend
    assert 0.0 < large.knee_peak_time < SHORT * 0.01


def test_com_height_and_knee_index(robot: Robot) -> None:
    assert squat.knee_index(robot) == 1
    standing = squat.com_height(robot, np.zeros(robot.nq))
    masses = [robot.model.inertias[i].mass for i in range(1, 4)]
    coms = [robot.model.inertias[i].lever[2] for i in range(1, 4)]
    bases = np.concatenate(([0.0], np.cumsum(robot.lengths)[:-1]))
    assert standing == pytest.approx(np.dot(masses, bases + coms) / sum(masses))
    # Bending the knee and leaning the shank forward lowers the CoM.
    assert squat.com_height(robot, np.array([-0.3, 0.6, -0.3])) < standing - 0.02


def test_a_robot_without_a_knee_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="no joint named 'knee'"):
        squat.knee_index(Robot.paper())
