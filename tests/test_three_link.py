"""The three-link human (ankle, knee, hip): the squat strategy and the report's section."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rt_balance import squat, three_link
from rt_balance.experiments import _Plots, _Staging
from rt_balance.library.build import BuildSettings
from rt_balance.library.store import TrajectoryLibrary, default_path
from rt_balance.robot import Robot, bundled_urdf

SQUAT_PUSH = 30.0
"""A large forward head push for the three-link human [N] (half its bisection limit, over 60 N)."""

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


@pytest.fixture(scope="module")
def small_library(robot: Robot) -> TrajectoryLibrary:
    """Three forward head-push trajectories of 1 s (0, 15 and 30 N), each region 15 N wide.

    Far smaller than the default three-link library, which takes over a minute to build;
    the section's code is the same whichever library it is given.
    """
    solved = squat.squat_trajectories(robot, (0.0, 15.0, 30.0), horizon=SHORT)
    regions = [(-7.5, 7.5), (7.5, 22.5), (22.5, 100.0)]
    return TrajectoryLibrary.from_trajectories(
        robot,
        [(res.xs, res.us, res.K) for _, res in solved],
        np.array([(p, robot.head) for p, _ in solved]),
        np.array([(lo, hi, 0.0, robot.head) for lo, hi in regions]),
    )


def test_quick_section_figures(
    tmp_path: Path, small_library: TrajectoryLibrary, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RT_BALANCE_CACHE", str(tmp_path / "cache"))
    staging = _Staging(tmp_path)
    plots = _Plots(Robot.paper(), staging)
    cfg = three_link.ThreeLinkConfig.for_run(quick=True)
    section = three_link.three_link_section(cfg, plots, use_cache=False, library=small_library)
    section["goals"] = three_link.goals(section)
    staging.commit()
    staging.discard()
    assert json.loads(json.dumps(section)) == json.loads(json.dumps(section, default=str))
    assert section["model"]["joints"] == ["ankle", "knee", "hip"]
    assert section["yardstick"]["mass"] == pytest.approx(section["model"]["mass"])
    assert section["yardstick"]["height"] == pytest.approx(section["model"]["height"])
    # Without a cache the quick section has no bisection limit and says so.
    for name in (three_link.MODEL, three_link.YARDSTICK):
        assert section["bisection"][name]["value"] is None
        assert section["bisection"][name]["missing"]
    rows = section["squat"]["rows"]
    assert [r["p"] for r in rows] == list(cfg.squat_pushes)
    assert section["goals"]["squat_knee_bend"]["value"] == max(r["knee_bend"] for r in rows)
    for plot in section["plots"].values():
        assert (tmp_path / plot).stat().st_size > 1000
    # The held-push searches bracket their answers to the resolution.
    held = section["held"]
    for name in ("library_ekf", "library_truth"):
        falls = held[f"{name}_falls_at"]
        assert falls is None or 0.0 < falls - held[name] <= cfg.limit_tol
    assert held["library_truth"] >= 15.0
    # The quick section builds no library for the yardstick, and says so.
    assert section["yardstick_library"] is None and section["held_yardstick"] is None
    for key in ("step_time", "step_time_truth"):
        step = section[key]
        assert 0.0 < step["p50"] <= step["p99"] <= step["max"]
        assert step["complete"] == (step["steps"] >= round(step["duration"] / 0.01))
        assert step["runs"] >= 1 and 0 <= step["falls"] <= step["runs"]
    step = section["step_time"]
    assert section["goals"]["step_p99"]["met"] == (
        step["complete"] and step["p99"] <= three_link.STEP_GOAL
    )
    # A library handed in carries no build record: the build goal is not claimed.
    assert section["library"]["build"] is None
    assert section["goals"]["library_build"] == {"value": None, "met": False}
    text = "\n".join(three_link.markdown(section, 60.0))
    for plot in section["plots"].values():
        assert f"]({plot})" in text
    assert "two-link human has no default library at hand" in text
    # With one, its held pushes fill the yardstick's row.
    section["held_yardstick"] = {**held, "library_ekf": 12.25, "library_truth": 34.5}
    section["yardstick_library"] = {"size": 3, "build": None, "file": "library-x.npz"}
    text = "\n".join(three_link.markdown(section, 60.0))
    assert "| two-link human (knee locked) | — | 12.2 | 34.5 |" in text
    assert "default library: 3 trajectories, not built by this code" in text


def test_the_section_uses_the_default_library(
    robot: Robot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The report's three-link library is the one ``rt-balance run --model`` loads."""
    monkeypatch.setenv("RT_BALANCE_CACHE", str(tmp_path))
    library, path = three_link.three_link_library(robot, build=False)
    assert library is None
    assert path == default_path(robot)
    assert path.name == f"library-{BuildSettings().key(robot)[:16]}.npz"


def test_library_controller_stands_under_small_head_pushes(
    robot: Robot, small_library: TrajectoryLibrary
) -> None:
    """The three-link controller with its default IMM stands under 5 and 10 N head pushes.

    All 16 of these runs hold (seeds 0-7, and 16 of the next 16 seeds); the
    bound leaves one run to rounding on another machine. With the force rows'
    allowance of the paper's robot (0.1 N instead of the three-link human's
    0.3 N) 13 and 15 held. When the IMM's angle-curvature terms came in (a
    bent knee drops the centre of mass with an acceleration quadratic in the
    bend, 1e4 N/rad^2 in f_z, which the first-order filter read as motion)
    they held 14 against 10 without them; on this short-horizon library they
    then held 13 either way (their effect shows on the default library:
    module docstring of rt_balance/push_imm.py). This test caught a
    re-initialisation that took a NaN offset of f_z (12 then).
    """
    from rt_balance.controllers import BalanceController
    from rt_balance.experiments import simulate
    from rt_balance.plant import PushProfile

    held = 0
    for p in (5.0, 10.0):
        for seed in range(8):
            controller = BalanceController(robot, small_library)
            trace = simulate(robot, controller, PushProfile.constant(p, robot.head), 5.0, seed=seed)
            held += trace.fell is None
    assert held >= 15, held
