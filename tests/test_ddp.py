"""Control-limited DDP: box QP, constraint rows, the paper's 42 N push, gains, bad input."""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from rt_balance.robot import Robot
from rt_balance.trajopt.ddp import (
    DdpSettings,
    _command_kernel,
    _Ddp,
    _Rollout,
    _Step,
    gains_at,
    policy_rollout,
    solve_ddp,
)
from rt_balance.trajopt.optimal import held_plan, optimal_trajectory
from rt_balance.trajopt.problem import Problem, Status
from rt_balance.trajopt.small_qp import active_set_law, solve_small_qp
from rt_balance.trajopt.transcription import solve_sqp


@pytest.fixture(scope="module")
def robot():
    return Robot.paper()


@pytest.fixture(scope="module")
def head42(robot):
    """The paper's 42 N constant head push: SQP, then DDP from the SQP solution."""
    problem = Problem.build(robot, np.zeros(robot.nx), (42.0, robot.head), 300)
    sqp = solve_sqp(problem)
    ddp = solve_ddp(problem, sqp.us, sqp.xs)
    return problem, sqp, ddp


def test_small_qp_matches_brute_force():
    """The knot QP (a few controls, box and general rows) against every active set."""
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 4))
        m = int(rng.integers(1, 8))
        L = rng.normal(size=(n, n))
        H = L @ L.T + 0.1 * np.eye(n)
        g = rng.normal(size=n) * 3.0
        A = rng.normal(size=(m, n))
        b = rng.normal(size=m)
        sol = solve_small_qp(H, np.linalg.inv(H), g, A, b)
        # Brute force: the best feasible stationary point over every set of equality rows.
        best = np.inf
        for size in range(n + 1):
            for rows in itertools.combinations(range(m), size):
                rows = list(rows)
                K = np.block([[H, A[rows].T], [A[rows], np.zeros((size, size))]])
                if abs(np.linalg.det(K)) < 1e-12:
                    continue
                y = np.linalg.solve(K, np.concatenate((-g, b[rows])))[:n]
                if np.all(A @ y <= b + 1e-9):
                    best = min(best, 0.5 * y @ H @ y + g @ y)
        if sol is None:
            assert best == np.inf
            continue
        assert np.all(A @ sol.x <= b + 1e-8)
        assert 0.5 * sol.x @ H @ sol.x + g @ sol.x <= best + 1e-9 * (1.0 + abs(best))
        assert np.all(sol.lam >= 0.0)
        # Stationarity with the multipliers of the active rows.
        grad = H @ sol.x + g + A[sol.active].T @ sol.lam
        assert np.abs(grad).max() < 1e-7 * (1.0 + np.abs(g).max())
        # A guessed working set, right or wrong, gives the same minimiser.
        for guess in (sol.active, np.array([int(rng.integers(m))])):
            again = solve_small_qp(H, np.linalg.inv(H), g, A, b, guess)
            np.testing.assert_allclose(again.x, sol.x, atol=1e-8)


def test_active_set_law_keeps_active_rows_as_x_moves():
    """The working-set gains of eq. (5): the solution's derivative with moving rows."""
    rng = np.random.default_rng(4)
    H = np.array([[2.0, 0.3], [0.3, 1.0]])
    g = np.array([-3.0, 1.0])
    A = np.array([[1.0, 0.0], [0.5, 1.0], [-1.0, 0.2]])
    D = rng.normal(size=(3, 4))  # rows move as A u <= b - D dx
    b = np.array([0.5, 0.4, 2.0])
    Gq = rng.normal(size=(2, 4))  # the gradient moves as g + Gq' ... : g(dx) = g + Gx dx
    H_inv = np.linalg.inv(H)
    sol = solve_small_qp(H, H_inv, g, A, b)
    assert sol.active.size >= 1
    free = -H_inv @ np.column_stack((g, Gq))
    rhs = np.column_stack((b, -D))
    Y = active_set_law(H_inv, A, free, rhs, sol.active)
    np.testing.assert_allclose(Y[:, 0], sol.x, atol=1e-12)
    eps = 1e-6
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        moved = solve_small_qp(H, H_inv, g + Gq @ dx, A, b - D @ dx)
        np.testing.assert_allclose((moved.x - sol.x) / eps, Y[:, 1 + j], atol=1e-6)


