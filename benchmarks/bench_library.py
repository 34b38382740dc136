"""Library figures: load time of the default library, lookup speed (the paper's nearest
trajectory and the blend of the two around the push), and (--build) its build.

Run: python benchmarks/bench_library.py            # load + lookup on the default library
     python benchmarks/bench_library.py --build    # also build it from an empty cache
"""

import argparse
import logging
import os
import tempfile
import time
from collections.abc import Callable

import numpy as np
from _timing import table

import rt_balance as rb
from rt_balance.library.build import BuildSettings, build_library
from rt_balance.library.store import TrajectoryLibrary


def interleaved(
    funs: dict[str, Callable[[], None]], runs: int, warmup: int = 20
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Wall and thread-CPU times [s] of ``runs`` calls of each fun, called in turn.

    Taking the funs in turn lets each see the same load on a shared machine; the
    CPU time leaves out the time slices other processes take.
    """
    for _ in range(warmup):
        for fun in funs.values():
            fun()
    times = {name: (np.empty(runs), np.empty(runs)) for name in funs}
    for i in range(runs):
        for name, fun in funs.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            fun()
            times[name][0][i] = time.perf_counter() - t0
            times[name][1][i] = time.thread_time() - c0
    return times


def main(runs: int = 20000, build: bool = False) -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("rt_balance.trajopt").setLevel(logging.WARNING)
    robot = rb.Robot.paper()
    rows = []
    if build:
        with tempfile.TemporaryDirectory() as work:
            t0 = time.perf_counter()
            build_library(robot, BuildSettings(), workers=os.cpu_count() or 1, work_dir=work)
            rows.append(
                (
                    "default library build, empty cache",
                    f"{time.perf_counter() - t0:.0f} s",
                    "<= 60 s",
                )
            )
    with tempfile.TemporaryDirectory() as cache:
        os.environ["RT_BALANCE_CACHE"] = cache
        t0 = time.perf_counter()
        library = TrajectoryLibrary.default(robot)
        rows.append(("default library load", f"{(time.perf_counter() - t0) * 1e3:.0f} ms", "< 1 s"))
    constant = int((library.arrays["kind"] == 0).sum())
    rows.append(("trajectories (constant pushes)", f"{library.size} ({constant})", "paper: 30"))
    rng = np.random.default_rng(0)
    states = rng.normal(size=(runs, robot.nx)) * [0.05, 0.2, 0.3, 0.6]
    pushes = rng.uniform(-60, 60, size=runs)
    zero = rng.uniform(-4, 4, size=runs)
    counter = iter(range(10**9))

    def calls(p: np.ndarray, blend: bool) -> Callable[[], None]:
        """One lookup per call, at the next random state and push of ``p`` [N] at the head."""

        def call() -> None:
            k = next(counter) % runs
            library.lookup(states[k], p[k], 0.653, blend=blend)

        return call

    print("| what | figure | goal |")
    print("|---|---|---|")
    for name, figure, goal in rows:
        print(f"| {name} | {figure} | {goal} |")
    print()
    funs = {
        "lookup + closest state, pushed cells": calls(pushes, False),
        "lookup + closest state, zero-push cell": calls(zero, False),
        "blended lookup + closest state, pushed cells": calls(pushes, True),
        "blended lookup + closest state, zero-push cell": calls(zero, True),
    }
    times = interleaved(funs, runs)
    timings = [(name, wall) for name, (wall, _) in times.items()]
    timings += [(f"{name}, CPU time", cpu) for name, (_, cpu) in times.items()]
    goals = {name: "<= 20 us" for name in funs}
    print(f"load average {os.getloadavg()[0]:.2f}")
    print(table(timings, "us", goals))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--build", action="store_true", help="also build from an empty cache")
    main(build=parser.parse_args().build)
