"""The controller on a robot that is not its model: the report's robustness section.

A controller tuned on its own simulator meets another robot, or another
simulator, whose ankle-force sensor reads with an offset and whose masses are
not exactly the model's. This module runs the library controller with its
default estimator (the controller sees only the noisy measurements) on such
robots, standing and under the paper's 42 N head push, and counts the runs
that keep balance:

* the ankle-force sensor offset by ``(f_x, f_z)`` [N]
  (:class:`rt_balance.plant.SimulatedRobot`'s ``force_offset``; the robot is
  the model);
* every link's mass and inertia scaled (:func:`scaled_masses`; the sensor is
  exact, the weight and the dynamics are not the model's).

The estimator carries an offset of the measured ``f_z`` as a state for this
(:mod:`rt_balance.push_imm`); an offset of ``f_x`` looks like a push and is
left to the push estimate.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from rt_balance.plant import PushProfile, SimulatedRobot
from rt_balance.robot import Robot

__all__ = ["MISMATCHES", "Mismatch", "mismatch_section", "scaled_masses"]


@dataclass(frozen=True)
class Mismatch:
    """One way the robot differs from the model.

    Attributes:
        name: Its label in the report.
        force_offset: ``(f_x, f_z)`` [N] the sensor adds to every force reading.
        mass_scale: Factor on every link's mass and inertia [-].
    """

    name: str
    force_offset: tuple[float, float] = (0.0, 0.0)
    mass_scale: float = 1.0


MISMATCHES = (
    Mismatch("the model itself"),
    Mismatch("f_z reads 0.5 N high", force_offset=(0.0, 0.5)),
    Mismatch("f_z reads 2 N low", force_offset=(0.0, -2.0)),
    Mismatch("f_z reads 5 N high", force_offset=(0.0, 5.0)),
    Mismatch("f_x reads 2 N high", force_offset=(2.0, 0.0)),
    Mismatch("every mass 1 % heavier", mass_scale=1.01),
    Mismatch("every mass 1 % lighter", mass_scale=0.99),
    Mismatch("every mass 2 % heavier", mass_scale=1.02),
)
"""The report's cases, in its order."""

_MASS_OR_INERTIA = re.compile(r'(mass value=|i[xyz]{2}=)"([0-9.eE+-]+)"')


def scaled_masses(robot: Robot, scale: float) -> Robot:
    """``robot`` with every link's mass and rotational inertia times ``scale``.

    Edits the URDF text the robot was built from, so the result is a robot of
    its own (its own model hash); its CoM positions, lengths and limits are
    ``robot``'s.

    Raises:
        ValueError: ``scale`` is not a positive finite factor.
    """
    if not (math.isfinite(scale) and scale > 0.0):
        raise ValueError(f"the mass scale must be positive and finite, got {scale}.")

    def times(m: re.Match) -> str:
        return f'{m.group(1)}"{float(m.group(2)) * scale:.9g}"'

    text = _MASS_OR_INERTIA.sub(times, robot.urdf_text)
    return Robot.from_text(text, robot.foot, robot.push_link, robot.T)


def mismatch_section(
    robot: Robot,
    library: Any,
    *,
    pushes: tuple[float, ...] = (0.0, 42.0),
    seeds: tuple[int, ...] = (0, 1, 2),
    duration: float = 3.0,
    cases: tuple[Mismatch, ...] = MISMATCHES,
) -> dict[str, Any]:
    """Held runs of the library controller (default estimator) on each mismatched robot.

    Args:
        robot: The controller's model. library: Its trajectory library.
        pushes: Constant head pushes [N] (0: standing).
        seeds: Seeds of the sensor noise, one run each.
        duration: Length of each run [s].
        cases: The mismatches.

    Returns:
        ``{"pushes", "seeds", "duration", "rows"}``: per case its ``name`` and per
        push ``held`` (runs that kept balance), ``runs``, the first ``fell`` reason
        (None if all held) and ``force_bias`` (the estimator's final offset of
        ``f_z`` [N] in the last run that held, None if none did).
    """
    from rt_balance.controllers import BalanceController
    from rt_balance.loop import run

    steps = max(1, round(duration / robot.T))
    rows = []
    for case in cases:
        body = robot if case.mass_scale == 1.0 else scaled_masses(robot, case.mass_scale)
        row: dict[str, Any] = {"name": case.name}
        for p in pushes:
            held, fell, bias = 0, None, None
            for seed in seeds:
                sim = SimulatedRobot(
                    body,
                    PushProfile.constant(p, robot.head),
                    seed=seed,
                    force_offset=case.force_offset,
                )
                ctrl = BalanceController(robot, library)
                summary = run(sim, ctrl, steps, robot=robot)
                if summary.balanced:
                    held += 1
                    bias = float(ctrl.estimate.force_bias)
                elif fell is None:
                    fell = f"{summary.reason} at {summary.fell_at:.2f} s"
            row[f"{p:g}"] = {"held": held, "runs": len(seeds), "fell": fell, "force_bias": bias}
        rows.append(row)
    return {"pushes": list(pushes), "seeds": list(seeds), "duration": duration, "rows": rows}


def markdown(section: dict[str, Any]) -> list[str]:
    """The report's lines for :func:`mismatch_section`'s results."""
    pushes = [f"{p:g}" for p in section["pushes"]]
    head = " | ".join(f"{p} N held" if p != "0" else "standing, held" for p in pushes)
    lines = [
        "",
        "## A robot that is not its model",
        "",
        "The library controller with its default estimator on robots that differ from "
        f"its model, seeds {section['seeds'][0]}-{section['seeds'][-1]}, "
        f"{section['duration']:g} s runs, pushes at the head. An offset of the force sensor "
        "is added to every reading; a mass error scales every link's mass and inertia "
        "(the weight and the dynamics change, the sensor is exact). The estimator "
        "estimates an offset of f_z (its last value where a run held is shown).",
        "",
        f"| robot | {head} | f_z offset estimated [N] | first fall |",
        "|---|" + "---|" * (len(pushes) + 2),
    ]
    for row in section["rows"]:
        cells = [f"{row[p]['held']}/{row[p]['runs']}" for p in pushes]
        biases = [row[p]["force_bias"] for p in pushes if row[p]["force_bias"] is not None]
        bias = f"{biases[-1]:+.2f}" if biases else "—"
        falls = [row[p]["fell"] for p in pushes if row[p]["fell"]]
        first = falls[0] if falls else ""
        lines.append(f"| {row['name']} | {' | '.join(cells)} | {bias} | {first} |")
    return lines
