"""Library builds: adaptive regions, C_limit, resume after a kill, local and Dask executors."""

from dataclasses import replace

import distributed
import numpy as np
import pytest

import rt_balance as rb
from rt_balance.library import build
from rt_balance.library.build import BuildSettings, build_library, closed_loop_cost
from rt_balance.trajopt.problem import Problem

SMALL = BuildSettings(
    horizon=200,
    r_grid=(0.653,),
    p_max=30.0,
    p_step=10.0,
    p_tol=5.0,
    impulse_velocities=((0.3, 0.0),),
)
TINY = BuildSettings(**{**SMALL.__dict__, "p_max": 10.0, "impulse_velocities": ()})


def library_problem(robot, library, t, settings, held_rows=False):
    """The problem trajectory t of a library solves, with the build's horizon and margins."""
    p, r = library.arrays["push"][t]
    return Problem.build(
        robot,
        library.arrays["x0"][t],
        (p, r),
        settings.horizon,
        cop_margin=settings.cop_margin,
        angle_margin=settings.angle_margin,
        held_rows=held_rows,
    )


@pytest.fixture(scope="module")
def robot():
    return rb.Robot.paper()


@pytest.fixture(scope="module")
def small(robot, tmp_path_factory):
    return build_library(robot, SMALL, work_dir=tmp_path_factory.mktemp("small"))


def test_regions_tile_the_pushes(small, robot):
    a = small.arrays
    constant = a["kind"] == 0
    regions = a["region"][constant]
    order = np.argsort(regions[:, 0])
    lo, hi = regions[order, 0], regions[order, 1]
    np.testing.assert_allclose(lo[1:], hi[:-1])  # no gap, no overlap
    assert lo[0] < 0 < hi[-1]
    # each trajectory's push lies inside its own region
    push = a["push"][constant][order, 0]
    assert np.all((lo <= push) & (push <= hi))
    assert (a["kind"] == 1).sum() == 1


def test_every_library_trajectory_is_feasible_with_its_margins(small, robot):
    """Every limit is met with the build's margins: the CoP 3 mm inside the sole, 0.03 rad inside
    the joint limits."""
    assert (SMALL.cop_margin, SMALL.angle_margin) == (0.003, 0.03)
    for t in range(small.size):
        us = small.trajectory(t)[1]
        problem = library_problem(robot, small, t, SMALL)
        xs_full = problem.rollout(us)
        v = problem.violation(xs_full, us)
        assert v["torque"] <= 1e-6 and v["foot"] <= 1e-6, v
        assert v["angle"] <= 1e-4, v


def test_held_plans_keep_the_foot_flat_at_every_held_steps_end(small, robot, tmp_path):
    """With held_plans every trajectory meets the foot rows at each held step's end as well.

    Rolled out from its own torques on the model, each trajectory's centre of
    pressure stays on the sole (with the build's margins) at the end of every
    held step, where the knot optima of the same build leave it; the key of
    the settings changes only when the option is set.
    """
    held = replace(SMALL, impulse_velocities=(), held_plans=True)
    lib = build_library(robot, held, work_dir=tmp_path)
    assert held.key(robot) != SMALL.key(robot) == replace(SMALL, held_plans=False).key(robot)

    def worst_held_row(library, t):
        problem = library_problem(robot, library, t, held, held_rows=True)
        us = library.trajectory(t)[1]
        return problem.violation(problem.rollout(us), us)["held_foot"]

    assert lib.size >= 4
    assert max(worst_held_row(lib, t) for t in range(lib.size)) <= 1e-4
    assert max(worst_held_row(small, t) for t in range(small.size)) > 1e-3
    assert all(np.all(np.isfinite(lib.trajectory(t)[2])) for t in range(lib.size))


def test_margins_tighten_the_problem(robot):
    plain = Problem.build(robot, np.zeros(4), (30.0, robot.head), 20)
    tight = Problem.build(
        robot, np.zeros(4), (30.0, robot.head), 20, cop_margin=0.003, angle_margin=0.03
    )
    np.testing.assert_allclose(tight.x_lower[:2], plain.x_lower[:2] + 0.03)
    np.testing.assert_allclose(tight.x_upper[:2], plain.x_upper[:2] - 0.03)
    np.testing.assert_array_equal(tight.x_upper[2:], plain.x_upper[2:])
    assert tight.toe == pytest.approx(plain.toe - 0.003)
    assert tight.heel == pytest.approx(plain.heel + 0.003)
    with pytest.raises(ValueError, match="angle_margin"):
        Problem.build(robot, np.zeros(4), (0.0, 0.0), 20, angle_margin=2.0)


