"""The largest constant head push recoverable with the foot rows at the knots only and held.

For the paper's robot and the three-link human, forward and backward, from
standing with the push from t = 0 (300 knots): the bisection limit of
:func:`rt_balance.trajopt.limits.max_recoverable_push` (the foot flat at each
knot, the report's), and with ``held_rows=True`` (flat at the end of each held
10 ms step too, what the simulated robot's fall test asks): a lower bound, each
of its verdicts a trajectory the SQP found. Printed as a table with each
search's wall time.

Run: python benchmarks/held_limits.py [--models paper three_link_human] [--workers 2]
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool

from _timing import machine

import rt_balance as rb
from rt_balance.robot import bundled_urdf
from rt_balance.trajopt.limits import max_recoverable_push

TOLERANCE = {"paper": 0.5, "three_link_human": 2.0}
"""Each model's bracket width [N], the report's."""


def limit(job: tuple[str, int, bool]) -> tuple[float, float]:
    """One search: ``(limit [N], wall time [s])``."""
    name, sign, held = job
    robot = rb.Robot.paper() if name == "paper" else rb.Robot.from_urdf(bundled_urdf(name))
    t0 = time.perf_counter()
    value = max_recoverable_push(
        robot, robot.head, direction=sign, tol=TOLERANCE[name], held_rows=held
    )
    return value, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=list(TOLERANCE), default=list(TOLERANCE))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cases = [(name, sign) for name in args.models for sign in (1, -1)]
    jobs = [(name, sign, held) for name, sign in cases for held in (False, True)]
    t0 = time.perf_counter()
    with Pool(args.workers) as pool:
        results = dict(zip(jobs, pool.map(limit, jobs, chunksize=1), strict=True))
    print(f"machine: {machine()}; {time.perf_counter() - t0:.0f} s with {args.workers} workers")
    print()
    print("| model | direction | knot rows [N] | held rows too, lower bound [N] | seconds |")
    print("|---|---|---|---|---|")
    for name, sign in cases:
        (knot, t_knot), (held, t_held) = results[name, sign, False], results[name, sign, True]
        side = "forward" if sign > 0 else "backward"
        print(f"| {name} | {side} | {knot:+.2f} | {held:+.2f} | {t_knot:.0f} / {t_held:.0f} |")


if __name__ == "__main__":
    main()
