"""The ``rt-balance`` command line.

Every subcommand reports bad input in one sentence on stderr and exits with
code 2; nothing prints a traceback for a mistake of the user's.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rt_balance.robot import Robot, RobotModelError, bundled_urdf

if TYPE_CHECKING:
    from rt_balance.controllers import Controller
    from rt_balance.plant import PushProfile

log = logging.getLogger(__name__)


class UsageError(Exception):
    """A mistake in the command's input, reported in one sentence."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one sentence and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def _load_robot(args: argparse.Namespace) -> Robot:
    """The robot of ``--urdf FILE`` or ``--model NAME`` (a bundled one; default two_link)."""
    if getattr(args, "urdf", None):
        return Robot.from_urdf(args.urdf)
    return Robot.from_urdf(bundled_urdf(getattr(args, "model", None) or "two_link"))


def _add_robot_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--urdf", help="robot description file")
    group.add_argument(
        "--model",
        help="a bundled robot: two_link (the paper's, default), three_link_human, two_link_human",
    )


def cmd_model(args: argparse.Namespace) -> int:
    """Print the robot model and its equilibrium under a push."""
    robot = _load_robot(args)
    robot.check_push(args.push, args.location if args.location is not None else robot.head)
    r = robot.head if args.location is None else args.location
    eq = robot.equilibrium(args.push, r)
    names = ", ".join(robot.joint_names)
    print(f"robot {robot.name}: joints {names}; links {', '.join(robot.link_names)}")
    print(f"  link lengths [m]  {np.array2string(robot.lengths, precision=3)}")
    print(f"  total mass [kg]   {robot.total_mass:.3f}")
    print(
        f"  angle limits [rad] {np.array2string(robot.q_lower, precision=2)} .. "
        f"{np.array2string(robot.q_upper, precision=2)}"
    )
    print(f"  speed limits [rad/s] {np.array2string(robot.v_max, precision=2)}")
    print(f"  torque limits [N m] {np.array2string(robot.u_max, precision=1)}")
    print(f"  foot: {robot.foot.length} m long, ankle {robot.foot.ankle_x} m from its centre")
    print(
        f"equilibrium under p = {args.push:g} N at r = {r:g} m "
        f"on the {robot.link_names[robot.push_link]}:"
    )
    print(f"  angles [rad] {np.array2string(eq.x[: robot.nq], precision=4)}")
    print(f"  torques [N m] {np.array2string(eq.u, precision=3)}")
    return 0


PUSH_LIMIT = 500.0
"""Largest push size [N] ``run`` accepts: ten times what the 49 kg robot can stand."""


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"'{text}' is not a comma-separated list of numbers"
        ) from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"'{text}' is not a list of finite numbers")
    return values


def _profile(args: argparse.Namespace, robot: Robot) -> PushProfile:
    """The push profile the options describe, checked."""
    from rt_balance.plant import PushProfile

    r = robot.head if args.location is None else args.location
    pushes = args.sequence if args.profile == "sequence" else [args.push]
    for p in pushes:
        if not (math.isfinite(p) and abs(p) <= PUSH_LIMIT):
            raise UsageError(f"push {p:g} N is out of range (at most {PUSH_LIMIT:g} N either way)")
        robot.check_push(p, r)
    if args.profile == "constant":
        return PushProfile.constant(args.push, r)
    if args.profile == "pulse":
        if not args.pulse > 0.0:
            raise UsageError(f"the pulse must last a positive time, not {args.pulse:g} s")
        return PushProfile.pulse(args.push, r, args.pulse)
    if args.profile == "sequence":
        if not args.hold > 0.0:
            raise UsageError(
                f"each push of the sequence must last a positive time, not {args.hold:g} s"
            )
        return PushProfile.sequence(args.sequence, r, hold=args.hold)
    if len(args.velocity) != robot.nv:
        raise UsageError(f"--velocity needs {robot.nv} joint velocities, got {len(args.velocity)}")
    if np.any(np.abs(args.velocity) > robot.v_max):
        raise UsageError(f"--velocity {args.velocity} exceeds the joint speed limits {robot.v_max}")
    return PushProfile.impulse(args.velocity)


