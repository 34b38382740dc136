"""Closed-loop held runs: how many seeds each push of a set holds, as a table.

The README's counts ("134 of 160 runs held", the edge pushes, the three-link
human's set) come from these sets: the library controller with the default
estimator (:class:`rt_balance.push_imm.PushImm`) and the robot's default
library on the simulated robot (1 kHz, the paper's sensor noise), one run per
seed from standing with the push from t = 0, held when the robot is still
standing at the end.

* ``standard`` (the paper's robot, 4 s runs, the sequence 6.5 s): 42, 55, 60
  and -30 N at the head, the 50 N pulse of 0.5 s at the head, the 15/45/25 N
  sequence at the head, 45 and -35 N at 0.353 m (Fig. 17's height).
* ``edge`` (the paper's robot, 4 s runs): -34, -36 and 62 N at the head;
  49.7, -43.7 and 62 N at 0.353 m.
* ``three_link`` (the three-link human, 3 s runs): 5, 10, 20, 30, -10 and
  -20 N at the head, 20 N at 0.4 m.
* ``head`` (the paper's robot, 5 s runs): constant head pushes of 40, 42, 45,
  48, 50, 52, 55, 58, 60 and 62 N, and of -20, -25, -30, -32 and -34 N.
* ``late`` (the paper's robot, 4 s runs after 0.5 s of standing): constant
  head pushes of 55, 60, 62, 64 and 66 N and of -30, -34, -36 and -38 N that
  start at 0.5 s, the estimator settled (the README's Status: at t = 0 its
  first update reads the push as lean).

Run: python benchmarks/held_runs.py [--sets standard edge] [--seeds 0 20] [--workers 2]
[--switch-band 0] (the library controller's ``switch_band`` [N]) [--update-first]
(the estimator's ``PushImmSettings(predict_first=False)``) [--fx-allowance N]
(its ``fx_model_std``) [--library FILE] (a
library file of the sets' robot instead of its default; the sets must share
one robot) [--relinearise 1] [--end-sigmas 2] (the torque QP's options; 0 and
0 linearise its end rows once); the README's three-link count is ``--sets
three_link --seeds 0 12``, the ``head`` set's ``--sets head --seeds 0 10``,
the ``late`` set's ``--sets late --seeds 0 10``. A default library not in the
cache is built first, in this process.
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool

from _timing import machine

import rt_balance as rb
from rt_balance.controllers import BalanceController
from rt_balance.experiments import simulate
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.plant import PushProfile
from rt_balance.push_imm import PushImm, PushImmSettings
from rt_balance.robot import bundled_urdf
from rt_balance.torque_qp import TorqueQP

HEAD = "head"
"""Stands for the pushed link's end in a case's location."""

SETS: dict[str, tuple[str, float, list[tuple[str, float, float | str]]]] = {
    "standard": (
        "paper",
        4.0,
        [
            ("constant", 42.0, HEAD),
            ("constant", 55.0, HEAD),
            ("constant", 60.0, HEAD),
            ("constant", -30.0, HEAD),
            ("pulse", 50.0, HEAD),
            ("sequence", 0.0, HEAD),
            ("constant", 45.0, 0.353),
            ("constant", -35.0, 0.353),
        ],
    ),
    "edge": (
        "paper",
        4.0,
        [
            ("constant", -34.0, HEAD),
            ("constant", -36.0, HEAD),
            ("constant", 62.0, HEAD),
            ("constant", 49.7, 0.353),
            ("constant", -43.7, 0.353),
            ("constant", 62.0, 0.353),
        ],
    ),
    "three_link": (
        "three_link_human",
        3.0,
        [
            ("constant", 5.0, HEAD),
            ("constant", 10.0, HEAD),
            ("constant", 20.0, HEAD),
            ("constant", 30.0, HEAD),
            ("constant", -10.0, HEAD),
            ("constant", -20.0, HEAD),
            ("constant", 20.0, 0.4),
        ],
    ),
    "head": (
        "paper",
        5.0,
        [
            ("constant", float(p), HEAD)
            for p in (40, 42, 45, 48, 50, 52, 55, 58, 60, 62, -20, -25, -30, -32, -34)
        ],
    ),
    "late": (
        "paper",
        4.0,
        [("late", float(p), HEAD) for p in (55, 60, 62, 64, 66, -30, -34, -36, -38)],
    ),
}
"""Each set: the model, the runs' length [s] and its cases (kind, push [N], location [m]).

A ``late`` case's run is the set's length after its push starts at :data:`LATE_START`.
"""

LATE_START = 0.5
"""When [s] a ``late`` case's push starts."""

_MODELS: dict[str, tuple[rb.Robot, TrajectoryLibrary]] = {}
"""Each worker's robots and libraries, loaded once (before the pool: its workers inherit them)."""


