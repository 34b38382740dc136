"""Trajectory-optimisation timings: cold and warm solves, and DDP iterations beside crocoddyl.

Run: python benchmarks/bench_trajopt.py [--runs N]

Rows:
* cold solve (SQP + DDP) of the paper's 42 N constant head push, 300 knots;
* DDP warm-started from the 39.5 N solution (eq. 4 rollout, then DDP);
* both again in CPU time, which other processes on the machine inflate less;
* one DDP iteration of ours on the 42 N problem at its solution, in its two
  flavours (Gauss-Newton, and exact with the second derivatives of the dynamics),
  and its parts (linearisation, backward pass, one forward pass);
* one iteration of crocoddyl's SolverBoxFDDP on the same problem, measured in the
  same run: the URDF's two-link model, Euler at T = 0.01 s, the cost of eq. (1)
  (residual weights 2, since crocoddyl halves the squared residual), the torque
  box, the joint and velocity limits as a quadratic-barrier penalty. Its free
  forward dynamics has no external force, so two versions: (a) native C++
  models without the push (same sizes, cost and limits; the yardstick for the
  solver's own speed), (b) a Python differential model that calls our Robot for
  the pushed dynamics (exactly our problem; crocoddyl then pays our model's cost).
  Crocoddyl is a benchmark-only yardstick (the ``bench`` extra).
"""

from __future__ import annotations

import argparse
import os
import time

import crocoddyl
import numpy as np
from _timing import measure, table

import rt_balance as rb
from rt_balance.trajopt.ddp import DdpSettings, _Ddp
from rt_balance.trajopt.optimal import optimal_trajectory
from rt_balance.trajopt.problem import Problem

HEAD_PUSH = 42.0
NEAR_PUSH = 39.5
HORIZON = 300


class PushedDynamics(crocoddyl.DifferentialActionModelAbstract):
    """Our pushed two-link dynamics as a crocoddyl differential model (eq. 1 cost)."""

    def __init__(self, state, robot: rb.Robot, problem: Problem, weight_limits: float):
        super().__init__(state, robot.nu, robot.nx + robot.nu)
        self.robot, (self.p, self.r) = robot, problem.push[0]
        self.x_d, self.wx, self.wu = problem.x_d[-1], 2.0, 2.0
        self.lower, self.upper, self.wl = problem.x_lower, problem.x_upper, weight_limits
        self.T = robot.T
        self.nq = robot.nq

    def calc(self, data, x, u=None):
        u = np.zeros(self.robot.nu) if u is None else u
        data.xout[:] = self.robot.acceleration(x, u, self.p, self.r)
        dx = x - self.x_d
        over = np.maximum(x - self.upper, 0.0) + np.minimum(x - self.lower, 0.0)
        data.cost = 0.5 * (self.wx * dx @ dx + self.wu * u @ u + self.wl * over @ over)

    def calcDiff(self, data, x, u=None):
        u = np.zeros(self.robot.nu) if u is None else u
        d = self.robot.step_derivatives(x, u, self.p, self.r)
        nq = self.nq
        # v+ = v + T a: the acceleration Jacobians from the discrete step's velocity rows.
        fx = d.fx[nq:].copy()
        fx[:, nq:] -= np.eye(nq)
        data.Fx[:, :] = fx / self.T
        data.Fu[:, :] = d.fu[nq:] / self.T
        over = np.maximum(x - self.upper, 0.0) + np.minimum(x - self.lower, 0.0)
        data.Lx[:] = self.wx * (x - self.x_d) + self.wl * over
        data.Lu[:] = self.wu * u
        data.Lxx[:, :] = np.diag(self.wx + self.wl * (over != 0.0))
        data.Luu[:, :] = self.wu * np.eye(len(u))


def crocoddyl_problem(robot: rb.Robot, problem: Problem, pushed: bool) -> crocoddyl.ShootingProblem:
    """The 42 N problem in crocoddyl (see the module docstring)."""
    state = crocoddyl.StateMultibody(robot.model)
    nu = robot.nu
    x_d = problem.x_d[-1]
    weight_limits = 1e5
    P_diag = np.diag(problem.P)

    def limits_cost(costs):
        bounds = crocoddyl.ActivationBounds(problem.x_lower, problem.x_upper)
        residual = crocoddyl.ResidualModelState(state, np.zeros(robot.nx), nu)
        barrier = crocoddyl.ActivationModelQuadraticBarrier(bounds)
        costs.addCost(
            "limits", crocoddyl.CostModelResidual(state, barrier, residual), weight_limits
        )

    def model(terminal: bool):
        if pushed and not terminal:
            dam = PushedDynamics(state, robot, problem, weight_limits)
        else:
            actuation = crocoddyl.ActuationModelFull(state)
            costs = crocoddyl.CostModelSum(state, nu)
            if terminal:
                activation = crocoddyl.ActivationModelWeightedQuad(2.0 * P_diag)
                residual = crocoddyl.ResidualModelState(state, x_d, nu)
                costs.addCost(
                    "value", crocoddyl.CostModelResidual(state, activation, residual), 1.0
                )
            else:
                x_res = crocoddyl.ResidualModelState(state, x_d, nu)
                u_res = crocoddyl.ResidualModelControl(state, nu)
                costs.addCost("x", crocoddyl.CostModelResidual(state, x_res), 2.0)
                costs.addCost("u", crocoddyl.CostModelResidual(state, u_res), 2.0)
            limits_cost(costs)
            dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation, costs)
            dam.armature = np.full(robot.nv, 1e-12)  # api-notes: gravity workaround
        iam = crocoddyl.IntegratedActionModelEuler(dam, 0.0 if terminal else robot.T)
        if not terminal:
            iam.u_lb = -problem.u_max
            iam.u_ub = problem.u_max
        return iam

    running = [model(False) for _ in range(problem.N)]
    shooting = crocoddyl.ShootingProblem(problem.x0.copy(), running, model(True))
    shooting.nthreads = 1  # api-notes: the default of 2 is ~7x slower here
    return shooting