def _estimator(args: argparse.Namespace, robot: Robot) -> object | None:
    """The estimator ``--estimator`` names (None: the true state is used)."""
    if args.truth or args.controller == "optimal":
        return None
    if args.estimator == "ekf":
        from rt_balance.estimator import Ekf

        return Ekf(robot)
    from rt_balance.push_imm import PushImm

    return PushImm(robot)


def _controller(args: argparse.Namespace, robot: Robot) -> Controller:
    from rt_balance import controllers

    estimator = _estimator(args, robot)
    if args.controller == "lqr":
        return controllers.LqrGainScheduling(robot, use_truth=args.truth, estimator=estimator)
    if args.controller == "optimal":
        return controllers.OptimalController(robot)
    from rt_balance.library.store import TrajectoryLibrary

    if args.library is not None:
        library = TrajectoryLibrary.load(args.library, robot)
    else:
        from rt_balance.library.store import default_path, existing_default

        if existing_default(robot) is None:
            print(
                f"building the default trajectory library into {default_path(robot)} "
                "(once; later runs load it)",
                file=sys.stderr,
                flush=True,
            )
        library = TrajectoryLibrary.default(robot, progress=_print_progress)
    return controllers.BalanceController(
        robot, library, use_truth=args.truth, estimator=estimator, law=args.law
    )


def cmd_run(args: argparse.Namespace) -> int:
    """Run the controller on the simulated robot at 100 Hz and record it."""
    from rt_balance.loop import run
    from rt_balance.plant import SimulatedRobot
    from rt_balance.recording import Recording

    robot = _load_robot(args)
    if not (math.isfinite(args.duration) and 0.0 < args.duration <= 3600.0):
        raise UsageError(f"duration {args.duration:g} s must lie in (0, 3600] s")
    if args.noise < 0.0 or not math.isfinite(args.noise):
        raise UsageError(f"noise {args.noise:g} must be finite and non-negative")
    if len(args.force_offset) != 2:
        raise UsageError(f"--force-offset needs 2 forces (f_x, f_z), got {len(args.force_offset)}")
    profile = _profile(args, robot)
    if args.library is not None and not Path(args.library).is_file():
        raise UsageError(f"library file not found: {args.library}")
    steps = max(1, round(args.duration / robot.T))
    truth = (
        " (true state)"
        if args.truth or args.controller == "optimal"
        else f" ({'EKF' if args.estimator == 'ekf' else 'IMM estimator'})"
    )
    info = f"controller {args.controller}{truth}; push {profile.name}; seed {args.seed}"
    recorder = None if args.no_record else Recording(robot, args.output, info=info)
    try:
        plant = SimulatedRobot(
            robot,
            profile,
            seed=args.seed,
            noise_std=args.noise,
            tilt_tolerance=args.tilt_tolerance,
            force_offset=tuple(args.force_offset),
        )
        controller = _controller(args, robot)
        summary = run(
            plant,
            controller,
            steps,
            robot=robot,
            clock="realtime" if args.realtime else "sim",
            recorder=recorder,
        )
    finally:
        if recorder is not None:
            recorder.close()
    print(info)
    print(summary.text())
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """Open the rerun viewer on a recording (spawned; this command returns at once)."""
    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"recording not found: {path}")
    viewer = shutil.which("rerun")
    if viewer is None:
        raise UsageError("the rerun viewer is not installed (pip install rerun-sdk)")
    subprocess.Popen([viewer, str(path)], start_new_session=True)
    print(f"opened {path} in the rerun viewer")
    return 0