def test_closed_loop_cost_is_the_cost_on_its_own_push_and_inf_when_it_falls(robot):
    """C' of eq. (4)'s law: its own cost at its own push, above the optimum nearby, inf
    for a push it cannot hold."""
    head = robot.head
    law = rb.optimal_trajectory(robot, np.zeros(4), (20.0, head), 150)
    own = Problem.build(robot, np.zeros(4), (20.0, head), 150)
    assert closed_loop_cost(robot, law, (20.0, head), own) == pytest.approx(law.cost, rel=1e-6)
    opt = rb.optimal_trajectory(robot, np.zeros(4), (26.0, head), 150, warm_start=law)
    near = Problem.build(robot, np.zeros(4), (26.0, head), 150)
    c_prime = closed_loop_cost(robot, law, (26.0, head), near)
    assert opt.cost < c_prime < opt.cost + 1000.0
    far = Problem.build(robot, np.zeros(4), (120.0, head), 150)
    assert closed_loop_cost(robot, law, (120.0, head), far) == np.inf
    with pytest.raises(ValueError, match="constant push"):
        closed_loop_cost(robot, law, (30.0, head), near)


@pytest.mark.slow
def test_a_hard_push_keeps_the_margins(robot):
    """The 50 N head-push optimum bends the hip to its limit; planned with margins it stays 0.03
    rad short, and its CoP 3 mm inside the toe."""
    res = rb.optimal_trajectory(
        robot, np.zeros(4), (50.0, robot.head), cop_margin=0.003, angle_margin=0.03
    )
    assert res.feasible, res.message
    assert res.xs[:, 1].min() >= robot.q_lower[1] + 0.03 - 1e-4
    cop = [robot.cop(x, u, 50.0, robot.head) for x, u in zip(res.xs[:-1], res.us, strict=True)]
    assert max(cop) <= robot.foot.toe - 0.003 + 1e-6


@pytest.mark.slow
def test_regions_hold_their_pushes_within_c_limit(small, robot):
    """Inside a region, the chosen trajectory's control costs at most C_limit more than optimal."""
    from rt_balance.trajopt.optimal import optimal_trajectory

    a = small.arrays
    for t in np.flatnonzero(a["kind"] == 0):
        p_lo, p_hi = a["region"][t, :2]
        for p in (p_lo + 0.25 * (p_hi - p_lo), p_hi - 0.25 * (p_hi - p_lo)):
            r = a["push"][t, 1]
            opt = optimal_trajectory(robot, np.zeros(4), (p, r), SMALL.horizon)
            if not opt.feasible:
                continue
            law = _result(small, t)
            problem = Problem.build(robot, np.zeros(4), (p, r), SMALL.horizon)
            gap = closed_loop_cost(robot, law, (p, r), problem) - opt.cost
            assert gap < SMALL.c_limit * 1.5, (t, p, gap)


def _result(lib, t):
    xs, us, K = lib.trajectory(t)

    class R:
        pass

    res = R()
    res.xs = np.concatenate((xs, xs[-1:]))
    res.us, res.K = us, K
    return res


def _gaps(robot, lib, settings):
    """|C'(p) - C(p)| [cost] at the quarter points of every constant-push region of lib."""
    from rt_balance.trajopt.optimal import optimal_trajectory

    a, gaps = lib.arrays, []
    for t in np.flatnonzero(a["kind"] == 0):
        p_lo, p_hi = a["region"][t, :2]
        r = a["push"][t, 1]
        for p in (p_lo + 0.25 * (p_hi - p_lo), p_hi - 0.25 * (p_hi - p_lo)):
            args = (robot, np.zeros(4), (p, r), settings.horizon)
            margins = {"cop_margin": settings.cop_margin, "angle_margin": settings.angle_margin}
            problem = Problem.build(*args, **margins)
            opt = optimal_trajectory(*args, **margins)
            if opt.feasible:
                gaps.append(
                    abs(closed_loop_cost(robot, _result(lib, t), (p, r), problem) - opt.cost)
                )
    return np.array(gaps)


