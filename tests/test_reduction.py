"""Reduction of example-robot-data's human: the three-link chain against the full 36-joint model.

The reference is the full human with its feet held fixed: the free flyer's
velocity is solved from ``J_foot v = 0``, so that a chain velocity ``theta_dot``
(both legs together: ankle_Z = -ankle, knee_Z = +knee, hip_Z = -hip) maps to the
human's ``v = T theta_dot``, and the chain's mass matrix and gravity torques are
``T^T M T`` and ``T^T G`` from Pinocchio's CRBA and gravity on the full model.
"""

import math
import re

import numpy as np
import pinocchio as pin
import pytest
from example_robot_data.human import HumanLoader

import rt_balance as rb
from rt_balance import reduction
from rt_balance.robot import bundled_urdf

HEIGHT, WEIGHT = reduction.DEFAULT_HEIGHT, reduction.DEFAULT_WEIGHT
# Chain angle -> human joint angle, both legs.
MAP = {
    0: (("left_ankle_Z", "right_ankle_Z"), -1.0),
    1: (("left_knee_Z", "right_knee_Z"), 1.0),
    2: (("left_hip_Z", "right_hip_Z"), -1.0),
}
FEET = ("left_ankle_Z", "left_ankle_X", "right_ankle_Z", "right_ankle_X")


class Human:
    """The full human, its feet fixed, seen through the chain's three angles."""

    def __init__(self, height=HEIGHT, weight=WEIGHT):
        self.model = HumanLoader(height=height, weight=weight).robot.model
        self.data = self.model.createData()
        m = self.model
        self.E = np.zeros((m.nv, 3))  # chain rates -> human joint rates
        for k, (names, sign) in MAP.items():
            for n in names:
                self.E[m.joints[m.getJointId(n)].idx_v, k] = sign
        self.foot = m.getJointId("left_ankle_X")
        self.right_foot = m.getJointId("right_ankle_X")
        pin.forwardKinematics(m, self.data, pin.neutral(m))
        self.standing = pin.SE3(self.data.oMi[self.foot])

    def posture(self, theta):
        """Human configuration for chain angles theta, the left foot placed as when standing."""
        m = self.model
        q = pin.neutral(m)
        for k, (names, sign) in MAP.items():
            for n in names:
                q[m.joints[m.getJointId(n)].idx_q] = sign * theta[k]
        pin.forwardKinematics(m, self.data, q)
        base = m.jointPlacements[1]
        move = base.inverse() * self.standing * self.data.oMi[self.foot].inverse() * base
        q[:7] = pin.SE3ToXYZQUAT(move)
        return q

    def chain_map(self, q):
        """T (nv, 3): human velocity of a chain velocity with the left foot fixed."""
        pin.computeJointJacobians(self.model, self.data, q)
        J = pin.getJointJacobian(self.model, self.data, self.foot, pin.LOCAL)
        T = self.E.copy()
        T[:6] = -np.linalg.solve(J[:, :6], J[:, 6:] @ self.E[6:])
        return T

    def in_foot_frame(self, q, point):
        """(x, z) of a world point at q relative to the left ankle, in standing world axes."""
        pin.forwardKinematics(self.model, self.data, q)
        foot = pin.SE3(self.data.oMi[self.foot])
        return (self.standing.rotation @ foot.actInv(np.array(point)))[::2]

    def joint_point(self, q, name):
        pin.forwardKinematics(self.model, self.data, q)
        point = self.data.oMi[self.model.getJointId(name)].translation.copy()
        return self.in_foot_frame(q, point)

    def chain_com_and_mass(self, q):
        """(x, z) CoM and mass of every body but the feet, relative to the left ankle."""
        m = self.model
        pin.forwardKinematics(m, self.data, q)
        feet = {m.getJointId(n) for n in FEET}
        total = pin.Inertia.Zero()
        for j in range(1, m.njoints):
            if j not in feet:
                total = total + self.data.oMi[j].act(m.inertias[j])
        return self.in_foot_frame(q, total.lever.copy()), total.mass


