"""The fixed-rate 100 Hz loop: observe, act, record, wait for the next deadline.

The loop itself is a few lines (as in upkie): the backend gives z(k), the
controller turns it into u(k), the recorder keeps the step, the backend holds
u(k) for one period and gives z(k + 1). Two clocks:

* ``"sim"``: no waiting, as fast as the machine goes (the simulated time is k T);
* ``"realtime"``: absolute deadlines ``t_0 + k T`` on the monotonic clock. A cycle
  that ends after its deadline is counted as missed and the deadlines that have
  already passed are skipped (``next += T`` until it lies ahead): the loop never
  runs a burst of cycles to catch up, and keeps 100 Hz on average.

Per step it measures the controller's compute time, the whole cycle's time
(with the recording) and, on the real-time clock, the slack to the deadline.
Before the first cycle the controller steps once and is reset
(:func:`_warm_up`): its compiled code loads then, not in the first cycle.

Garbage collector: the loop runs inside :func:`quiet_gc`. Python's cyclic
collector otherwise walks every tracked object alive (the model, the library,
the imported modules with rerun: about 6.5e4 objects, 15 to 25 ms here) in each
full collection, which lands on whichever step triggers it. Frozen before the loop, those
objects are left out and a collection scans only what the loop itself made.
Automatic collection stays on, so cycles made during the run are still freed.
The total cost of eq. (1) is summed along the run from the truth, with ``x_d``
the equilibrium of the true push at each step.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from rt_balance.controllers import Controller, StepInfo
from rt_balance.cost import Cost
from rt_balance.plant import Backend, Truth
from rt_balance.robot import Robot

__all__ = ["Recorder", "RunSummary", "quiet_gc", "run"]

log = logging.getLogger(__name__)

Clock = Literal["sim", "realtime"]


class Recorder(Protocol):
    """Where the loop writes each step (see :class:`rt_balance.recording.Recording`)."""

    def log_step(
        self, info: StepInfo, truth: Truth | None, t: float, cycle_time: float, slack: float
    ) -> None:
        """Keep one step's signals."""
        ...

    def close(self) -> Path:
        """Write everything out; return the file."""
        ...


@dataclass(frozen=True)
class RunSummary:
    """How a run went.

    Attributes:
        balanced: True if the robot stood to the end.
        fell_at: Time of the fall [s], or None. reason: Why it fell, or None.
        steps: Control steps run. duration: Simulated (or replayed) time [s].
        p_hat, r_hat: Final push estimate [N, m]. p_true, r_true: final true push
            (nan without a truth).
        cost: Total cost of eq. (1) along the run, from the truth (nan without).
        step_p50, step_p99: Controller compute time per step [s] (median, p99).
        cycle_p99: Whole cycle time with the recording [s] (p99).
        slack_min: Least slack to a deadline [s] (nan on the simulated clock).
        missed: Deadlines missed (real-time clock; 0 on the simulated clock).
        qp_fallbacks: Steps whose torque came from the QP's fallback.
        recording: The recording file, or None.
        clock: Which clock ran the loop.
        force_bias: The estimator's final offset of the measured f_z [N] (0
            without one).
    """

    balanced: bool
    fell_at: float | None
    reason: str | None
    steps: int
    duration: float
    p_hat: float
    r_hat: float
    p_true: float
    r_true: float
    cost: float
    step_p50: float
    step_p99: float
    cycle_p99: float
    slack_min: float
    missed: int
    qp_fallbacks: int
    recording: Path | None
    clock: str
    force_bias: float = 0.0

    def text(self) -> str:
        """A few lines for a terminal."""
        if self.balanced:
            head = f"balanced for {self.duration:.2f} s ({self.steps} steps)"
        else:
            head = f"fell at {self.fell_at:.2f} s: {self.reason}"
        lines = [
            head,
            f"final push estimate {self.p_hat:.2f} N at {self.r_hat:.3f} m"
            + (
                f" (true {self.p_true:.2f} N at {self.r_true:.3f} m)"
                if math.isfinite(self.p_true)
                else ""
            )
            + f"; f_z offset {round(self.force_bias, 2) + 0.0:+.2f} N",  # no "-0.00"
            f"total cost (eq. 1) {self.cost:.3f}",
            f"controller step p50 {self.step_p50 * 1e3:.3f} ms, p99 {self.step_p99 * 1e3:.3f} ms;"
            f" cycle p99 {self.cycle_p99 * 1e3:.3f} ms",
            f"missed deadlines {self.missed} ({self.clock} clock)"
            + (f", least slack {self.slack_min * 1e3:.2f} ms" if self.clock == "realtime" else ""),
            f"QP fallbacks {self.qp_fallbacks}",
            f"recording {self.recording}" if self.recording else "recording off",
        ]
        return "\n".join(lines)


class _CostMeter:
    """Sum of eq. (1) along the run, ``x_d`` the equilibrium of the true push."""

    def __init__(self, robot: Robot, cost: Cost) -> None:
        self.robot, self.cost = robot, cost
        self.total = 0.0
        self._eq: dict[tuple[float, float], np.ndarray] = {}

    def target(self, truth: Truth) -> np.ndarray:
        """x_d of the true push (solved once per push, then cached)."""
        key = (float(truth.p), float(truth.r))
        x_d = self._eq.get(key)
        if x_d is None:
            x_d = self._eq[key] = self.robot.equilibrium(*key).x
        return x_d

    def prime(self, truth: Truth | None) -> None:
        """Solve the first target before the clock starts."""
        if truth is not None:
            self.target(truth)

    def add(self, truth: Truth | None, u: np.ndarray) -> None:
        if truth is None:
            self.total = math.nan
            return
        self.total += float(self.cost.running(truth.x, u, self.target(truth)))