def _library_file(args: argparse.Namespace, robot: Robot) -> Path:
    """The library file of ``args.file``, else the default one (cached or shipped)."""
    from rt_balance.library.store import existing_default

    path = Path(args.file) if args.file else existing_default(robot)
    if path is None or not path.is_file():
        where = path or "the cache"
        raise UsageError(f"no library at {where}: build one with 'rt-balance library build'")
    return path


def _print_library(library: object, path: Path) -> None:
    """A short account of a library: sizes, regions per push location, where growth stopped."""
    a = library.arrays  # type: ignore[attr-defined]
    kinds = {
        name: int((a["kind"] == i).sum())
        for i, name in enumerate(("constant", "impulse", "recovery"))
    }
    print(
        f"library {path}: {library.size} trajectories "  # type: ignore[attr-defined]
        f"({kinds['constant']} constant pushes, {kinds['impulse']} instantaneous, "
        f"{kinds['recovery']} recovery)"
    )
    if library.settings.get("build", {}).get("held_plans"):  # type: ignore[attr-defined]
        print("  held plans: the foot flat at the end of each held step too")
    constant = np.flatnonzero(a["kind"] == 0)
    for r in np.unique(a["push"][constant, 1]):
        rows = constant[a["push"][constant, 1] == r]
        rows = rows[np.argsort(a["region"][rows, 0])]
        cells = ", ".join(
            f"[{a['region'][t, 0]:g}, {a['region'][t, 1]:g}) by {a['push'][t, 0]:g} N" for t in rows
        )
        print(f"  r = {r:g} m: {cells}")
    for chain in library.settings.get("chains", []):  # type: ignore[attr-defined]
        if chain.get("infeasible_at") is not None:
            print(f"  {chain['name']}: no feasible optimum from {chain['infeasible_at']:g} N")


def _print_progress(done: int, total: int, chain: object) -> None:
    """One line on stderr per finished library-build task."""
    print(
        f"[{done}/{total}] {chain.name}: {len(chain.trajectories)} trajectories, "  # type: ignore[attr-defined]
        f"{chain.solves} optimisations",  # type: ignore[attr-defined]
        file=sys.stderr,
        flush=True,
    )


def cmd_library_build(args: argparse.Namespace) -> int:
    """Build a trajectory library (adaptive grid by default) and save it."""
    from dataclasses import replace

    from rt_balance.library.build import BuildSettings, build_library
    from rt_balance.library.store import default_path

    robot = _load_robot(args)
    if not (math.isfinite(args.c_limit) and args.c_limit > 0.0):
        raise UsageError(f"C_limit must be a positive number, not {args.c_limit:g}")
    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, not {args.workers}")
    if args.held_plans and not args.file:
        raise UsageError("--held-plans needs --file: a held-plans library is not the default")
    settings = replace(
        BuildSettings(), c_limit=args.c_limit, adaptive=not args.uniform, held_plans=args.held_plans
    )
    path = Path(args.file) if args.file else default_path(robot)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(path.parent, os.W_OK):
        raise UsageError(f"cannot write the library to {path.parent}")

    library = build_library(
        robot, settings, workers=args.workers, scheduler=args.scheduler, progress=_print_progress
    )
    library.save(path)
    _print_library(library, path)
    return 0


def cmd_library_info(args: argparse.Namespace) -> int:
    """Print what a library holds."""
    from rt_balance.library.store import TrajectoryLibrary

    robot = _load_robot(args)
    path = _library_file(args, robot)
    _print_library(TrajectoryLibrary.load(path, robot), path)
    return 0


