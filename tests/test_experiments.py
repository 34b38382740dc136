"""Tests of the report of section VI (rt_balance.experiments)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rt_balance.controllers import BalanceController, LqrGainScheduling, PushToldLate
from rt_balance.cost import Cost, lqr
from rt_balance.experiments import largest_held_push, reproduce, run_cost, simulate
from rt_balance.library.build import BuildSettings, build_library
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.plant import PushProfile
from rt_balance.robot import Robot


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.paper()


@pytest.fixture(scope="module")
def small_library(tmp_path_factory: pytest.TempPathFactory) -> TrajectoryLibrary:
    """A small real library (head pushes to 20 N), built here.

    The default library takes far longer to build than a test may; the report code
    is the same whichever library it is given.
    """
    settings = BuildSettings(
        r_grid=(0.653,), p_max=20.0, p_step=10.0, p_tol=5.0, impulse_velocities=()
    )
    return build_library(Robot.paper(), settings, work_dir=tmp_path_factory.mktemp("library"))


@pytest.fixture(scope="module")
def quick_report(
    tmp_path_factory: pytest.TempPathFactory, small_library: TrajectoryLibrary
) -> tuple[Path, dict, list]:
    out = tmp_path_factory.mktemp("report")
    calls: list = []
    results = reproduce(out, quick=True, progress=lambda *a: calls.append(a), library=small_library)
    return out, results, calls


def test_largest_held_push_finds_a_threshold_within_tol() -> None:
    for limit in (3.2, 37.3, 59.9):
        tried: list[float] = []

        def held(p: float, limit: float = limit, tried: list = tried) -> bool:
            tried.append(p)
            return p <= limit

        value, fell, runs = largest_held_push(held, 80.0, 0.5)
        assert limit - 0.5 <= value <= limit < fell <= value + 0.5
        assert runs == len(tried)
    value, fell, runs = largest_held_push(lambda p: True, 40.0, 1.0)
    assert (value, fell, runs) == (40.0, math.inf, 1)
    assert largest_held_push(lambda p: False, 40.0, 1.0)[0] == 0.0
    with pytest.raises(ValueError):
        largest_held_push(lambda p: True, 0.0, 1.0)
    with pytest.raises(ValueError):
        largest_held_push(lambda p: True, 40.0, 1.0, step=0.0)


def test_largest_held_push_scan_finds_a_fall_below_a_held_push() -> None:
    # The three-link library's shape with the true state: a hole at 30-34 N below
    # pushes held to 43.6 N. Bisection from 94 N never tries the hole; the scan does.
    def held(p: float) -> bool:
        return not (30.0 <= p <= 34.0) and p <= 43.6

    value, fell, _ = largest_held_push(held, 94.0, 1.0)
    assert 42.6 <= value <= 43.6 < fell
    tried: list[float] = []

    def logged(p: float) -> bool:
        tried.append(p)
        return held(p)

    value, fell, runs = largest_held_push(logged, 94.0, 1.0, step=2.0)
    assert (value, fell) == (29.0, 30.0) and runs == len(tried) == 16
    assert all(held(p) for p in tried if p <= value)
    assert tried[:15] == [2.0 * k for k in range(1, 16)]
    # Monotone verdicts: the scan then bisects to the same bracket; a scan that
    # holds everywhere ends at upper, its last point.
    for limit in (3.2, 37.3, 59.9):
        value, fell, _ = largest_held_push(lambda p, limit=limit: p <= limit, 80.0, 0.5, 4.0)
        assert limit - 0.5 <= value <= limit < fell <= value + 0.5
    value, fell, runs = largest_held_push(lambda p: True, 9.0, 1.0, step=4.0)
    assert (value, fell, runs) == (9.0, math.inf, 3)


def test_held_push_searches_side_by_side_give_what_each_gives_alone(robot: Robot) -> None:
    from functools import partial

    from rt_balance.experiments import held_push_searches

    jobs = {
        (use_truth, sign): (
            robot,
            partial(LqrGainScheduling, robot, use_truth=use_truth),
            robot.head,
            sign * 60.0,
            6.0,
            20.0,
            2.0,
            0,
        )
        for use_truth in (True, False)
        for sign in (1, -1)
    }
    side_by_side = held_push_searches(jobs, workers=2)
    assert side_by_side == held_push_searches(jobs, workers=1)
    for value, fell, runs in side_by_side.values():
        assert 0.0 < value < fell <= value + 6.0 and runs >= 2
    # LQR gain scheduling given the truth falls near the paper's 36 N forward.
    assert 20.0 <= side_by_side[True, 1][0] < side_by_side[True, 1][1] <= 40.0


def test_run_cost_is_eq1_plus_terminal_value(robot: Robot) -> None:
    push = PushProfile.sequence((10.0, 20.0), robot.head, hold=0.5)
    trace = simulate(robot, LqrGainScheduling(robot, use_truth=True), push, 1.5)
    assert trace.balanced and len(trace.t) == 150
    cost = Cost.paper(robot)
    x_d = np.array([robot.equilibrium(p, robot.head).x for p in trace.p])
    running = sum(
        robot.T * (float((x - xd) @ (x - xd)) + float(u @ u))
        for x, xd, u in zip(trace.x[:-1], x_d, trace.u, strict=True)
    )
    eq_end = robot.equilibrium(20.0, robot.head)
    d = trace.x[-1] - eq_end.x
    expected = running + float(d @ lqr(robot, eq_end, cost).P @ d)
    assert math.isclose(trace.cost, expected, rel_tol=1e-9)
    assert math.isclose(run_cost(robot, trace), expected, rel_tol=1e-9)
    # The trace's true states follow the simulated robot: the push is applied from t = 0
    # and the robot leans back into it.
    assert trace.x[-1][0] > 0.0 and np.all(trace.p[:50] == 10.0)


def test_a_fall_costs_infinity(robot: Robot) -> None:
    trace = simulate(
        robot, LqrGainScheduling(robot, use_truth=True), PushProfile.constant(70.0, robot.head), 3.0
    )
    assert not trace.balanced and trace.fall_time is not None and trace.fall_time < 3.0
    assert trace.cost == math.inf and run_cost(robot, trace) == math.inf
    with pytest.raises(ValueError):
        simulate(robot, LqrGainScheduling(robot), PushProfile(), 0.0)


def test_quick_report_files_and_numbers(
    quick_report: tuple[Path, dict, list], small_library: TrajectoryLibrary
) -> None:
    out, results, calls = quick_report
    written = json.loads((out / "results.json").read_text())
    assert written == json.loads(json.dumps(results))
    report = (out / "report.md").read_text()
    for name in results["plots"]:
        assert (out / name).stat().st_size > 1000, name
        assert f"]({name})" in report, name
    for key in ("fig4_8", "fig9_12", "fig13_16"):
        rrd = results[key]["ekf"]["recording"]
        assert (out / rrd).stat().st_size > 1000
        for mode in ("ekf", "truth"):
            run = results[key][mode]
            assert run["use_truth"] == (mode == "truth")
            # A run that stands lasts the whole scenario and has a finite, positive cost;
            # one that falls says why and when, and costs infinity (null).
            if run["balanced"]:
                assert run["fell"] is None and run["cost"] > 0.0
                assert math.isclose(run["duration"], results[key]["duration"])
            else:
                assert run["fell"] and run["cost"] is None
                assert run["fall_time"] < results[key]["duration"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert calls and calls[-1][0] == calls[-1][1]
    # With the true state the 42 N push is known exactly and the controller uses the
    # library's trajectory for a forward push whose region is nearest (Fig. 2).
    phase = results["fig4_8"]["truth"]["phases"][0]
    assert (phase["p_hat_end"], phase["r_hat_end"]) == (42.0, 0.653)
    regions = {reg["trajectory"]: reg for reg in results["fig2"]["regions"]}
    region = regions[phase["trajectory"]]
    assert phase["trajectory_push"][0] > 0.0 and region["r_lo"] <= 0.653 <= region["r_hi"]
    # Limits: each search brackets its answer to the tolerance; the quick report uses
    # only cached bisection limits, and says which it lacks.
    tol = results["config"]["limit_tol"]
    cache = results["bisection_cache"]
    assert len(cache["cached"]) + len(cache["missing"]) + len(cache["computed_seconds"]) == 4
    for direction in ("forward", "backward"):
        lim = results["limits"][direction]
        for name in ("lqr_truth", "library_truth", "library_ekf"):
            falls = lim[f"{name}_falls_at"]
            assert falls is None or 0.0 < falls - lim[name] <= tol, (direction, name)
            if lim["bisection"] is not None:
                assert math.isclose(
                    lim[f"{name}_fraction_of_bisection"], lim[name] / lim["bisection"]
                )

    # Fig. 17: the optimal controller is the yardstick; the library is not much better.
    for row in results["fig17"]["rows"]:
        assert row["optimal"] is not None
        for name in ("library_truth", "library_ekf"):
            if row[name] is not None:
                assert row[name] >= 0.97 * row["optimal"], (row["p"], name)
    # The numbers written are the ones measured: a run repeated here gives the same cost,
    # and the goals are computed from the rows.
    row = results["fig17"]["rows"][-1]
    library = small_library
    again = simulate(
        Robot.paper(),
        BalanceController(Robot.paper(), library, use_truth=True),
        PushProfile.constant(row["p"], results["fig17"]["r"]),
        results["config"]["horizon"] * 0.01,
    )
    assert again.cost == pytest.approx(row["library_truth"] or math.inf, rel=1e-9)
    held = [r for r in results["fig17"]["rows"] if r["optimal"] is not None]
    excess = [
        math.inf if r["library_truth"] is None else r["library_truth"] / r["optimal"] - 1.0
        for r in held
    ]
    goal = results["goals"]["fig17_mean_within_5pct_truth"]
    if math.isfinite(float(np.mean(excess))):
        assert goal["value"] == pytest.approx(float(np.mean(excess)))
        assert goal["met"] == (goal["value"] <= 0.05)
    else:
        assert goal["value"] is None and not goal["met"]
    assert results["fig2"]["size"] == library.size
    assert results["fig2"]["size"] >= results["fig2"]["constant_push_trajectories"] >= 1
    assert set(results["goals"]) and all(
        isinstance(g["met"], bool) for g in results["goals"].values()
    )
    assert results["total_seconds"] < 300.0
    # Issue 8's section is there, after the two-link ones, on the three-link human.
    assert results["three_link"]["model"]["joints"] == ["ankle", "knee", "hip"]
    assert "## Beyond two links: the three-link human (issue 8)" in report


def test_fig17_side_by_side_is_the_serial_one(
    quick_report: tuple[Path, dict, list], small_library: TrajectoryLibrary, robot: Robot
) -> None:
    """Fig. 17's two directions in worker processes (the report's) give the rows of one process."""
    from rt_balance.controllers import OptimalController
    from rt_balance.experiments import ExperimentConfig, _fig17, _Limits, _Targets

    cfg = ExperimentConfig.for_run(True)
    targets = _Targets(robot, Cost.paper(robot))
    limits = _Limits(robot, cfg)  # the report's: cached limits only, as in its run
    classes = (OptimalController, BalanceController)
    serial = _fig17(robot, small_library, cfg, limits, targets, *classes, workers=1)
    side_by_side = quick_report[1]["fig17"]
    assert len(serial["rows"]) == 2 and {row["p"] > 0 for row in serial["rows"]} == {True, False}
    assert json.loads(json.dumps(serial)) == json.loads(json.dumps(side_by_side))


def test_interrupted_report_leaves_the_old_one(
    tmp_path: Path, small_library: TrajectoryLibrary
) -> None:
    (tmp_path / "report.md").write_text("old report\n")

    def stop(done: int, total: int, message: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        reproduce(tmp_path, quick=True, progress=stop, library=small_library)
    assert (tmp_path / "report.md").read_text() == "old report\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]


def test_unwritable_output_is_one_clear_error(
    tmp_path: Path, small_library: TrajectoryLibrary
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="cannot write the report"):
        reproduce(blocker / "reports", quick=True, library=small_library)


@pytest.mark.slow
def test_three_link_section_leaves_the_two_link_numbers_alone(
    tmp_path: Path, quick_report: tuple[Path, dict, list], small_library: TrajectoryLibrary
) -> None:
    """The same quick report without issue 8's section: every two-link figure but the timings."""
    _, with_section, _ = quick_report
    without = reproduce(tmp_path, quick=True, library=small_library, three_link=False)
    assert "three_link" not in without

    def figures(results: dict) -> dict:
        timing = ("step_time", "seconds", "started", "report_time", "recording")
        text = json.dumps({k: v for k, v in results.items() if k != "three_link"})

        def strip(obj: object) -> object:
            if isinstance(obj, dict):
                return {k: strip(v) for k, v in obj.items() if not any(t in k for t in timing)}
            if isinstance(obj, list):
                return [strip(v) for v in obj]
            return obj

        return strip(json.loads(text))

    a, b = figures(with_section), figures(without)
    a.pop("plots"), b.pop("plots")
    assert a == b


