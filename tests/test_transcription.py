"""SQP on the multiple-shooting transcription: the 42 N head push, grids, infeasibility."""

import logging
import time

import numpy as np
import pytest

from rt_balance.cost import lqr
from rt_balance.robot import Robot, bundled_urdf
from rt_balance.trajopt.interior_qp import InteriorPointQp
from rt_balance.trajopt.problem import Problem, Status
from rt_balance.trajopt.transcription import (
    _STALL_ALPHA,
    _STALL_WINDOW,
    _stalled,
    _Transcription,
    solve_sqp,
)

log = logging.getLogger(__name__)

LIMIT_TOL = 1e-6


@pytest.fixture(scope="module")
def robot():
    return Robot.paper()


@pytest.fixture(scope="module")
def head42(robot):
    """The paper's 42 N constant head push from standing still, 300 knots, naive guess."""
    problem = Problem.build(robot, np.zeros(robot.nx), (42.0, robot.head), 300)
    return problem, solve_sqp(problem)


def check_feasible_solution(robot, problem, res):
    """A solution called feasible meets every limit and never falls."""
    assert res.status is Status.FEASIBLE, res.message
    for name, value in res.violation.items():
        assert value <= LIMIT_TOL, (name, value, problem.push[0])
    assert np.all(res.xs[1:, : robot.nq] >= robot.q_lower - LIMIT_TOL)
    assert np.all(res.xs[1:, : robot.nq] <= robot.q_upper + LIMIT_TOL)
    for k in range(problem.N):
        # The foot rows hold to LIMIT_TOL, so the CoP stays on the sole to LIMIT_TOL / f_z.
        assert robot.tilt_margin(res.xs[k], res.us[k], *problem.push[k]) >= -1e-8


def _foot(lin):
    """A linearisation's foot rows in the QP's order: the knots', then the held steps' ends'."""
    rows = [lin.c] if lin.held is None else [lin.c, lin.held.c]
    return np.concatenate([c.ravel() for c in rows])


@pytest.mark.parametrize("held_rows", [False, True])
def test_linearised_constraints_match_finite_differences(robot, held_rows):
    """The sparse QP rows (fixed pattern, values written in place) are the true Jacobians."""
    rng = np.random.default_rng(1)
    x0, push = np.array([0.05, -0.1, 0.3, -0.2]), np.array([[25.0, 0.4]] * 3 + [[-10.0, 0.6]] * 3)
    problem = Problem.build(robot, x0, push, held_rows=held_rows)
    tr = _Transcription(problem)
    z = tr.pack(
        problem.x0 + 0.05 * rng.normal(size=(7, robot.nx)), 5.0 * rng.normal(size=(6, robot.nu))
    )
    lin = tr.linearise(z)
    tr.solve_qp(z, lin)
    A_eq, C = tr.A_eq.toarray(), tr.C.toarray()
    eps = 1e-6
    for j in range(tr.n):
        dz = np.zeros(tr.n)
        dz[j] = eps
        hi, lo = tr.linearise(z + dz), tr.linearise(z - dz)
        d_defect = ((hi.xs[1:] - hi.f) - (lo.xs[1:] - lo.f)).ravel() / (2 * eps)
        np.testing.assert_allclose(A_eq[:, j], d_defect, atol=1e-6)
        np.testing.assert_allclose(C[tr.n :, j], (_foot(hi) - _foot(lo)) / (2 * eps), atol=1e-5)
        np.testing.assert_allclose(C[: tr.n, j], np.eye(tr.n)[:, j])
    # The QP's linear term is the cost gradient: compare with finite differences of J.
    for j in rng.choice(tr.n, 8, replace=False):
        dz = np.zeros(tr.n)
        dz[j] = eps
        fd = (tr.linearise(z + dz).cost - tr.linearise(z - dz).cost) / (2 * eps)
        assert tr.gradient(z)[j] == pytest.approx(fd, rel=1e-6, abs=1e-6)


def test_held_rows_are_each_steps_end_under_its_own_push(robot):
    """Row k of Problem.held_foot is the foot at (x_{k+1}, u_k) under push_k, across a change."""
    rng = np.random.default_rng(2)
    push = np.array([[25.0, 0.4]] * 3 + [[-10.0, 0.6]] * 3)
    problem = Problem.build(robot, np.zeros(robot.nx), push, held_rows=True)
    xs, us = 0.05 * rng.normal(size=(7, robot.nx)), 5.0 * rng.normal(size=(6, robot.nu))
    held = problem.held_foot(xs, us)
    for k in range(problem.N):
        force = robot.ankle_force(xs[k + 1], us[k], *push[k])
        np.testing.assert_allclose(held.c[k], problem.foot_values(us[k], force), atol=1e-9)
    assert not np.allclose(
        held.c[2], problem.foot_values(us[2], robot.ankle_force(xs[3], us[2], *push[3]))
    )