def test_combined_robot_calls_match_the_per_knot_ones(robot):
    """One ABA-derivative call per knot for the step and the ankle force, as the separate calls."""
    rng = np.random.default_rng(5)
    N = 40
    xs = np.column_stack(
        (rng.uniform(robot.q_lower, robot.q_upper, (N, 2)), rng.uniform(-2.0, 2.0, (N, 2)))
    )
    us = rng.uniform(-robot.u_max, robot.u_max, (N, 2))
    push = np.column_stack((rng.uniform(-80.0, 80.0, N), rng.uniform(0.0, robot.head, N)))
    push[:3, 0] = 0.0
    d = robot.trajectory_derivatives(xs, us, push)
    for k in range(N):
        step = robot.step_derivatives(xs[k], us[k], *push[k])
        force = robot.ankle_force_derivatives(xs[k], us[k], *push[k])
        for got, want in (
            (d.x_next[k], step.x_next),
            (d.fx[k], step.fx),
            (d.fu[k], step.fu),
            (d.force[k], force.f),
            (d.force_x[k], force.dx),
            (d.force_u[k], force.du),
        ):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(
            robot.ankle_force_control_jacobian(xs[k, :2]), force.du, rtol=1e-12, atol=1e-10
        )
        x_next, f = robot.step_and_force(xs[k], us[k], *push[k])
        np.testing.assert_allclose(x_next, robot.step(xs[k], us[k], *push[k]), atol=1e-12)
        np.testing.assert_allclose(f, robot.ankle_force(xs[k], us[k], *push[k]), atol=1e-9)
    with pytest.raises(ValueError, match="push"):
        robot.trajectory_derivatives(xs, us, push + np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        robot.trajectory_derivatives(np.full_like(xs, np.nan), us, push)


def one_knot(step, x, u, tau, p, r, x_next, f):
    """The forward pass's knot (:meth:`_Step.knot`) at x with the torques u, tau: its worst row."""
    nx, nu = x.size, u.size
    run = _Rollout(
        np.array([x, np.zeros(nx)]), u[None].copy(), np.empty((1, 2)), u[None].copy(),
        np.zeros((1, nu, nx)), np.array([x, x]), np.full(nu, np.inf), np.array([[p, r]]),
        step.chain, step.link, tau.copy(),
    )  # fmt: skip
    worst = step.knot(run, 0, False)
    x_next[:], f[:] = run.xs[1], run.force[0]
    return worst


def test_forward_pass_step_matches_the_robot(robot):
    """The forward pass's unchecked knot is Robot.step_and_force and Problem.foot_values."""
    rng = np.random.default_rng(6)
    problem = Problem.build(robot, np.zeros(robot.nx), (0.0, 0.0), 5)
    margin = 1e-6
    step = _Step(problem, margin)
    u, tau, x_next, f = np.empty(2), np.empty(2), np.empty(4), np.empty(2)
    for k in range(30):
        x = np.concatenate((rng.uniform(robot.q_lower, robot.q_upper), rng.uniform(-2, 2, 2)))
        u_ff = rng.uniform(-1.2 * robot.u_max, 1.2 * robot.u_max)  # some beyond the box
        p, r = (0.0, 0.0) if k < 3 else (rng.uniform(-80.0, 80.0), rng.uniform(0.0, robot.head))
        G = rng.normal(size=(2, 4)) if k % 2 else np.zeros((2, 4))
        x_nom = x + rng.normal(scale=0.01, size=4)
        _command_kernel(x, u_ff, G, x_nom, problem.u_max, p, r, step.chain, step.link, u, tau)
        want_u = np.clip(u_ff + G @ (x - x_nom), -problem.u_max, problem.u_max)
        np.testing.assert_allclose(u, want_u, rtol=1e-14, atol=1e-12)
        worst = one_knot(step, x, u, tau, p, r, x_next, f)
        want_x, want_f = robot.step_and_force(x, u, p, r)
        np.testing.assert_allclose(x_next, want_x, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(f, want_f, rtol=1e-13, atol=1e-9)
        rows = problem.foot_values(u, want_f)
        assert worst == pytest.approx(rows.max() + margin, rel=1e-12, abs=1e-9)


def test_forward_pass_projection_is_the_small_qp_on_the_exact_foot_rows(robot):
    """_Step.project: the torques nearest u (H metric) meeting the box and the foot rows.

    Checked against solve_small_qp on rows built from Robot.ankle_force_control_jacobian,
    and by stepping the robot at the projected torques.
    """
    rng = np.random.default_rng(11)
    problem = Problem.build(robot, np.zeros(robot.nx), (0.0, 0.0), 5)
    margin = 1e-6
    step = _Step(problem, margin)
    box = np.vstack((np.eye(2), -np.eye(2)))
    u, tau, x_next, f = np.empty(2), np.empty(2), np.empty(4), np.empty(2)
    projected = infeasible = 0
    for j in range(1500):
        # One state in three spins fast enough to lift the foot whatever the torques.
        spin = 1.0 if j % 3 else 8.0
        x = np.concatenate((rng.uniform(-0.3, 0.3, 2), rng.uniform(-spin, spin, 2)))
        p = rng.uniform(-150.0, 150.0)
        u_ff = rng.uniform(-problem.u_max, problem.u_max)
        L = rng.normal(size=(2, 2))
        H = L @ L.T + 0.1 * np.eye(2)
        _command_kernel(
            x,
            u_ff,
            np.zeros((2, 4)),
            x,
            problem.u_max,
            p,
            robot.head,
            step.chain,
            step.link,
            u,
            tau,
        )
        if one_knot(step, x, u, tau, p, robot.head, x_next, f) <= 0.0:
            continue
        u_before, push_tau = u.copy(), tau - u
        D = robot.ankle_force_control_jacobian(x[:2])
        rows = problem.foot_jacobians(np.zeros((2, 0)), D)[1]
        c = problem.foot_values(u_before, f) + margin
        A = np.vstack((box, rows))
        b = np.concatenate((problem.u_max - u_before, problem.u_max + u_before, -c))
        want = solve_small_qp(H, np.linalg.inv(H), np.zeros(2), A, b)
        ok = step.project(x, u, tau, f, H, np.linalg.inv(H), problem.u_max)
        assert ok == (want is not None)
        if not ok:
            infeasible += 1
            np.testing.assert_array_equal(u, u_before)
            continue
        projected += 1
        want_u = np.clip(u_before + want.x, -problem.u_max, problem.u_max)
        np.testing.assert_allclose(u, want_u, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(tau - u, push_tau, atol=1e-9)
        assert np.all(np.abs(u) <= problem.u_max)
        assert one_knot(step, x, u, tau, p, robot.head, x_next, f) <= 1e-9
    assert projected > 100 and infeasible > 10, (projected, infeasible)


def test_policy_rollout_reproduces_its_own_trajectory_and_keeps_the_limits(robot, head42):
    problem, _, ddp = head42
    xs, us, force = policy_rollout(problem, ddp.xs, ddp.us, ddp.K)
    np.testing.assert_allclose(xs, ddp.xs, atol=1e-6)
    np.testing.assert_allclose(us, ddp.us, atol=1e-4)
    # Under a harder push the law is clipped to the box and kept inside the foot rows.
    harder = Problem.build(robot, np.zeros(robot.nx), (43.0, robot.head), problem.N)
    xs, us, force = policy_rollout(harder, ddp.xs, ddp.us, ddp.K)
    assert np.all(np.abs(us) <= harder.u_max)
    assert harder.foot_values(us, force).max() <= 1e-9
    assert np.abs(xs[-1] - ddp.xs[-1]).max() > 1e-3  # it did move
    for k in range(0, problem.N, 30):
        x_next, f = robot.step_and_force(xs[k], us[k], *harder.push[k])
        np.testing.assert_allclose(xs[k + 1], x_next, atol=1e-12)
        np.testing.assert_allclose(force[k], f, atol=1e-9)


def test_foot_rows_and_jacobians_match_problem_path(robot):
    rng = np.random.default_rng(1)
    problem = Problem.build(robot, np.zeros(robot.nx), (30.0, 0.4), 5)
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:] = rng.uniform(-0.3, 0.3, ddp.xs.shape)
    ddp.us[:] = rng.uniform(-40.0, 40.0, ddp.us.shape)
    ddp.force[:] = [robot.ankle_force(ddp.xs[k], ddp.us[k], 30.0, 0.4) for k in range(5)]
    ddp.linearise()
    c = ddp.foot_rows(ddp.us, ddp.force) - ddp.s.foot_margin
    cz = ddp.foot_jacobian()
    for k in range(problem.N):
        ref = problem.path(k, ddp.xs[k], ddp.us[k])
        np.testing.assert_allclose(c[k], ref.c, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(cz[k], np.hstack((ref.cx, ref.cu)), rtol=1e-12, atol=1e-9)


def test_second_derivatives_match_central_differences(robot):
    problem = Problem.build(robot, np.zeros(robot.nx), (30.0, 0.4), 2)
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:] = [[0.1, 0.3, 0.5, -0.4]] * 3
    ddp.us[:] = [[10.0, -5.0]] * 2
    ddp.force[:] = [robot.ankle_force(ddp.xs[k], ddp.us[k], 30.0, 0.4) for k in range(2)]
    ddp.linearise(second_order=True)
    x, u = ddp.xs[0], ddp.us[0]
    h = 1e-5
    for j in range(robot.nx + robot.nu):
        dz = np.zeros(robot.nx + robot.nu)
        dz[j] = h
        plus = robot.step_derivatives(x + dz[:4], u + dz[4:], 30.0, 0.4)
        minus = robot.step_derivatives(x - dz[:4], u - dz[4:], 30.0, 0.4)
        fd = (np.hstack((plus.fx, plus.fu)) - np.hstack((minus.fx, minus.fu))) / (2 * h)
        np.testing.assert_allclose(ddp.J2[0, :, :, j], fd, rtol=1e-4, atol=1e-5)
        plus = robot.ankle_force_derivatives(x + dz[:4], u + dz[4:], 30.0, 0.4)
        minus = robot.ankle_force_derivatives(x - dz[:4], u - dz[4:], 30.0, 0.4)
        fd = (np.hstack((plus.dx, plus.du)) - np.hstack((minus.dx, minus.du))) / (2 * h)
        np.testing.assert_allclose(ddp.force_zz[0, :, :, j], fd, rtol=1e-4, atol=1e-4)


def test_head_push_42N_ddp_meets_sqp_optimum(head42):
    problem, sqp, ddp = head42
    assert ddp.status is Status.FEASIBLE, ddp.message
    assert sqp.violation["dynamics"] < 1e-6 and max(sqp.violation.values()) < 1e-6
    assert abs(ddp.cost - sqp.cost) <= 1e-3 * sqp.cost
    v = problem.violation(ddp.xs, ddp.us)
    assert v == ddp.violation
    assert v["dynamics"] <= 1e-6 and v["torque"] <= 1e-6 and v["foot"] <= 1e-6
    assert v["angle"] <= 1e-4 and v["velocity"] <= 1e-4
    # The push is recovered: the robot ends at the equilibrium that leans into it.
    np.testing.assert_allclose(ddp.xs[-1], problem.x_d[-1], atol=1e-2)
    # Result contract: shapes, finiteness, cost, solver.
    N, nx, nu = problem.N, 4, 2
    assert ddp.xs.shape == (N + 1, nx) and ddp.us.shape == (N, nu) and ddp.K.shape == (N, nu, nx)
    assert np.isclose(ddp.cost, problem.total_cost(ddp.xs, ddp.us))
    assert ddp.solver == "ddp" and ddp.iterations >= 1 and ddp.solve_time > 0.0
    assert np.all(np.isfinite(ddp.K))


def fresh_gains(problem, result):
    """-G of one exact backward pass at the result, every knot's second derivatives computed there.

    With the result's multipliers and penalties, as its last pass had them.
    """
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:], ddp.us[:] = result.xs, result.us
    robot = problem.robot
    ddp.force[:] = [
        robot.ankle_force(result.xs[k], result.us[k], *problem.push[k]) for k in range(problem.N)
    ]
    m = result.multipliers
    ddp.lam_foot[:], ddp.lam_up[:], ddp.lam_lo[:] = m["lam_foot"], m["lam_up"], m["lam_lo"]
    ddp.mu_foot, ddp.mu_state = m["mu_foot"], m["mu_state"]
    ddp.linearise(second_order=True)
    ddp.backward(*ddp.cost_terms())
    return -ddp.G


def test_returned_gains_are_those_of_the_solution(robot, head42):
    """K from second derivatives at the solution, knot by knot, not from ones a step stale.

    The iterations reuse a knot's second derivatives while it moves less than
    DdpSettings.reuse; the last passes compute them again. Before they did,
    the gains of the knots just after the onset were off by up to 15 % of
    their size (knot 4, the SQP start; 0.8 % warm-started); now by 4e-5 and
    2.3e-4 (which foot rows count as held in H moves between passes).
    """
    problem, _, cold = head42
    near = optimal_trajectory(robot, np.zeros(robot.nx), (39.5, robot.head), 300)
    warm = optimal_trajectory(robot, np.zeros(robot.nx), (42.0, robot.head), 300, warm_start=near)
    for result in (cold, warm):
        assert result.feasible, result.message
        K = fresh_gains(problem, result)
        per_knot = np.abs(result.K - K).max(axis=(1, 2)) / np.abs(K).max(axis=(1, 2))
        assert per_knot.max() <= 1e-3, (per_knot.argmax(), per_knot.max())


def test_gains_at_a_nominal_are_one_exact_backward_pass_there(robot):
    """gains_at is the exact backward pass at the trajectory it is given.

    At the DDP's solution it is the solution's own gains (to the 1e-3 of the
    test above). Along the held plan of the same push (the SQP with the held
    rows from it; 45 N at the head, whose optimum leaves the held rows by 1.9 N
    m) it differs from them, and it does not depend on the foot-row
    multipliers handed in: the plan's knot rows all have slack, where the
    optimum's multipliers would have moved the gains by a third.
    """
    problem = Problem.build(robot, np.zeros(robot.nx), (45.0, robot.head), 300)
    ddp = optimal_trajectory(robot, problem.x0, (45.0, robot.head), 300)
    assert ddp.feasible and ddp.solver == "ddp", ddp.message
    K = gains_at(problem, ddp.xs, ddp.us, ddp.multipliers)
    np.testing.assert_allclose(K, fresh_gains(problem, ddp), rtol=0, atol=1e-9)
    per_knot = np.abs(ddp.K - K).max(axis=(1, 2)) / np.abs(K).max(axis=(1, 2))
    assert per_knot.max() <= 1e-3
    held = held_plan(ddp, problem)
    assert held is not None and held.solver == "held"
    assert held.violation["held_foot"] <= 1e-6
    assert replace(problem, held_rows=True).violation(ddp.xs, ddp.us)["held_foot"] > 1.0
    assert np.abs(held.K - ddp.K).max() > 1e-3 * np.abs(ddp.K).max()
    m = ddp.multipliers
    for lam in (2.0 * m["lam_foot"], np.zeros_like(m["lam_foot"])):
        again = gains_at(problem, held.xs, held.us, {**m, "lam_foot": lam})
        np.testing.assert_array_equal(again, held.K)
    assert not np.allclose(fresh_gains(problem, held), held.K, rtol=0.1)


def test_second_derivatives_are_computed_again_where_the_nominal_moved(robot, head42):
    """Knots moved past DdpSettings.reuse get fresh second derivatives; the others keep theirs."""
    problem, _, result = head42
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:], ddp.us[:] = result.xs, result.us
    ddp.linearise(second_order=True)
    before = ddp.J2.copy(), ddp.force_zz.copy()
    far, near, torque = [5, 40, 41, 200], [10, 120], [60]
    ddp.xs[far, 2] += 3e-3
    ddp.xs[near, 3] += 3e-4  # within reuse (1e-3)
    ddp.us[torque, 1] += 2e-3 * problem.u_max[1]
    ddp.linearise(second_order=True)
    full = _Ddp(problem, DdpSettings())
    full.xs[:], full.us[:] = ddp.xs, ddp.us
    full.linearise(second_order=True)
    redone = far + torque
    kept = [k for k in range(problem.N) if k not in redone]
    for got, want, old in ((ddp.J2, full.J2, before[0]), (ddp.force_zz, full.force_zz, before[1])):
        np.testing.assert_array_equal(got[redone], want[redone])
        np.testing.assert_array_equal(got[kept], old[kept])
        assert np.abs(got[redone] - old[redone]).max() > 0.0
    assert not ddp.second_order_fresh and full.second_order_fresh


