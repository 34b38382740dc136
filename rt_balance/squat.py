"""The squat strategy: how far the optimal trajectories of a robot with a knee bend it.

The paper's future work (section VII): "the squat strategy can be generated if
the robot has knee joints". On a chain with a joint named ``knee`` (the
three-link human of :mod:`rt_balance.reduction`: ankle, knee, hip, positive
angles leaning the link above backward, so knee flexion is positive), a push
at the head is met by the optimal trajectory of ``rb.optimal_trajectory``
(eq. 1 under every limit); this module measures what that trajectory does with
the knee:

* ``knee_peak``: the largest knee flexion along the trajectory [rad] and when;
* ``knee_rest``: the knee of the static equilibrium ``x_d(p, r)`` the
  trajectory ends at (DESIGN.md), so ``knee_bend = knee_peak - knee_rest`` is
  the flexion used on the way and given back, the squat;
* the ankle and hip at that moment (a squat flexes the ankle forward,
  negative, and the hip, negative, while the knee flexes) and the largest drop
  of the whole-body CoM below its standing height [m].
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rt_balance.robot import Robot
from rt_balance.trajopt.optimal import optimal_trajectory
from rt_balance.trajopt.problem import TrajectoryResult

__all__ = ["KNEE", "SquatMeasure", "com_height", "knee_index", "measure", "squat_trajectories"]

log = logging.getLogger(__name__)

KNEE = "knee"
"""Name of the knee joint in the model (that of ``urdf/three_link_human.urdf``)."""


@dataclass(frozen=True)
class SquatMeasure:
    """What one optimal trajectory does with the knee.

    Attributes:
        p: Push [N] (positive forward). r: Its location on the pushed link [m].
        status: The optimiser's verdict. cost: Its total cost (eq. 1 plus the
            terminal value). solve_time: Wall time of the solve [s].
        knee_peak: Largest knee angle along the trajectory [rad] (flexion +).
        knee_peak_time: When it is reached [s].
        knee_rest: Knee angle of the static equilibrium under the push [rad].
        ankle_at_peak: Ankle angle at that moment [rad] (negative: the shank
            leans forward). hip_at_peak: Hip angle then [rad] (negative: flexed).
        com_drop: Largest fall of the whole-body CoM below standing [m].
    """

    p: float
    r: float
    status: str
    cost: float
    solve_time: float
    knee_peak: float
    knee_peak_time: float
    knee_rest: float
    ankle_at_peak: float
    hip_at_peak: float
    com_drop: float

    @property
    def knee_bend(self) -> float:
        """Knee flexion used beyond the equilibrium's [rad]: the squat."""
        return self.knee_peak - self.knee_rest


def knee_index(robot: Robot) -> int:
    """Index of the knee joint in q (0-based from the ankle).

    Raises:
        ValueError: The model has no joint named ``knee``.
    """
    if KNEE not in robot.joint_names:
        raise ValueError(
            f"{robot.name} has no joint named '{KNEE}' (joints: {', '.join(robot.joint_names)})."
        )
    return robot.joint_names.index(KNEE)


def com_height(robot: Robot, q: np.ndarray) -> float:
    """Height [m] of the whole chain's CoM above the ankle at joint angles q (nq,)."""
    pts = robot.points(q)
    masses = [float(robot.model.inertias[i].mass) for i in range(1, robot.nq + 1)]
    heights = [float(pts[f"com_{link}"][1]) for link in robot.link_names]
    return float(np.dot(masses, heights) / sum(masses))


def measure(robot: Robot, res: TrajectoryResult, p: float, r: float) -> SquatMeasure:
    """The knee measures of one trajectory ``res`` (xs (N+1, nx)) under the push (p, r)."""
    k = knee_index(robot)
    q = res.xs[:, : robot.nq]
    peak = int(np.argmax(q[:, k]))
    standing = com_height(robot, np.zeros(robot.nq))
    lowest = min(com_height(robot, qi) for qi in q)
    rest = robot.equilibrium(p, r).x[k] if p else 0.0
    names = robot.joint_names
    return SquatMeasure(
        p=float(p),
        r=float(r),
        status=str(res.status),
        cost=float(res.cost),
        solve_time=float(res.solve_time),
        knee_peak=float(q[peak, k]),
        knee_peak_time=peak * robot.T,
        knee_rest=float(rest),
        ankle_at_peak=float(q[peak, names.index("ankle")]) if "ankle" in names else math.nan,
        hip_at_peak=float(q[peak, names.index("hip")]) if "hip" in names else math.nan,
        com_drop=float(standing - lowest),
    )


def squat_trajectories(
    robot: Robot, pushes: Sequence[float], r: float | None = None, horizon: int = 300
) -> list[tuple[float, TrajectoryResult]]:
    """Optimal trajectories from standing still for constant pushes at r (default: the head).

    Solved in order of size, each warm-started from the last feasible one (paper
    IV.B) and from the cold start when that fails, as the bisection limit does.

    Args:
        robot: A model with a knee. pushes: Push sizes [N], signed (forward +).
        r: Location on the pushed link [m]. horizon: Knots (T seconds each).

    Returns:
        ``(p, result)`` for every push, in the order of ``pushes``; infeasible
        results are kept (their status says so).
    """
    knee_index(robot)
    r = robot.head if r is None else float(r)
    x0 = np.zeros(robot.nx)
    out: dict[float, TrajectoryResult] = {}
    warm: dict[int, TrajectoryResult] = {}
    for p in sorted(pushes, key=abs):
        sign = 1 if p >= 0 else -1
        res = None
        if sign in warm:
            res = optimal_trajectory(robot, x0, (p, r), horizon, warm_start=warm[sign])
        if res is None or not res.feasible:
            res = optimal_trajectory(robot, x0, (p, r), horizon)
        if res.feasible:
            warm[sign] = res
        log.info(
            "squat: %+.1f N at r = %.3f m: %s, knee up to %.3f rad (%.1f s)",
            p,
            r,
            res.status,
            float(res.xs[:, knee_index(robot)].max()),
            res.solve_time,
        )
        out[p] = res
    return [(p, out[p]) for p in pushes]