def test_held_rows_keep_the_foot_flat_to_the_end_of_every_held_step():
    """With held_rows the optimum's centre of pressure stays on the sole at each step's end.

    The three-link human under 30 N at the head: the optimum with the rows at
    the knots only puts the centre of pressure past the sole by the end of a
    held step (the rows there off by more than 1 N m); with held_rows it meets
    them, checked by the robot's own tilt margin at ``(x_{k+1}, u_k)``.
    """
    three = Robot.from_urdf(bundled_urdf("three_link_human"))
    x0, push = np.zeros(three.nx), (30.0, three.head)
    knots = solve_sqp(Problem.build(three, x0, push, 300))
    held = Problem.build(three, x0, push, 300, held_rows=True)
    res = solve_sqp(held)
    check_feasible_solution(three, held, res)
    assert held.violation(knots.xs, knots.us)["held_foot"] > 1.0
    assert res.violation["held_foot"] <= LIMIT_TOL
    for k in range(held.N):
        assert three.tilt_margin(res.xs[k + 1], res.us[k], *held.push[k]) >= -1e-8
    assert res.cost >= knots.cost  # a tighter problem


def test_head_push_42_converges_to_equilibrium(robot, head42):
    problem, res = head42
    check_feasible_solution(robot, problem, res)
    assert res.solver == "sqp"
    assert res.K.shape == (problem.N, robot.nu, robot.nx) and not res.K.any()
    assert res.cost == pytest.approx(problem.total_cost(res.xs, res.us))
    np.testing.assert_allclose(res.xs[-1, : robot.nq], [0.1012, 0.4907], atol=2e-3)
    assert np.abs(res.xs[-1, robot.nq :]).max() < 0.01
    assert np.all(np.isfinite(res.xs)) and np.all(np.isfinite(res.us))
    assert res.iterations >= 1 and res.solve_time > 0.0


def test_head_push_42_is_a_local_optimum(robot, head42):
    """Feasible neighbours cost more: bump the torques over a window, then steer back.

    A bump of the torques alone diverges (the body is an inverted pendulum), so after
    the window the LQR of the final equilibrium steers the perturbed body back to the
    solution; every neighbour meeting the limits must cost at least as much.
    """
    problem, res = head42
    gain = lqr(robot, robot.equilibrium(42.0, robot.head), problem.cost).K
    rng = np.random.default_rng(2)
    tried = 0
    for _ in range(12):
        start = int(rng.integers(120, 240))
        bump = rng.normal(size=robot.nu) * 0.3 * np.sin(np.linspace(0.0, np.pi, 15))[:, None]
        us = res.us.copy()
        xs = np.empty_like(res.xs)
        xs[0] = problem.x0
        for k in range(problem.N):
            if k >= start + 15:
                us[k] = res.us[k] - gain @ (xs[k] - res.xs[k])
            elif k >= start:
                us[k] = res.us[k] + bump[k - start]
            us[k] = np.clip(us[k], -problem.u_max, problem.u_max)
            xs[k + 1] = robot.step(xs[k], us[k], *problem.push[k])
        if max(problem.violation(xs, us).values()) > LIMIT_TOL:
            continue
        tried += 1
        assert problem.total_cost(xs, us) >= res.cost - 1e-9 * res.cost
    assert tried >= 6


def test_restart_from_a_perturbed_solution_finds_the_same_optimum(robot, head42):
    problem, res = head42
    rng = np.random.default_rng(3)
    again = solve_sqp(
        problem,
        res.xs + 0.01 * rng.normal(size=res.xs.shape),
        res.us + 0.5 * rng.normal(size=res.us.shape),
    )
    assert again.status is Status.FEASIBLE, again.message
    assert again.cost == pytest.approx(res.cost, rel=1e-5)
    np.testing.assert_allclose(again.xs, res.xs, atol=5e-3)


@pytest.mark.parametrize(("p", "r"), [(-40.0, 0.3), (-20.0, 0.6), (30.0, 0.0), (60.0, 0.3)])
def test_torso_pushes_feasible_solutions_meet_the_limits(robot, p, r):
    problem = Problem.build(robot, np.zeros(robot.nx), (p, r), 100)
    res = solve_sqp(problem)
    log.info("torso push %+.0f N at %.1f m: %s (%s)", p, r, res.status, res.message)
    # Pushes the robot survives: found from standing still, and within every limit.
    check_feasible_solution(robot, problem, res)


@pytest.mark.parametrize("v0", [(0.5, 0.0), (-1.0, 2.0), (0.5, -3.0)])
def test_initial_velocities_feasible_solutions_meet_the_limits(robot, v0):
    x0 = np.concatenate((np.zeros(robot.nq), v0))
    problem = Problem.build(robot, x0, (0.0, 0.0), 100)
    check_feasible_solution(robot, problem, solve_sqp(problem))


