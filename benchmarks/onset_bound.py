"""What a push's onset costs: pushes held when the controller learns the push late.

The library controller with the true state, but told the push only from the
``d``-th step of a constant head push on (a push of zero at the head before),
against the same controller with the default estimator
(:class:`rt_balance.push_imm.PushImm`). From standing with the push from t = 0
(the report's protocol: 5 s holds, seed 0, the scan of
:func:`rt_balance.experiments.largest_held_push`), each row the largest
magnitude up to which every push tried was held, and the first that fell.

Why ``d = 1`` is the estimator's yardstick, and why it is not a strict bound:
:class:`rt_balance.controllers.PushToldLate`. The rows below it show what each
further step of doubt costs.

Run: python benchmarks/onset_bound.py [--model paper] [--library FILE]
[--delays 0 1 2 3] [--seed 0] [--workers 2]
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool

from _timing import machine

import rt_balance as rb
from rt_balance.controllers import BalanceController, PushToldLate
from rt_balance.experiments import largest_held_push, simulate
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.plant import PushProfile
from rt_balance.robot import bundled_urdf

SEARCH: dict[str, tuple[float, float, float]] = {
    "paper": (84.0, -50.0, 4.0),
    "three_link_human": (96.0, -66.0, 2.0),
}
"""Each model's search: the largest forward and backward push tried [N] (1.2
times its bisection limits, as the report) and the scan's step [N] (the report's)."""

HOLD, TOL = 5.0, 0.5
"""The report's hold [s] and the searches' resolution [N]."""

_MODELS: dict[str, tuple[rb.Robot, TrajectoryLibrary]] = {}
"""The robot and library, loaded before the pool (its workers inherit them)."""


def _model(name: str, library: str | None) -> tuple[rb.Robot, TrajectoryLibrary]:
    if name not in _MODELS:
        robot = rb.Robot.paper() if name == "paper" else rb.Robot.from_urdf(bundled_urdf(name))
        if library:
            _MODELS[name] = (robot, TrajectoryLibrary.load(library, robot))
        else:
            _MODELS[name] = (robot, TrajectoryLibrary.default(robot))
    return _MODELS[name]


def search(job: tuple[str, str | None, int | None, int, int]) -> tuple[float, float, int]:
    """One search: ``(held, fell, runs)``; ``delay`` None is the default estimator."""
    name, library, delay, sign, seed = job
    robot, lib = _model(name, library)
    if delay is None:
        ctrl: BalanceController = BalanceController(robot, lib)
    else:
        ctrl = PushToldLate(robot, lib, delay)
    forward, backward, step = SEARCH[name]

    def held(p: float) -> bool:
        push = PushProfile.constant(sign * p, robot.head)
        return simulate(robot, ctrl, push, HOLD, seed=seed).balanced

    return largest_held_push(held, forward if sign > 0 else -backward, TOL, step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=list(SEARCH), default="paper")
    parser.add_argument("--library", metavar="FILE", help="a library file of the model")
    parser.add_argument("--delays", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if min(args.delays) < 0:
        parser.error("--delays must be steps >= 0.")
    _model(args.model, args.library)
    rows: list[int | None] = [None, *dict.fromkeys(args.delays)]
    jobs = [(args.model, args.library, d, sign, args.seed) for d in rows for sign in (1, -1)]
    t0 = time.perf_counter()
    with Pool(args.workers) as pool:
        found = dict(zip(jobs, pool.map(search, jobs, chunksize=1), strict=True))
    print(f"machine: {machine()}; model {args.model}; ", end="")
    print(f"library {args.library or 'default'}; seed {args.seed}; ", end="")
    print(f"{time.perf_counter() - t0:.0f} s with {args.workers} workers")
    print()
    print("| controller | forward: held (falls at) [N] | backward: held (falls at) [N] |")
    print("|---|---|---|")
    for d in rows:
        label = "default estimator" if d is None else f"true state, push told from step {d}"
        cells = []
        for sign in (1, -1):
            value, fell, _ = found[args.model, args.library, d, sign, args.seed]
            cells.append(f"{sign * value:+.1f} ({sign * fell:+.1f})")
        print(f"| {label} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
