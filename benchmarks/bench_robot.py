"""Robot model timings: a discrete step, with its Jacobians, the RK4 prediction, the ankle force.

Run: python benchmarks/bench_robot.py
"""

import numpy as np
from _timing import measure, table

import rt_balance as rb


def main(runs: int = 20000) -> None:
    robot = rb.Robot.paper()
    x = np.array([0.05, 0.2, 0.3, -0.5])
    u = np.array([5.0, -20.0])
    p, r = 42.0, robot.head
    rows = [
        ("step", measure(lambda: robot.step(x, u, p, r), runs)),
        ("step + all Jacobians", measure(lambda: robot.step_derivatives(x, u, p, r), runs)),
        (
            "RK4 prediction + Jacobians",
            measure(lambda: robot.predict_derivatives(x, u, p, r), runs),
        ),
        ("ankle force", measure(lambda: robot.ankle_force(x, u, p, r), runs)),
        (
            "ankle force + Jacobians",
            measure(lambda: robot.ankle_force_derivatives(x, u, p, r), runs),
        ),
    ]
    print(table(rows, "us", {"step + all Jacobians": "<= 20 us median"}))


if __name__ == "__main__":
    main()