def test_infeasible_head_push_is_reported_fast(robot):
    problem = Problem.build(robot, np.zeros(robot.nx), (150.0, robot.head), 100)
    start = time.perf_counter()
    res = solve_sqp(problem)
    elapsed = time.perf_counter() - start
    assert res.status is Status.INFEASIBLE
    assert "infeasible" in res.message or "violation" in res.message
    assert np.all(np.isfinite(res.xs)) and np.all(np.isfinite(res.us))
    assert np.isfinite(res.cost)
    assert elapsed < 30.0


def dense_ipm(H, E, F):
    """An InteriorPointQp over dense H (n, n), E (m_e, n), F (m_i, n), and their values."""
    n, m_e = H.shape[0], E.shape[0]
    hr, hc = np.nonzero(np.ones_like(H))
    er, ec = np.nonzero(np.ones_like(E))
    fr, fc = np.nonzero(np.ones_like(F))
    qp = InteriorPointQp(n, hr, hc, er, ec, fr, fc, np.arange(n), n + np.arange(m_e))
    return qp, H[hr, hc], E[er, ec], F[fr, fc]


def test_interior_point_proves_infeasibility_only_of_infeasible_qps():
    """Farkas certificates from the interior point's multipliers, against the truth.

    In the box [-1, 1]^n, a row ``sum(z) <= d`` with ``d < -n`` cannot be met
    (infeasible); with ``d = 0`` z = 0 meets every row (feasible). An unfinished
    solve of the feasible QP must not be called infeasible.
    """
    rng = np.random.default_rng(3)
    n = 6
    for trial in range(20):
        A = rng.normal(size=(n, n))
        H = A @ A.T + np.eye(n)
        E = rng.normal(size=(2, n)) * 0.1
        F = np.vstack((np.ones(n), rng.normal(size=(2, n))))
        qp, hv, ev, fv = dense_ipm(H, E, F)
        g, e = rng.normal(size=n), np.zeros(2)
        lo, hi = -np.ones(n), np.ones(n)
        excess = 0.1 + trial * 0.05
        infeasible = qp.solve(hv, g, ev, e, lo, hi, fv, np.array([-n - excess, 5.0, 5.0]), 0 * g)
        assert not infeasible.converged and infeasible.infeasible, trial
        feasible = np.array([0.0, 5.0, 5.0])  # z = 0 meets every row
        done = qp.solve(hv, g, ev, e, lo, hi, fv, feasible, 0 * g)
        assert done.converged and not done.infeasible, trial
        unfinished = qp.solve(hv, g, ev, e, lo, hi, fv, feasible, 0 * g, max_iter=2)
        assert not unfinished.converged and not unfinished.infeasible, trial


def test_interior_point_certificate_agrees_with_proxsuite(robot):
    """The SQP's first QP of a 150 N head push: proven infeasible, as proxsuite finds it."""
    problem = Problem.build(robot, np.zeros(robot.nx), (150.0, robot.head), 100)
    tr = _Transcription(problem)
    z = tr.pack(np.tile(problem.x0, (problem.N + 1, 1)), np.zeros((problem.N, robot.nu)))
    lin = tr.linearise(z)
    status, _, _ = tr.solve_qp(z, lin)
    assert status == "PRIMAL_INFEASIBLE"
    assert not tr._initialised  # the interior point's proof: proxsuite never ran
    # The same QP (the values solve_qp wrote) given to proxsuite.
    b = tr.A_eq @ z - (lin.xs[1:] - lin.f).ravel()
    tr.qp.init(tr.H, tr.g, tr.A_eq, b, tr.C, tr.l, tr.u)
    tr.qp.solve()
    assert tr.qp.results.info.status.name == "PROXQP_PRIMAL_INFEASIBLE"


def test_near_limit_head_push_is_found_through_an_infeasible_qp(robot):
    """55 N at the head, 300 knots, from standing still: a QP on the way is infeasible.

    The SQP's iterate reaches a linearisation no trajectory satisfies; the
    continuation from half the push finds the trajectory (the robot survives up
    to about 62 N at the head), within every limit.
    """
    problem = Problem.build(robot, np.zeros(robot.nx), (55.0, robot.head), 300)
    start = time.perf_counter()
    res = solve_sqp(problem, tol=3e-3, rtol=1e-4)
    assert "continuation" in res.message, res.message
    assert res.status is Status.FEASIBLE, res.message
    assert max(res.violation.values()) <= 3e-3
    assert time.perf_counter() - start < 30.0


