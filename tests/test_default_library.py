"""The default library the wheel ships: it loads without a build and holds up."""

import json
import time

import numpy as np

import rt_balance as rb
from rt_balance.library import build
from rt_balance.library.build import BuildSettings
from rt_balance.library.store import TrajectoryLibrary, shipped_path
from rt_balance.trajopt.problem import Problem


def test_the_wheel_ships_the_default_library(tmp_path, monkeypatch):
    monkeypatch.setenv("RT_BALANCE_CACHE", str(tmp_path))
    robot = rb.Robot.paper()
    assert shipped_path(robot).is_file()

    def must_not_build(*args, **kwargs):
        raise AssertionError("built a library although the wheel ships it")

    monkeypatch.setattr(build, "build_library", must_not_build)
    t0 = time.perf_counter()
    library = TrajectoryLibrary.default(robot)
    assert time.perf_counter() - t0 < 5.0  # goal: under a second; headroom for a busy machine
    settings = json.loads(json.dumps(BuildSettings().record()))
    assert library.settings["build"] == settings
    assert library.size >= 10


def test_every_default_trajectory_meets_the_limits():
    robot = rb.Robot.paper()
    library = TrajectoryLibrary.load(shipped_path(robot), robot)
    horizon = BuildSettings().horizon
    for t in range(library.size):
        us = library.trajectory(t)[1]
        assert len(us) == horizon
        p, r = library.arrays["push"][t]
        problem = Problem.build(robot, library.arrays["x0"][t], (p, r), horizon)
        v = problem.violation(problem.rollout(us), us)
        assert v["torque"] <= 1e-6 and v["foot"] <= 1e-6 and v["angle"] <= 1e-4, (t, v)
        lo, hi = library.arrays["region"][t, :2]
        if library.arrays["kind"][t] == 0:
            assert lo <= p <= hi
    assert np.isfinite(library.arrays["cost"]).all()
