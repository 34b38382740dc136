"""Robot model timings: a discrete step, with its Jacobians, the RK4 prediction, the ankle force.

And the simulated robot's control step (:class:`rt_balance.plant.SimulatedRobot`):
ten RK4 substeps at 1 kHz with their fall checks, then the measurement, under
the paper's 42 N head push held by an LQR on the true state (its
matrix-vector product, about 2 us, is in the row).

Run: python benchmarks/bench_robot.py
"""

import numpy as np
from _timing import measure, table

import rt_balance as rb
from rt_balance.cost import Cost, lqr
from rt_balance.plant import PushProfile, SimulatedRobot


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
    law = lqr(robot, robot.equilibrium(p, r), Cost.paper(robot))
    sim = SimulatedRobot(robot, PushProfile.constant(p, r), x0=law.eq.x)
    rows.append(
        (
            "simulated robot: one control step (10 substeps)",
            measure(lambda: sim.apply(law.eq.u - law.K @ (sim.x - law.eq.x)), runs),
        )
    )
    assert sim.fallen is None
    print(table(rows, "us", {"step + all Jacobians": "<= 20 us median"}))


if __name__ == "__main__":
    main()
