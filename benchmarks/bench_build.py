"""Library build timing: the default library from an empty cache (issue 4: <= 60 s, 2 cores).

Run: python benchmarks/bench_build.py [--workers N]

Builds ``BuildSettings()`` into a fresh temporary checkpoint folder with a local
process pool, as ``rt-balance library build`` does, and prints the wall time,
the CPU time of this process and its workers, the load average before and after
(the machine is shared: wall time alone misleads), and the library's size and
chains (trajectories, optimisations, where each chain found no feasible optimum).
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import machine

import rt_balance as rb
from rt_balance.library.build import BuildSettings, build_library
from rt_balance.library.store import KINDS


def main(workers: int) -> None:
    load_start = os.getloadavg()[0]
    robot = rb.Robot.paper()
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        library = build_library(robot, BuildSettings(), workers=workers, work_dir=Path(folder))
        wall = time.perf_counter() - t0
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum(u.ru_utime + u.ru_stime for u in usage)
    load_end = os.getloadavg()[0]
    a = library.arrays
    counts = ", ".join(f"{int((a['kind'] == k).sum())} {name}" for k, name in enumerate(KINDS))
    print(f"machine: {machine()}")
    print()
    print("| what | value | goal |")
    print("|---|---|---|")
    print(f"| default library build, {workers} workers, wall [s] | {wall:.1f} | <= 60 |")
    print(f"|   CPU, this process and its workers [s] | {cpu:.1f} |  |")
    print(f"| trajectories | {library.size} ({counts}) |  |")
    head = (a["kind"] == 0) & np.isclose(a["push"][:, 1], robot.head)
    if head.any():
        lo, hi = a["region"][head, 0].min(), a["region"][head, 1].max()
        print(f"| head row: regions cover [N] | {lo:+.2f} .. {hi:+.2f} |  |")
    print(f"\nload average (1 min): {load_start:.2f} at the start, {load_end:.2f} at the end\n")
    for chain in library.settings["chains"]:
        print(
            f"{chain['name']}: {chain['trajectories']} trajectories, {chain['solves']} "
            f"optimisations, infeasible at {chain['infeasible_at']}"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="local worker processes")
    main(parser.parse_args().workers)