@pytest.fixture(scope="module")
def human():
    return Human()


@pytest.fixture(scope="module")
def reduced():
    return reduction.reduced_human()


@pytest.fixture(scope="module")
def robot():
    return rb.Robot.from_urdf(bundled_urdf("three_link_human"))


def test_committed_urdf_is_what_the_code_generates():
    assert bundled_urdf("three_link_human").read_text(encoding="utf-8") == reduction.reduce_human()
    assert bundled_urdf("two_link_human").read_text(
        encoding="utf-8"
    ) == reduction.two_link_equivalent(method="knee_locked")


def test_mass_is_the_humans(human, reduced, robot):
    human_mass = sum(i.mass for i in human.model.inertias)
    feet = sum(human.model.inertias[human.model.getJointId(n)].mass for n in FEET)
    assert reduced.human_mass == pytest.approx(human_mass, abs=1e-12)
    assert reduced.foot_mass == pytest.approx(feet, abs=1e-12)
    assert robot.total_mass + reduced.foot_mass == pytest.approx(human_mass, abs=1e-6)
    assert human_mass == pytest.approx(WEIGHT, rel=0.01)


def test_standing_com_height_matches_and_offset_is_the_reported_shift(human, reduced, robot):
    q0 = human.posture(np.zeros(3))
    c_human, m_chain = human.chain_com_and_mass(q0)
    c_robot = pin.centerOfMass(robot.model, robot.data, np.zeros(3))[::2]
    assert c_robot[1] == pytest.approx(c_human[1], abs=1e-6)
    # The CoMs moved onto the link axes: the chain's CoM moves by com_shift, over the ankle.
    assert c_robot[0] == pytest.approx(0.0, abs=1e-12)
    assert c_robot[0] - c_human[0] == pytest.approx(reduced.com_shift, abs=1e-6)
    # Whole body, feet included, against Pinocchio's CoM of the full human.
    c_full = human.in_foot_frame(q0, pin.centerOfMass(human.model, human.data, q0).copy())
    c_feet = np.array(reduced.foot_com)
    whole = (robot.total_mass * c_robot + reduced.foot_mass * c_feet) / reduced.human_mass
    np.testing.assert_allclose(reduced.human_com, c_full, atol=1e-12)
    assert whole[1] == pytest.approx(c_full[1], abs=1e-6)
    assert whole[0] - c_full[0] == pytest.approx(
        reduced.com_shift * m_chain / reduced.human_mass, abs=1e-6
    )


def test_mass_matrix_at_upright_is_the_humans_with_feet_fixed(human, robot):
    q0 = human.posture(np.zeros(3))
    T = human.chain_map(q0)
    M_human = T.T @ pin.crba(human.model, human.data, q0) @ T
    M_human = 0.5 * (M_human + M_human.T)
    M_robot = pin.crba(robot.model, robot.data, np.zeros(3))
    M_robot = np.triu(M_robot) + np.triu(M_robot, 1).T
    # The composite inertia about the ankle axis, then the whole matrix.
    assert M_robot[0, 0] == pytest.approx(M_human[0, 0], rel=1e-6)
    np.testing.assert_allclose(M_robot, M_human, rtol=1e-6, atol=1e-6)


def test_right_foot_stays_fixed_too(human):
    q = human.posture(np.array([0.1, 0.4, -0.3]))
    T = human.chain_map(q)
    pin.computeJointJacobians(human.model, human.data, q)
    J_right = pin.getJointJacobian(human.model, human.data, human.right_foot, pin.LOCAL)
    np.testing.assert_allclose(J_right @ T, 0.0, atol=1e-12)


def test_gravity_at_upright_is_the_dropped_offsets(human, reduced, robot):
    """The human's gravity torques at upright are the fore-aft moments the reduction moved."""
    q0 = human.posture(np.zeros(3))
    G_human = human.chain_map(q0).T @ pin.computeGeneralizedGravity(human.model, human.data, q0)
    moments = np.array([s.mass * s.com_offset for s in reduced.segments])
    expected = robot.g * np.cumsum(moments[::-1])[::-1]
    np.testing.assert_allclose(G_human, expected, atol=1e-9)
    np.testing.assert_allclose(
        pin.computeGeneralizedGravity(robot.model, robot.data, np.zeros(3)), 0.0, atol=1e-12
    )