def test_knot_kernel_commands_the_next_knot_unless_the_rows_fail(robot):
    """_knot_kernel: the next knot's law runs when the foot rows hold, or when told to."""
    problem = Problem.build(robot, np.zeros(robot.nx), (0.0, 0.0), 2)
    step = _Step(problem, 1e-6)
    x = np.zeros(robot.nx)
    for u0, command_next, commanded in (
        (np.zeros(2), False, True),  # standing still: the rows hold
        (np.array([49.0, 0.0]), False, False),  # the ankle tips the foot
        (np.array([49.0, 0.0]), True, True),
    ):
        u_ff = np.array([u0, [3.0, -4.0]])
        run = _Rollout(
            np.array([x, np.zeros(robot.nx), np.zeros(robot.nx)]), u_ff.copy(), np.empty((2, 2)),
            u_ff, np.zeros((2, robot.nu, robot.nx)), np.zeros((3, robot.nx)), problem.u_max,
            np.zeros((2, 2)), step.chain, step.link, u0.copy(),  # knot 0's torque, no push
        )  # fmt: skip
        run.us[1] = np.nan
        worst = step.knot(run, 0, command_next)
        assert (worst > 0.0) == (u0[0] > 0.0)
        np.testing.assert_allclose(run.xs[1], robot.step(x, u0), atol=1e-12)
        if commanded:
            np.testing.assert_array_equal(run.us[1], [3.0, -4.0])
            np.testing.assert_array_equal(run.tau, [3.0, -4.0])
        else:
            assert np.all(np.isnan(run.us[1]))