def _model(name: str, library: str | None = None) -> tuple[rb.Robot, TrajectoryLibrary]:
    if name not in _MODELS:
        robot = rb.Robot.paper() if name == "paper" else rb.Robot.from_urdf(bundled_urdf(name))
        if library is not None:
            _MODELS[name] = (robot, TrajectoryLibrary.load(library, robot))
        else:
            _MODELS[name] = (robot, TrajectoryLibrary.default(robot))
    return _MODELS[name]


def _profile(robot: rb.Robot, kind: str, p: float, where: float | str) -> PushProfile:
    r = robot.head if where == HEAD else float(where)
    if kind == "pulse":
        return PushProfile.pulse(p, r, 0.5)
    if kind == "sequence":
        return PushProfile.sequence((15.0, 45.0, 25.0), r)
    if kind == "late":
        return PushProfile.constant(p, r, start=LATE_START)
    return PushProfile.constant(p, r)


def held(
    job: tuple[
        str, tuple[str, float, float | str], int, float, bool, float | None, str | None, dict
    ],
) -> bool:
    """Whether one run of a set's case on one seed stands to the end."""
    name, (kind, p, where), seed, band, update_first, fx, library_file, qp_options = job
    model, duration, _ = SETS[name]
    robot, library = _model(model, library_file)
    if kind == "sequence":
        duration = 6.5
    elif kind == "late":
        duration += LATE_START
    push = _profile(robot, kind, p, where)
    estimator = PushImm(robot, PushImmSettings(predict_first=not update_first, fx_model_std=fx))
    qp = TorqueQP(robot, **qp_options)
    controller = BalanceController(robot, library, switch_band=band, estimator=estimator, qp=qp)
    trace = simulate(robot, controller, push, duration, seed=seed)
    return trace.balanced


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", choices=list(SETS), default=["standard", "edge"])
    parser.add_argument("--seeds", nargs=2, type=int, default=(0, 20), metavar=("FIRST", "END"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--switch-band", type=float, default=0.0, metavar="N")
    parser.add_argument("--update-first", action="store_true")
    parser.add_argument("--fx-allowance", type=float, default=None, metavar="N")
    parser.add_argument("--library", metavar="FILE", help="a library file of the sets' robot")
    parser.add_argument("--relinearise", type=int, choices=(0, 1), default=1)
    parser.add_argument("--end-sigmas", type=float, default=2.0, metavar="K")
    args = parser.parse_args()
    if not args.end_sigmas >= 0.0:
        parser.error("--end-sigmas must be a non-negative number.")
    qp_options = {"relinearise": bool(args.relinearise), "end_sigmas": args.end_sigmas}
    if not args.switch_band >= 0.0:
        parser.error("--switch-band must be a non-negative push [N].")
    if args.fx_allowance is not None and not args.fx_allowance >= 0.0:
        parser.error("--fx-allowance must be a non-negative force [N].")
    names = list(dict.fromkeys(args.sets))
    if args.library and len({SETS[name][0] for name in names}) > 1:
        parser.error("--library needs sets of one robot.")
    for name in names:  # loaded (or built) here: the pool's workers inherit them
        _model(SETS[name][0], args.library)
    seeds, band = range(*args.seeds), args.switch_band
    sets = [(name, case) for name in names for case in SETS[name][2]]
    jobs = [
        (name, case, seed, band, args.update_first, args.fx_allowance, args.library, qp_options)
        for name, case in sets
        for seed in seeds
    ]
    t0 = time.perf_counter()
    with Pool(args.workers) as pool:
        results = pool.map(held, jobs, chunksize=1)
    print(f"machine: {machine()}; seeds {seeds.start}-{seeds.stop - 1}; ", end="")
    print(f"switch_band {band:g} N; predict_first {not args.update_first}; ", end="")
    if args.fx_allowance is not None:
        print(f"f_x allowance {args.fx_allowance:g} N; ", end="")
    print(f"library {args.library or 'default'}; ", end="")
    print(f"QP relinearise {bool(args.relinearise)}, end_sigmas {args.end_sigmas:g}; ", end="")
    print(f"{time.perf_counter() - t0:.0f} s with {args.workers} workers")
    print()
    runs: dict[tuple[str, tuple[str, float, float | str]], list[bool]] = {}
    for (name, case, *_), ok in zip(jobs, results, strict=True):
        runs.setdefault((name, case), []).append(ok)
    print("| set | push | held | by seed |")
    print("|---|---|---|---|")
    for name in names:
        robot = _model(SETS[name][0])[0]
        for case in SETS[name][2]:
            oks = runs[name, case]
            marks = "".join("1" if ok else "0" for ok in oks)
            label = _profile(robot, *case).name
            print(f"| {name} | {label} | {sum(oks)} of {len(oks)} | `{marks}` |")
        total = sum(sum(oks) for (n, _), oks in runs.items() if n == name)
        print(f"| {name} | all | {total} of {len(SETS[name][2]) * len(seeds)} | |")


if __name__ == "__main__":
    main()
