"""Estimator timings: one control step (predict + update, eqs. 13-20) and its parts.

The paper's EKF and the controllers' default, the IMM of EKFs over push
locations (:class:`rt_balance.push_imm.PushImm`: four modes, the prediction
the model's ``"auto"`` integrator picks, the Taylor step on the paper's robot;
and with the two that call the dynamics again, ``taylor_mid`` and RK4), each
with the robot's allocation-free paths it calls (the public
``step_derivatives`` and the others are benchmarks/bench_robot.py's).

Measurements come from a closed-loop run (the true robot under an LQR on the true
state, the paper's sensor noise) of the paper's 42 N push at the head, released
for 0.5 s every 4 s, replayed through the filter step by step: the figures
include the gating and re-initialisations of the push changes.

Run: python benchmarks/bench_estimator.py
"""

import numpy as np
from _timing import measure, table

import rt_balance as rb
from rt_balance.cost import Cost, lqr
from rt_balance.estimator import Ekf, paper_noise
from rt_balance.push_imm import PushImm, PushImmSettings
from rt_balance.robot import _bank_terms_kernel

RK4 = PushImmSettings(integrator="rk4")
MID = PushImmSettings(integrator="taylor_mid")


def recorded_run(robot: rb.Robot, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(steps, nu) torques u(k-1) and (steps, nz) measurements z(k) of a pushed robot."""
    rng = np.random.default_rng(seed)
    sigma = np.sqrt(np.diag(paper_noise(robot)[1]))
    law = lqr(robot, robot.equilibrium(42.0, robot.head), Cost.paper(robot))
    x, u = np.zeros(robot.nx), np.zeros(robot.nu)
    us, zs = [], []
    for k in range(steps):
        p, r = (42.0, robot.head) if k % 400 >= 50 else (0.0, 0.0)
        z = np.concatenate((x[: robot.nq], robot.ankle_force(x, u, p, r)))
        us.append(u)
        zs.append(z + sigma * rng.standard_normal(z.size))
        u = law.eq.u - law.K @ (x - law.eq.x) if p else -law.K @ x
        x = robot.step(x, u, p, r)
    return np.array(us), np.array(zs)


def main(runs: int = 20000) -> None:
    robot = rb.Robot.paper()
    us, zs = recorded_run(robot, runs + 100)

    def replay(faulty: bool, make=Ekf):
        ekf = make(robot)
        pairs = iter(zip(us, zs, strict=True))

        def step() -> None:
            u, z = next(pairs)
            if faulty:
                z = z.copy()
                z[1] = np.nan
            ekf.step(u, z)

        return step

    x = np.array([0.05, 0.3, 0.1, -0.2])
    u = np.array([5.0, -20.0])
    nx, width = robot.nx, robot.nx + robot.nu + 2
    modes = 4
    xs = np.tile(x, (modes, 1))
    ps, rs = np.full(modes, 42.0), np.linspace(0.0, robot.head, modes)
    xs_next, steps_jac = np.empty((modes, nx)), np.empty((modes, nx, width))

    def bank_at(n: int):
        """The robot's bank of n points (the EKF's has one, the IMM's a mode each) at xs."""
        bank = robot._bank(n)
        bank.u[:] = u
        split = (robot._chain, robot.push_link, robot._r_limit, bank.q, bank.v, bank.tau, bank.w)
        _bank_terms_kernel(xs[:n], bank.u, ps[:n], rs[:n], *split)
        bank.derivatives()
        return bank

    pinocchio = "  of which ABA's derivatives on the bank of {} (one Pinocchio call, twice a step)"
    rows = [
        ("EKF step (predict + update)", measure(replay(False), runs)),
        ("EKF step, one component dropped", measure(replay(True), runs // 4)),
        (pinocchio.format(1), measure(bank_at(1).derivatives, runs // 4)),
        (
            f"IMM step (4 modes, predict + update; {PushImm(robot).integrator}, the model's)",
            measure(replay(False, PushImm), runs // 4),
        ),
        (
            "IMM step with the Taylor step to the snap (taylor_mid)",
            measure(replay(False, lambda r: PushImm(r, MID)), runs // 4),
        ),
        (
            "IMM step with RK4 prediction",
            measure(replay(False, lambda r: PushImm(r, RK4)), runs // 4),
        ),
    ]
    bank = bank_at(modes)  # after the IMM's replays, which leave their own points in it
    rows.append((pinocchio.format(modes), measure(bank.derivatives, runs // 4)))
    for integrator in ("taylor", "taylor_mid", "rk4"):
        rows.append(
            (
                f"  of which robot._bank_predict from them ({integrator})",
                measure(
                    lambda i=integrator: robot._bank_predict(
                        bank, xs, u, ps, rs, i, xs_next, steps_jac
                    ),
                    runs // 4,
                ),
            )
        )
    goal = "<= 50 us median"
    imm_row = rows[3][0]
    print(table(rows, "us", {"EKF step (predict + update)": goal, imm_row: goal}))


if __name__ == "__main__":
    main()