def test_clamped_controls_have_zero_feedback_rows(head42):
    problem, _, ddp = head42
    at_box = np.abs(np.abs(ddp.us) - problem.u_max) < 1e-12
    if at_box.any():
        assert np.all(ddp.K[at_box] == 0.0)
    # The 42 N push needs the ankle at its limit early on: the foot rows bind.
    c = np.array([problem.path(k, ddp.xs[k], ddp.us[k]).c for k in range(20)])
    assert c.max() > -1e-5


def test_gains_match_finite_difference_of_reoptimised_control(robot):
    """du0/dx0 from re-solving the problem at perturbed x0 agrees with -K0 (eq. 5)."""
    x0 = np.array([0.0, 0.0, 0.3, -0.3])
    base = optimal_trajectory(robot, x0, (0.0, robot.head), 100)
    assert base.feasible, base.message
    problem = Problem.build(robot, x0, (0.0, robot.head), 100)
    c0 = problem.path(0, base.xs[0], base.us[0]).c
    assert np.all(np.abs(base.us[0]) < problem.u_max - 1.0) and c0.max() < -1.0
    eps = 1e-4
    jac = np.empty((robot.nu, robot.nx))
    for j in range(robot.nx):
        du = []
        for sign in (1.0, -1.0):
            x = x0.copy()
            x[j] += sign * eps
            res = optimal_trajectory(robot, x, (0.0, robot.head), 100, warm_start=base)
            assert res.feasible, res.message
            du.append(res.us[0])
        jac[:, j] = (du[0] - du[1]) / (2 * eps)
    err = np.linalg.norm(jac + base.K[0]) / np.linalg.norm(base.K[0])
    assert err < 0.05, (jac, -base.K[0])
    for j in range(robot.nx):
        col = np.linalg.norm(base.K[0][:, j])
        assert np.linalg.norm(jac[:, j] + base.K[0][:, j]) <= 0.05 * col + 1e-6


def test_bad_initial_guess_is_a_value_error(robot):
    problem = Problem.build(robot, np.zeros(robot.nx), (10.0, robot.head), 20)
    with pytest.raises(ValueError, match="us_init"):
        solve_ddp(problem, np.full((20, 2), np.nan))
    with pytest.raises(ValueError, match="us_init"):
        solve_ddp(problem, np.zeros((19, 2)))
    with pytest.raises(ValueError, match="K_init needs xs_init"):
        solve_ddp(problem, np.zeros((20, 2)), K_init=np.zeros((20, 2, 4)))
    with pytest.raises(ValueError, match="max_iter"):
        solve_ddp(problem, max_iter=0)


def test_hopeless_start_is_not_feasible_and_stays_finite(robot):
    """A start spinning at 30 rad/s cannot be saved: reported, never NaN."""
    problem = Problem.build(robot, np.array([0.0, 0.0, 30.0, 30.0]), (0.0, robot.head), 100)
    res = solve_ddp(problem, max_iter=20)
    assert res.status is not Status.FEASIBLE
    assert res.message
    for a in (res.xs, res.us, res.K):
        assert np.all(np.isfinite(a))
    assert np.isfinite(res.cost)
    assert max(res.violation.values()) > 1e-3
