"""Shared fixtures: the yardstick the timing guards measure in.

A timing guard in seconds fails on a machine slower than the one it was set on
(the CI machines here ran the same code 2-6 times slower than the development
machine, and their speed varies from run to run), and passes regressions on a
faster one. So the guards measure in units of a reference workload timed in the
same process, interleaved with the guarded calls. The workload is the
same mix of Pinocchio, NumPy and Python as the guarded code but none of the
project's own code, so that making the project faster does not move the
yardstick: one ABA-derivatives call, a covariance propagation ``F P F'`` of
6 x 6 and a short loop over Python floats. The figures themselves, in seconds,
are the benchmarks' (``benchmarks/``).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pinocchio as pin
import pytest

import rt_balance as rb

_ROBOT = rb.Robot.paper()
_Q, _V, _TAU = np.array([0.02, -0.05]), np.array([0.1, -0.2]), np.array([5.0, -3.0])
_P = np.eye(6)


def _workload() -> float:
    """One ABA-derivatives call, ``F P F'`` of 6 x 6, a loop over six floats."""
    a_q, a_v, _ = pin.computeABADerivatives(_ROBOT.model, _ROBOT.data, _Q, _V, _TAU)
    F = np.eye(6)
    F[:2, :2] += a_q
    F[2:4, 2:4] += a_v
    FP = F @ _P @ F.T
    return sum(math.sin(c) for c in FP.diagonal().tolist())


class Yardstick:
    """The reference workload, timed between the guarded calls.

    Call :meth:`tick` once after each guarded call: the reference then meets the
    same machine load as the code it measures. :attr:`unit` is the median of
    its wall times [s].
    """

    def __init__(self) -> None:
        for _ in range(50):
            _workload()
        self.times: list[float] = []

    def tick(self) -> None:
        """Run and time the reference workload once."""
        t0 = time.perf_counter()
        _workload()
        self.times.append(time.perf_counter() - t0)

    @property
    def unit(self) -> float:
        """The median wall time [s] of the reference workload so far."""
        return float(np.median(self.times))


@pytest.fixture
def yardstick() -> Yardstick:
    """A fresh :class:`Yardstick` for one timing guard."""
    return Yardstick()
