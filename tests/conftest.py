"""Shared fixtures: the yardstick the timing guards measure in.

A timing guard in seconds fails on a machine slower than the one it was set on
(the CI machines here ran the same code 2-6 times slower than the development
machine, and their speed varies from run to run), and passes regressions on a
faster one. So the guards measure in units of a reference workload timed in the
same process, just before and just after the guarded loop: one
:meth:`Robot.step_derivatives` of the paper's robot, which is the same mix of
Pinocchio, NumPy and Python as the guarded code (about 35-50 us on a quiet
2-core x86_64 of the CI kind). The figures themselves, in seconds, are the
benchmarks' (``benchmarks/``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest

import rt_balance as rb


@pytest.fixture(scope="session")
def reference_time() -> Callable[[], float]:
    """A function returning the median wall time [s] of the reference workload, now.

    200 calls of ``Robot.step_derivatives`` after 50 warm-up calls.
    """
    robot = rb.Robot.paper()
    x = np.array([0.02, -0.05, 0.1, -0.2])
    u = np.array([5.0, -3.0])

    def measure() -> float:
        times = np.empty(200)
        for _ in range(50):
            robot.step_derivatives(x, u, 20.0, 0.4)
        for i in range(times.size):
            t0 = time.perf_counter()
            robot.step_derivatives(x, u, 20.0, 0.4)
            times[i] = time.perf_counter() - t0
        return float(np.median(times))

    return measure