@pytest.mark.slow
def test_smaller_c_limit_gives_more_trajectories_and_a_smaller_gap(robot, tmp_path):
    """IV.C: a smaller C_limit cuts the pushes into more regions, each with less excess cost.

    Both builds bisect the region edges to 1.25 N (SMALL's 5 N cannot resolve the
    regions of C_limit 250, under 5 N wide near 30 N: its chain stops at once).
    """
    fine_grid = {**SMALL.__dict__, "p_tol": 1.25, "min_region": 0.5, "impulse_velocities": ()}
    coarse = BuildSettings(**{**fine_grid, "c_limit": 1000.0})
    fine = BuildSettings(**{**fine_grid, "c_limit": 250.0})
    lib_coarse = build_library(robot, coarse, work_dir=tmp_path / "coarse")
    lib_fine = build_library(robot, fine, work_dir=tmp_path / "fine")
    n_coarse = int((lib_coarse.arrays["kind"] == 0).sum())
    n_fine = int((lib_fine.arrays["kind"] == 0).sum())
    assert n_fine > n_coarse, (n_fine, n_coarse)
    gap_coarse, gap_fine = _gaps(robot, lib_coarse, coarse), _gaps(robot, lib_fine, fine)
    assert gap_fine.mean() < gap_coarse.mean(), (gap_fine.mean(), gap_coarse.mean())
    assert gap_fine.max() < gap_coarse.max(), (gap_fine.max(), gap_coarse.max())


def test_uniform_grid_and_recovery_trajectories(robot, tmp_path):
    """IV.A: constant pushes every uniform_p_step on the grid, and a recovery trajectory."""
    settings = BuildSettings(
        **{**TINY.__dict__, "adaptive": False, "recovery_angles": ((0.05, 0.1),)}
    )
    lib = build_library(robot, settings, work_dir=tmp_path)
    a = lib.arrays
    constant, recovery = a["kind"] == 0, a["kind"] == 2
    np.testing.assert_allclose(np.sort(a["push"][constant, 0]), [-10.0, 0.0, 10.0])
    regions = a["region"][constant][np.argsort(a["push"][constant, 0])]
    np.testing.assert_allclose(regions[:, :2], [[-15, -5], [-5, 5], [5, 15]])
    assert recovery.sum() == 1
    np.testing.assert_allclose(a["x0"][recovery][0], [0.05, 0.1, 0.0, 0.0])
    np.testing.assert_allclose(a["push"][recovery][0, 0], 0.0)
    for t in range(lib.size):
        us = lib.trajectory(t)[1]
        problem = Problem.build(robot, a["x0"][t], tuple(a["push"][t]), settings.horizon)
        v = problem.violation(problem.rollout(us), us)
        assert v["torque"] <= 1e-6 and v["foot"] <= 1e-6 and v["angle"] <= 1e-4, (t, v)
    rec = np.flatnonzero(recovery)[0]
    assert np.abs(lib.trajectory(rec)[0][-1]).max() < 0.05  # back upright


def test_resume_runs_nothing_twice(robot, tmp_path, monkeypatch):
    first = build_library(robot, TINY, work_dir=tmp_path)

    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished task ran again")

    monkeypatch.setattr(build, "_run_task", must_not_run)
    again = build_library(robot, TINY, work_dir=tmp_path)
    for name in ("xs", "us", "K", "region"):
        np.testing.assert_array_equal(first.arrays[name], again.arrays[name])


def test_process_pool_and_dask_match_the_local_build(robot, tmp_path):
    settings = TINY
    local = build_library(robot, settings, work_dir=tmp_path / "local")
    pool = build_library(robot, settings, workers=2, work_dir=tmp_path / "pool")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        dask = build_library(
            robot, settings, scheduler=cluster.scheduler_address, work_dir=tmp_path / "dask"
        )
    for other in (pool, dask):
        for name in ("xs", "us", "K", "region", "push"):
            np.testing.assert_array_equal(local.arrays[name], other.arrays[name])


def test_default_instantaneous_pushes_fit_any_chain():
    """Two values name the first and the last joint: the knee of the three-link human gets zero."""
    three = rb.Robot.from_urdf(rb.robot.bundled_urdf("three_link_human"))
    tasks = build._tasks(three, BuildSettings())
    starts = [args[1] for name, _, args in tasks if "impulse" in name]
    assert [list(x0[three.nq :]) for x0 in starts][-1] == [0.5, 0.0, -3.0]
    assert all(np.all(x0[: three.nq] == 0.0) for x0 in starts)
    with pytest.raises(ValueError, match="needs 3 values"):
        build._tasks(three, BuildSettings(impulse_velocities=((0.1, 0.2, 0.3, 0.4),)))