def crocoddyl_iteration(shooting, xs, us, iterations: int) -> tuple[float, int]:
    """Seconds per SolverBoxFDDP iteration from the given start, and iterations run."""
    solver = crocoddyl.SolverBoxFDDP(shooting)
    solver.th_stop = 1e-30  # run every iteration asked for
    t0 = time.perf_counter()
    solver.solve(list(xs), list(us), iterations, False)
    elapsed = time.perf_counter() - t0
    return elapsed / max(solver.iter, 1), solver.iter


def main(runs: int) -> None:
    load_start = os.getloadavg()[0]
    robot = rb.Robot.paper()
    x0 = np.zeros(robot.nx)
    push = (HEAD_PUSH, robot.head)
    problem = Problem.build(robot, x0, push, HORIZON)
    near = optimal_trajectory(robot, x0, (NEAR_PUSH, robot.head), HORIZON)
    cold, cold_cpu = [], []
    result = None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        result = optimal_trajectory(robot, x0, push, HORIZON)
        cold.append(time.perf_counter() - t0)
        cold_cpu.append(time.process_time() - c0)
    assert result is not None and result.feasible, result and result.message
    warm, warm_cpu = [], []
    warm_iterations = []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        w = optimal_trajectory(robot, x0, push, HORIZON, warm_start=near)
        warm.append(time.perf_counter() - t0)
        warm_cpu.append(time.process_time() - c0)
        warm_iterations.append(w.iterations)
    # One of our iterations at the solution, by parts.
    ddp = _Ddp(problem, DdpSettings())
    ddp.xs[:], ddp.us[:] = result.xs, result.us
    ddp.force[:] = [robot.ankle_force(result.xs[k], result.us[k], *push) for k in range(HORIZON)]
    ddp.lam_foot[:] = 0.0
    ddp.reg = 1e-2  # the exact expansion needs some at the solution (multipliers unknown here)

    def gn_iteration():
        ddp.linearise()
        ddp.backward(*ddp.cost_terms())
        ddp.rollout(1.0)

    def exact_iteration():
        ddp.second_at = None  # every knot's second derivatives, as in a first exact iteration
        ddp.linearise(second_order=True)
        ddp.backward(*ddp.cost_terms())
        ddp.rollout(1.0)

    reps = max(runs, 5)
    rows = [
        ("cold solve: SQP + DDP, 42 N head push, 300 knots", np.array(cold)),
        ("DDP warm-started from the 39.5 N solution", np.array(warm)),
        ("  the cold solve in CPU time (the load inflates wall time)", np.array(cold_cpu)),
        ("  the warm start in CPU time", np.array(warm_cpu)),
        ("DDP iteration, Gauss-Newton", measure(gn_iteration, reps, warmup=2)),
        ("DDP iteration, exact (second-order dynamics)", measure(exact_iteration, reps, 2)),
        ("  linearisation (dynamics + foot rows, one robot call)", measure(ddp.linearise, reps, 2)),
        ("  backward pass", measure(lambda: ddp.backward(*ddp.cost_terms()), reps, 2)),
        ("  forward pass (one line-search trial)", measure(lambda: ddp.rollout(1.0), reps, 2)),
    ]
    # Crocoddyl, same run, started from our optimum (its iterations then cost what
    # they cost near a solution, as ours are measured there).
    start = result
    for pushed, name in ((False, "(a) native, no push"), (True, "(b) our pushed dynamics")):
        shooting = crocoddyl_problem(robot, problem, pushed)
        per_iter = []
        for _ in range(reps):
            seconds, _ = crocoddyl_iteration(shooting, start.xs, start.us, 10)
            per_iter.append(seconds)
        rows.append((f"crocoddyl SolverBoxFDDP iteration, {name}", np.array(per_iter)))
    goals = {
        rows[0][0]: "<= 500 ms",
        rows[1][0]: "<= 50 ms",
        "DDP iteration, Gauss-Newton": "<= 3x crocoddyl",
    }
    print(table(rows, "ms", goals))
    load_end = os.getloadavg()[0]
    print(f"\nload average (1 min): {load_start:.2f} at the start, {load_end:.2f} at the end")
    print()
    print(
        f"iterations: cold DDP {result.iterations} (SQP and DDP together), "
        f"warm DDP {int(np.median(warm_iterations))}; cost {result.cost:.6f}"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="runs per row (median of these)")
    main(parser.parse_args().runs)