@contextlib.contextmanager
def quiet_gc() -> Iterator[None]:
    """Keep the cyclic garbage collector's full passes out of a real-time section.

    :func:`gc.freeze` moves every tracked object to the permanent generation
    (collections during the section skip it) and on exit :func:`gc.unfreeze`
    gives them back. Both are O(1): no collection is forced at the start (one
    costs as much as the pass it avoids), so garbage made before the section
    waits until after it. Collection stays enabled throughout.
    """
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def _warm_up(controller: Controller, z: np.ndarray, truth: Truth) -> None:
    """One controller step before the loop, then back to the start.

    The step's compiled code is loaded (from numba's cache, or compiled) here
    rather than in the first cycle, which took 100-130 ms for the three-link
    human's IMM and would miss the first deadlines of a real-time run. The
    reset leaves the controller as it was (every controller's reset restores
    its estimator, QP warm start, law and counters), so the run is the same.
    """
    controller.step(z, truth)
    controller.reset()


def run(
    backend: Backend,
    controller: Controller,
    steps: int,
    *,
    robot: Robot,
    clock: Clock = "sim",
    recorder: Recorder | None = None,
    cost: Cost | None = None,
) -> RunSummary:
    """Run the loop for ``steps`` periods (or until the robot falls).

    Args:
        backend: The robot (simulated, replayed, hardware).
        controller: The controller.
        steps: Number of control steps (``steps * T`` seconds).
        robot: The model (for the cost and the period).
        clock: ``"sim"`` (as fast as possible) or ``"realtime"`` (absolute deadlines).
        recorder: Where each step goes, or None.
        cost: The criterion summed along the run (default: the paper's).

    Returns:
        The summary; the recording is closed and its path given.
    """
    if steps < 1:
        raise ValueError(f"a run needs at least one step, got {steps}.")
    if clock not in ("sim", "realtime"):
        raise ValueError(f"clock must be 'sim' or 'realtime', got {clock!r}.")
    period = backend.T
    meter = _CostMeter(robot, cost or Cost.paper(robot))
    step_times, cycle_times, slacks = np.zeros(steps), np.zeros(steps), []
    missed = 0
    controller.reset()
    z = backend.reset()
    _warm_up(controller, z, backend.truth)
    meter.prime(backend.truth)
    k = 0
    last_cycle = 0.0
    with quiet_gc():
        deadline = time.perf_counter() + period
        while k < steps and backend.fallen is None and not backend.done:
            t0 = time.perf_counter()
            truth = backend.truth
            u = controller.step(z, truth)
            step_times[k] = time.perf_counter() - t0
            meter.add(truth, u)
            if recorder is not None and controller.last is not None:
                slack = deadline - time.perf_counter() if clock == "realtime" else math.nan
                recorder.log_step(controller.last, truth, k * period, last_cycle, slack)
            z = backend.apply(u)
            last_cycle = cycle_times[k] = time.perf_counter() - t0
            k += 1
            if clock == "realtime":
                now = time.perf_counter()
                slacks.append(deadline - now)
                if now > deadline:  # late: count the deadlines passed, skip to the next ahead
                    late = math.floor((now - deadline) / period) + 1
                    missed += late
                    deadline += late * period
                time.sleep(max(deadline - now, 0.0))
                deadline += period
    return _summary(
        backend,
        controller,
        k,
        period,
        meter,
        step_times,
        cycle_times,
        slacks,
        missed,
        recorder,
        clock,
    )


def _summary(
    backend: Backend,
    controller: Controller,
    k: int,
    period: float,
    meter: _CostMeter,
    step_times: np.ndarray,
    cycle_times: np.ndarray,
    slacks: list[float],
    missed: int,
    recorder: Recorder | None,
    clock: str,
) -> RunSummary:
    path = recorder.close() if recorder is not None else None
    reason = backend.fallen
    fell_at = getattr(backend, "fall_time", None) if reason is not None else None
    if reason is not None and fell_at is None:
        fell_at = k * period
    est = controller.estimate
    truth = backend.truth
    st = step_times[:k] if k else np.zeros(1)
    ct = cycle_times[:k] if k else np.zeros(1)
    return RunSummary(
        balanced=reason is None,
        fell_at=fell_at,
        reason=reason,
        steps=k,
        duration=k * period,
        p_hat=float(est.p),
        r_hat=float(est.r),
        p_true=float(truth.p) if truth is not None else math.nan,
        r_true=float(truth.r) if truth is not None else math.nan,
        cost=meter.total,
        step_p50=float(np.median(st)),
        step_p99=float(np.percentile(st, 99)),
        cycle_p99=float(np.percentile(ct, 99)),
        slack_min=float(min(slacks)) if slacks else math.nan,
        missed=missed,
        qp_fallbacks=int(getattr(controller, "fallbacks", 0)),
        recording=path,
        clock=clock,
        force_bias=float(getattr(est, "force_bias", 0.0)),
    )