@pytest.mark.parametrize("theta", [(0.05, 0.3, -0.3), (0.1, 0.6, -0.8), (-0.2, -0.1, 0.4)])
def test_gravity_in_any_posture_differs_only_by_the_moved_offsets(human, reduced, robot, theta):
    """G_human - G_robot = g sum_{k >= i} m_k d_k cos(phi_k), phi_k the link's absolute angle."""
    theta = np.array(theta)
    q = human.posture(theta)
    G_human = human.chain_map(q).T @ pin.computeGeneralizedGravity(human.model, human.data, q)
    G_robot = pin.computeGeneralizedGravity(robot.model, robot.data, theta)
    moments = np.array([s.mass * s.com_offset for s in reduced.segments]) * np.cos(np.cumsum(theta))
    expected = robot.g * np.cumsum(moments[::-1])[::-1]
    np.testing.assert_allclose(G_human - G_robot, expected, atol=1e-5)


@pytest.mark.parametrize("theta", [(0.0, 0.5, 0.0), (0.1, 0.6, -0.8), (-0.2, -0.1, 0.4)])
def test_joint_signs_match_the_human(human, robot, theta):
    """Knee and hip land where the human's do: positive knee is flexion, the thigh turning back."""
    theta = np.array(theta)
    q = human.posture(theta)
    points = robot.points(theta)
    for joint, name in (("knee", "left_knee_Z"), ("hip", "left_hip_Z")):
        np.testing.assert_allclose(points[joint], human.joint_point(q, name), atol=1e-6)
    if theta[1] > 0.0 and theta[0] == 0.0:
        assert points["hip"][0] < points["knee"][0]


def test_loads_upright_equilibrium_and_static_under_push(robot, reduced):
    assert robot.nq == 3
    assert robot.joint_names == ["ankle", "knee", "hip"]
    assert robot.link_names == list(reduction.LINKS)
    assert robot.head == pytest.approx(reduced.segments[-1].length, abs=1e-6)
    assert robot.lengths.sum() == pytest.approx(reduced.chain_height, abs=1e-6)
    eq = robot.equilibrium(0.0)
    np.testing.assert_array_equal(eq.x, np.zeros(6))
    np.testing.assert_array_equal(eq.u, np.zeros(3))
    for p in (30.0, 60.0):
        eq = robot.equilibrium(p, robot.head)
        np.testing.assert_allclose(robot.step(eq.x, eq.u, p, robot.head), eq.x, atol=1e-12)
        assert eq.x[0] > 0.0  # leaning back into the forward push
        assert robot.fell(eq.x, eq.u, p, robot.head) is None
        assert np.all(np.abs(eq.u) <= robot.u_max)


def test_limits_are_anatomical_and_ankle_box_is_foot_tilt(robot):
    deg = np.degrees
    np.testing.assert_allclose(deg(robot.q_lower), [-20, -10, -120], atol=0.5)
    np.testing.assert_allclose(deg(robot.q_upper), [50, 135, 30], atol=0.5)
    tilt = 0.1 * robot.total_mass * robot.g
    assert abs(robot.u_max[0] - tilt) <= 0.5
    assert robot.u_max[0] <= 2 * 126.0
    assert np.all(robot.v_max > 0.0)


def test_other_sizes_scale(robot):
    small = reduction.reduced_human(1.60, 60.0)
    assert small.chain_height < robot.lengths.sum()
    assert small.mass == pytest.approx(robot.total_mass * 60.0 / 75.0, rel=0.01)
    text = reduction.reduce_human(1.60, 60.0)
    assert text != reduction.reduce_human()
    assert 'HumanLoader(height=1.6, weight=60, gender="m")' in text