@pytest.mark.slow
def test_a_finer_continuation_solves_what_a_coarse_one_gives_up(robot):
    """56 N at the head from rest with the library's margins: the optimal
    controller's cold solve. Its continuation reaches 62 % of the push with steps
    down to 1/8 and gives it up; down to 1/16 it finds the trajectory, within
    every limit (55.5 and 56.5 N are found at both)."""
    problem = Problem.build(robot, np.zeros(robot.nx), (56.0, robot.head), 300, None, 0.003, 0.03)
    coarse = solve_sqp(problem, tol=3e-3, rtol=1e-3)
    assert coarse.status is Status.INFEASIBLE and "reached 62%" in coarse.message
    fine = solve_sqp(problem, tol=3e-3, rtol=1e-3, min_increment=1.0 / 16.0)
    assert fine.status is Status.FEASIBLE, fine.message
    assert max(fine.violation.values()) <= 3e-3
    with pytest.raises(ValueError):
        solve_sqp(problem, min_increment=0.0)


def test_stall_rule_needs_a_whole_window_of_crawling_steps():
    tol, small = 1e-8, 0.5 * _STALL_ALPHA
    crawl = [(small, 1.2)] * _STALL_WINDOW
    assert _stalled(crawl, 1.15, tol)
    assert not _stalled(crawl[1:], 1.15, tol)  # not a whole window yet
    assert not _stalled(crawl, 1.0, tol)  # reduced by more than 10 %
    assert not _stalled([*crawl[1:], (1.0, 1.2)], 1.15, tol)  # one full step
    assert not _stalled(crawl, 0.5 * tol, tol)  # feasible


def test_hopeless_start_is_given_up_within_seconds():
    """The three-link human after an ankle impulse of -0.5 rad/s, with the library's margins.

    From half the impulse the SQP reaches a point from which its steps crawl
    (1e-3) with the violation at 1.2 and every QP nearly infeasible: it ran all
    of its iterations there, about 20 of them in proxsuite at 10 s each (343 s).
    """
    from rt_balance.robot import bundled_urdf

    human = Robot.from_urdf(bundled_urdf("three_link_human"))
    x0 = np.zeros(human.nx)
    x0[human.nq] = -0.5
    problem = Problem.build(human, x0, (0.0, 0.0), 300, cop_margin=0.003, angle_margin=0.03)
    start = time.perf_counter()
    res = solve_sqp(problem, tol=3e-3, rtol=1e-4)
    assert res.status is Status.INFEASIBLE, res.message
    assert np.all(np.isfinite(res.xs)) and np.all(np.isfinite(res.us))
    assert time.perf_counter() - start < 60.0


def test_too_fast_initial_velocity_is_infeasible(robot):
    x0 = np.concatenate((np.zeros(robot.nq), [4.0, 0.0]))
    problem = Problem.build(robot, x0, (0.0, 0.0), 100)
    res = solve_sqp(problem)
    assert res.status is Status.INFEASIBLE, res.message
    assert np.all(np.isfinite(res.xs)) and np.all(np.isfinite(res.us))


def test_bad_input_is_one_clear_error(robot):
    problem = Problem.build(robot, np.zeros(robot.nx), (10.0, 0.3), 5)
    with pytest.raises(ValueError, match="guess"):
        solve_sqp(problem, us=np.zeros((4, robot.nu)))
    with pytest.raises(ValueError, match="not finite"):
        solve_sqp(problem, us=np.full((5, robot.nu), np.nan))
    with pytest.raises(ValueError, match="max_iter"):
        solve_sqp(problem, max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        solve_sqp(problem, tol=-1.0)


@pytest.mark.slow
def test_paper_grids_every_feasible_solution_meets_the_limits(robot):
    """The paper's grid of constant torso pushes and a grid of initial velocities."""
    cases = [((p, r), np.zeros(robot.nx)) for r in (0.0, 0.3, 0.6) for p in range(-80, 81, 10)]
    cases += [
        ((0.0, 0.0), np.array([0.0, 0.0, va, vh]))
        for va in (-1.5, -1.0, -0.5, 0.5, 1.0, 1.5)
        for vh in (-3.0, 0.0, 3.0)
    ]
    infeasible = []
    for push, x0 in cases:
        problem = Problem.build(robot, x0, push, 300)
        res = solve_sqp(problem)
        assert np.all(np.isfinite(res.xs)) and np.all(np.isfinite(res.us))
        if res.status is Status.INFEASIBLE:
            infeasible.append((push, tuple(x0[robot.nq :])))
        else:
            check_feasible_solution(robot, problem, res)
    log.info("infeasible grid points: %s", infeasible)
    # Small pushes are well inside what the robot survives: none may be called infeasible.
    assert not [(p, v) for (p, _), v in infeasible if abs(p) <= 30.0 and max(map(abs, v)) <= 0.5]