def cmd_library_plot(args: argparse.Namespace) -> int:
    """Draw the map of a library's control regions (the paper's Fig. 2) as a PNG."""
    from rt_balance.library.plot import plot_regions
    from rt_balance.library.store import TrajectoryLibrary

    robot = _load_robot(args)
    path = _library_file(args, robot)
    out = plot_regions(TrajectoryLibrary.load(path, robot), args.output)
    print(f"wrote {out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Reproduce the paper's section VI: reports/report.md and reports/results.json."""
    from rt_balance.experiments import reproduce

    out = Path(args.out)

    def progress(done: int, total: int, stage: str) -> None:
        print(f"[{done}/{total}] {stage}", file=sys.stderr, flush=True)

    reproduce(out, quick=args.quick, progress=progress, three_link=not args.no_three_link)
    print(f"wrote {out / 'report.md'} and {out / 'results.json'}")
    return 0


def cmd_model_reduce(args: argparse.Namespace) -> int:
    """Reduce example-robot-data's human to a sagittal ankle-knee-hip chain (URDF).

    With ``--two-link``: the knee-locked two-link robot of the same mass and height.
    """
    from rt_balance.reduction import write_reduced_urdf, write_two_link_urdf

    if args.two_link:
        output = Path(args.output or "urdf/two_link_human.urdf")
        path = write_two_link_urdf(output, height=args.height, weight=args.weight)
    else:
        output = Path(args.output or "urdf/three_link_human.urdf")
        path = write_reduced_urdf(output, height=args.height, weight=args.weight)
    print(f"wrote {path}")
    print(Robot.from_urdf(path).name, "loads:", ", ".join(Robot.from_urdf(path).joint_names))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser of ``rt-balance``."""
    parser = _Parser(prog="rt-balance", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress and details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    model = sub.add_parser("model", help="print the robot model and its equilibrium under a push")
    _add_robot_options(model)
    model.add_argument("--push", type=float, default=42.0, help="push size p [N] (default 42)")
    model.add_argument("--location", type=float, help="push location r [m] (default: the head)")
    model.set_defaults(func=cmd_model)
    model_sub = model.add_subparsers(dest="model_command", parser_class=_Parser)
    reduce = model_sub.add_parser(
        "reduce", help="reduce example-robot-data's human to an ankle-knee-hip URDF"
    )
    reduce.add_argument("--height", type=float, default=1.80, help="height [m] (default 1.80)")
    reduce.add_argument("--weight", type=float, default=75.0, help="mass [kg] (default 75)")
    reduce.add_argument(
        "--two-link",
        action="store_true",
        help="the two-link robot of the same mass and height (the knee locked straight)",
    )
    reduce.add_argument(
        "--output",
        help="URDF file to write (default urdf/three_link_human.urdf, "
        "or urdf/two_link_human.urdf with --two-link)",
    )
    reduce.set_defaults(func=cmd_model_reduce)

    library = sub.add_parser("library", help="build, describe or plot a trajectory library")
    library_sub = library.add_subparsers(
        dest="library_command", required=True, parser_class=_Parser
    )
    build = library_sub.add_parser("build", help="build a library (adaptive grid, IV.C)")
    _add_robot_options(build)
    build.add_argument("--c-limit", type=float, default=1000.0, help="C_limit (default 1000)")
    build.add_argument("--uniform", action="store_true", help="uniform grid (IV.A) instead")
    build.add_argument(
        "--held-plans",
        action="store_true",
        help="plans with the foot flat at the end of each held step too (BuildSettings.held_plans)",
    )
    build.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    build.add_argument("--scheduler", help="Dask scheduler address (tcp://host:port)")
    build.add_argument("--file", help="library file to write (default: the cached default)")
    build.set_defaults(func=cmd_library_build)
    info = library_sub.add_parser("info", help="print what a library holds")
    _add_robot_options(info)
    info.add_argument("file", nargs="?", help="library file (default: the cached default)")
    info.set_defaults(func=cmd_library_info)
    plot = library_sub.add_parser("plot", help="draw the control regions (Fig. 2) as a PNG")
    _add_robot_options(plot)
    plot.add_argument("file", nargs="?", help="library file (default: the cached default)")
    plot.add_argument("--output", default="reports/regions.png", help="PNG to write")
    plot.set_defaults(func=cmd_library_plot)

    reproduce = sub.add_parser("reproduce", help="reproduce the paper's results as a report")
    reproduce.add_argument("--quick", action="store_true", help="a small version (for CI)")
    reproduce.add_argument("--out", default="reports", help="report folder (default reports)")
    reproduce.add_argument(
        "--no-three-link",
        action="store_true",
        help="leave out the three-link human's section (issue 8)",
    )
    reproduce.set_defaults(func=cmd_reproduce)

    run = sub.add_parser(
        "run",
        help="balance the simulated robot at 100 Hz (default: the paper's 42 N head push, 5 s)",
    )
    _add_robot_options(run)
    run.add_argument("--push", type=float, default=42.0, help="push size p [N] (default 42)")
    run.add_argument("--location", type=float, help="push location r [m] (default: the head)")
    run.add_argument(
        "--profile",
        choices=("constant", "pulse", "sequence", "impulse"),
        default="constant",
        help="push over time (default constant)",
    )
    run.add_argument("--pulse", type=float, default=0.5, help="pulse length [s] (default 0.5)")
    run.add_argument(
        "--sequence",
        type=_floats,
        default=[15.0, 45.0, 25.0],
        help="pushes of the sequence profile [N] (default 15,45,25, the paper's)",
    )
    run.add_argument(
        "--hold", type=float, default=2.0, help="time each push of a sequence lasts [s]"
    )
    run.add_argument(
        "--velocity",
        type=_floats,
        default=[-0.5, 0.0],
        help="initial joint velocities of the impulse profile [rad/s] (--velocity=-0.5,0)",
    )
    run.add_argument("--duration", type=float, default=5.0, help="simulated time [s] (default 5)")
    run.add_argument(
        "--controller",
        choices=("library", "lqr", "optimal"),
        default="library",
        help="library (the paper's), lqr (gain scheduling) or optimal (default library)",
    )
    run.add_argument("--library", help="trajectory library file (default: the cached default)")
    run.add_argument(
        "--truth", action="store_true", help="give the controller the true state and push"
    )
    run.add_argument(
        "--law",
        choices=("blend", "nearest"),
        default="blend",
        help="blend (neighbouring trajectories blended by the push, the default) or "
        "nearest (the paper's nearest trajectory)",
    )
    run.add_argument(
        "--estimator",
        choices=("imm", "ekf"),
        default="imm",
        help="imm (EKFs over push locations, the default) or ekf (the paper's single EKF)",
    )
    run.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    run.add_argument(
        "--noise", type=float, default=0.01, help="sensor noise std on every channel (default 0.01)"
    )
    run.add_argument(
        "--force-offset",
        type=_floats,
        default=[0.0, 0.0],
        help="offset of the ankle-force sensor (f_x, f_z) [N] added to every reading "
        "(--force-offset=0,2; default 0,0)",
    )
    run.add_argument(
        "--tilt-tolerance",
        type=float,
        default=0.0,
        help="how far [m] the CoP may pass a sole edge before it counts as a fall (default 0)",
    )
    clock = run.add_mutually_exclusive_group()
    clock.add_argument("--realtime", action="store_true", help="run on the wall clock at 100 Hz")
    clock.add_argument("--sim", action="store_true", help="run as fast as possible (the default)")
    run.add_argument(
        "--output", default="logs/run.rrd", help="recording file (default logs/run.rrd)"
    )
    run.add_argument("--no-record", action="store_true", help="do not record")
    run.set_defaults(func=cmd_run)

    view = sub.add_parser("view", help="open a recording in the rerun viewer")
    view.add_argument("file", help="an .rrd recording")
    view.set_defaults(func=cmd_view)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rt-balance``; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        logging.basicConfig(
            level=logging.INFO if args.verbose else logging.WARNING,
            format="%(message)s",
        )
        func: Callable[[argparse.Namespace], int] = args.func
        return func(args)
    except (UsageError, RobotModelError, ValueError, OSError) as err:
        print(f"rt-balance: {err}".rstrip(".") + ".", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rt-balance: interrupted.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