def test_two_link_knee_locked_matches_the_three_link_at_upright(tmp_path, robot):
    path = reduction.write_two_link_urdf(tmp_path / "two.urdf")
    two = rb.Robot.from_urdf(path)
    assert two.nq == 2
    assert two.total_mass == pytest.approx(robot.total_mass, abs=1e-6)
    assert two.lengths.sum() == pytest.approx(robot.lengths.sum(), abs=1e-6)
    m3 = pin.crba(robot.model, robot.data, np.zeros(3))
    m2 = pin.crba(two.model, two.data, np.zeros(2))
    assert m2[0, 0] == pytest.approx(m3[0, 0], rel=1e-6)  # knee locked: same ankle inertia
    c2 = pin.centerOfMass(two.model, two.data, np.zeros(2))
    c3 = pin.centerOfMass(robot.model, robot.data, np.zeros(3))
    assert c2[2] == pytest.approx(c3[2], abs=1e-6)
    eq = two.equilibrium(0.0)
    np.testing.assert_array_equal(eq.x, np.zeros(4))


def test_two_link_scaled_table_one(tmp_path, robot):
    paper = rb.Robot.paper()
    two = rb.Robot.from_urdf(
        reduction.write_two_link_urdf(tmp_path / "scaled.urdf", method="scaled_table1")
    )
    s_len = robot.lengths.sum() / paper.lengths.sum()
    s_mass = robot.total_mass / paper.total_mass
    assert two.total_mass == pytest.approx(robot.total_mass, abs=1e-5)
    np.testing.assert_allclose(two.lengths, s_len * paper.lengths, atol=1e-6)
    m_two = pin.crba(two.model, two.data, np.zeros(2))
    m_paper = pin.crba(paper.model, paper.data, np.zeros(2))
    np.testing.assert_allclose(m_two, s_mass * s_len**2 * m_paper, rtol=1e-5)
    np.testing.assert_array_equal(two.q_lower, paper.q_lower)
    assert abs(two.u_max[0] - 0.1 * two.total_mass * two.g) <= 0.5


def test_write_is_atomic_and_returns_the_path(tmp_path):
    target = tmp_path / "models" / "human.urdf"
    out = reduction.write_reduced_urdf(target)
    assert out == target
    assert target.read_text(encoding="utf-8") == reduction.reduce_human()
    assert [p.name for p in target.parent.iterdir()] == ["human.urdf"]
    with pytest.raises(reduction.ReductionError, match="directory"):
        reduction.write_reduced_urdf(tmp_path)


@pytest.mark.parametrize(
    ("height", "weight", "word"),
    [(0.0, 75.0, "height"), (-1.8, 75.0, "height"), (math.nan, 75.0, "height"),
     (1.8, 0.0, "weight"), (1.8, -3.0, "weight"), (1.8, math.inf, "weight"),
     (1.8, "heavy", "weight")],
)  # fmt: skip
def test_bad_body_size_is_one_sentence(height, weight, word):
    with pytest.raises(ValueError) as err:
        reduction.reduce_human(height, weight)
    assert isinstance(err.value, reduction.ReductionError)
    message = str(err.value)
    assert re.fullmatch(rf"{word} must be a positive number of k?g?m?, got .*\.", message)
    assert "\n" not in message


def test_bad_method_and_gender_are_one_sentence():
    with pytest.raises(reduction.ReductionError, match="method must be"):
        reduction.two_link_equivalent(method="bogus")
    with pytest.raises(reduction.ReductionError, match="gender must be"):
        reduction.reduced_human(gender="x")


def test_cli_writes_both_bundled_models(tmp_path, capsys):
    from rt_balance.cli import main

    three, two = tmp_path / "three.urdf", tmp_path / "two.urdf"
    assert main(["model", "reduce", "--output", str(three)]) == 0
    assert main(["model", "reduce", "--two-link", "--output", str(two)]) == 0
    assert three.read_text() == bundled_urdf("three_link_human").read_text()
    assert two.read_text() == bundled_urdf("two_link_human").read_text()
    out = capsys.readouterr().out
    assert "ankle, knee, hip" in out and "ankle, hip" in out