@pytest.mark.slow
def test_full_report_within_ten_minutes(tmp_path: Path) -> None:
    results = reproduce(tmp_path, quick=False)
    assert results["total_seconds"] <= 600.0
    assert len(results["fig17"]["rows"]) >= 10
    assert (
        results["limits"]["forward"]["library_truth"] >= results["limits"]["forward"]["lqr_truth"]
    )


def test_the_optimal_controllers_held_push_keeps_the_librarys_margins(
    robot: Robot, small_library: TrajectoryLibrary
) -> None:
    """The report's optimal_truth row: its controller is built with the library's
    build margins, searched like the others, and labelled with those margins."""
    from rt_balance.experiments import ExperimentConfig, _limits, _limits_markdown, _Targets

    class Bound:  # a bisection limit at hand, as the report's cache gives it
        def get(self, r: float, sign: int) -> float:
            return 20.0

    made: list[dict] = []

    def optimal(robot: Robot, **kwargs: float) -> LqrGainScheduling:
        made.append(kwargs)  # a quick stand-in that holds pushes on its own
        return LqrGainScheduling(robot, use_truth=True)

    cfg = ExperimentConfig(
        hold_duration=0.3, limit_tol=8.0, limit_controllers=("optimal_truth",), horizon=40
    )
    lim = _limits(
        robot,
        small_library,
        cfg,
        Bound(),
        _Targets(robot, Cost.paper(robot)),
        (BalanceController, LqrGainScheduling, optimal, PushToldLate),
        workers=1,  # the stand-in and its log stay in this process
    )
    build = small_library.settings["build"]
    want = {"cop_margin": build["cop_margin"], "angle_margin": build["angle_margin"]}
    assert made == [{"horizon": 40, **want}] * 2  # forward and backward
    assert lim["optimal_truth_margins"] == want
    for direction in ("forward", "backward"):
        assert 0.0 < lim[direction]["optimal_truth"] <= 24.0
    results = {"limits": lim, "config": {"limit_tol": cfg.limit_tol}}
    text = "\n".join(_limits_markdown(results))
    assert "the library's margins: CoP 3 mm, joints 0.03 rad" in text
    assert "The optimal controller follows the optimum itself" in text


def test_the_limits_section_sets_the_estimator_beside_the_push_told_late() -> None:
    """The report's library_late row, and the estimator's share of it."""
    from rt_balance.experiments import _limits_markdown

    def entry(bound: float, late: float, ekf: float) -> dict:
        out: dict = {"bisection": bound}
        for name, value in (("library_late", late), ("library_ekf", ekf)):
            out[name], out[f"{name}_falls_at"] = value, value + 0.5
            out[f"{name}_fraction_of_bisection"] = value / bound
        return out

    lim = {
        "r": 0.653,
        "hold_duration": 5.0,
        "forward": entry(69.7, 57.0, 60.5),
        "backward": entry(41.9, 37.0, 34.5),
    }
    text = "\n".join(_limits_markdown({"limits": lim, "config": {"limit_tol": 0.5}}))
    assert "| library controller, true state, push told one step late | 57.0 | 57.5 |" in text
    assert "holds 57.0 N forward and 37.0 N backward" in text
    assert "with the estimator it holds 106% and 93% of that" in text
