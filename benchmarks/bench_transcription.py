"""SQP initializer timings: the cold 42 N head-push solve with 300 knots, per iteration.

Run: python benchmarks/bench_transcription.py [runs]

Each run builds the problem once and solves it from the naive guess (standing
still). The per-iteration rows split one SQP iteration into its parts: one
linearisation (dynamics and foot Jacobians at every knot, one batched robot call)
and one QP by the banded interior point, measured at the converged point; the
first QP of a solve, from standing still, is timed on its own.
"""

import sys

import numpy as np
from _timing import measure, table

import rt_balance as rb
from rt_balance.trajopt.problem import Problem
from rt_balance.trajopt.transcription import _Transcription, solve_sqp


def main(runs: int = 5) -> None:
    robot = rb.Robot.paper()
    problem = Problem.build(robot, np.zeros(robot.nx), (42.0, robot.head), 300)
    results = []

    def cold() -> None:
        results.append(solve_sqp(problem))

    solve = measure(cold, runs, warmup=1)
    res = results[-1]
    per_iteration = np.array([r.solve_time / r.iterations for r in results[1:]])

    tr = _Transcription(problem)
    naive = tr.pack(np.tile(problem.x0, (problem.N + 1, 1)), np.zeros((problem.N, robot.nu)))
    lin0 = tr.linearise(naive)

    def first_qp() -> None:
        fresh = _Transcription(problem)
        fresh.solve_qp(naive, lin0)

    z = tr.pack(res.xs, res.us)
    lin = tr.linearise(z)
    tr.solve_qp(z, lin)
    rows = [
        ("cold SQP solve, 42 N head push, N = 300", solve),
        ("SQP solve time / iterations", per_iteration),
        ("linearisation (N knots)", measure(lambda: tr.linearise(z), runs, warmup=1)),
        ("QP at the solution", measure(lambda: tr.solve_qp(z, lin), runs, warmup=1)),
        ("first QP from standing still", measure(first_qp, max(2, runs // 2), warmup=0)),
    ]
    print(table(rows, "ms", {"cold SQP solve, 42 N head push, N = 300": "well under 500 ms"}))
    print(
        f"\nSQP: {res.status}, {res.iterations} iterations, cost {res.cost:.6g}, "
        f"largest violation {max(res.violation.values()):.1e}."
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
