"""Building trajectory libraries offline: uniform and adaptive grids, in parallel.

Two ways to choose the initial conditions (paper IV):

* **Uniform grid (IV.A).** One optimal trajectory per grid point, for each push
  type: constant pushes from rest (p in steps of 10 N, r in steps of 0.3 m),
  instantaneous pushes (initial joint velocities, no push), recovery after a push
  ends (initial joint angles, no push). Each point's control region is its cell
  of the grid.
* **Adaptive grid (IV.C).** Along each push location r and direction, grow from
  the zero push. With ``C'(p)`` the total cost of running the current library
  trajectory's neighbouring-optimal control (eq. 4) under push p and ``C(p)`` the
  optimal cost, the current region ends at the last ``p_last`` with
  ``|C'(p) - C(p)| < C_limit``; the next trajectory saved is the furthest
  optimal trajectory whose own neighbouring control still holds ``p_last`` within
  ``C_limit``, and its region starts at ``p_last``. Growth stops when a region
  gets narrower than ``min_region`` or no feasible optimum exists. Each boundary
  is found by stepping ``p_step`` and then bisecting to ``p_tol``.

``C'`` rolls the law ``u = us[k] - K[k] (x - xs[k])`` out under the new push from
the trajectory's start state, torques clipped to the box; a rollout that falls
(robot.fell) costs infinity.

Work is cut into independent tasks (one adaptive chain per r and direction, one
uniform point each) run on any ``concurrent.futures`` executor: a local process
pool by default, or a Dask cluster through ``distributed.Client.get_executor``,
one code path. Each finished task is checkpointed in a build folder, so a build
that is killed resumes where it stopped.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import itertools
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from rt_balance.files import atomic_write
from rt_balance.robot import Robot
from rt_balance.trajopt.problem import Problem, TrajectoryResult

from .store import SCHEMA_VERSION, TrajectoryLibrary

__all__ = ["BuildSettings", "Chain", "build_library", "closed_loop_cost"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildSettings:
    """What a library build covers.

    Attributes:
        horizon: Knots per trajectory (T = 0.01 s each).
        c_limit: The paper's C_limit for the adaptive grid (IV.C).
        r_grid: Push locations of the constant torso pushes [m] (0.3 m steps down
            from the head, as in the paper).
        p_max: Largest push searched in each direction [N].
        p_step: Step of the adaptive search [N]; each boundary is then bisected.
        p_tol: Resolution of the region boundaries [N].
        min_region: A region narrower than this ends the growth [N].
        uniform_p_step: Push step of the uniform grid (IV.A) [N].
        adaptive: Build constant pushes on the adaptive grid (else the uniform grid).
        impulse_velocities: Initial joint velocities of the instantaneous pushes
            [rad/s], each a tuple of nv values, or of two for the first and the
            last joint (the others zero).
        recovery_angles: Initial joint angles of the recovery trajectories [rad],
            nq values each, or two as for the velocities.
        cop_margin: Margin the trajectories keep between the centre of pressure and
            the sole's edges [m]; the run-time torque QP keeps 1 mm, so the
            feedback has 2 mm of room to correct what the plan did not foresee.
        angle_margin: Margin the trajectories keep from the joint-angle limits
            [rad], which no torque limit protects at run time. Without these two,
            trajectories for head pushes above 42 N ride the hip limit and the
            toe, and the library controller following them on the 1 kHz plant
            (true state) falls at 47 N; with them it holds 60 N forward and 38 N
            backward (seed 0).
        held_plans: Replace each DDP optimum by its held plan
            (:func:`rt_balance.trajopt.optimal.held_plan`: the foot flat at the
            end of each held step too, the gains made again along it) where the
            SQP finds one. Off by default: measured in the README (Status,
            "Held plans"), it helps the true state and not the IMM. The build
            takes about twice as long.
    """

    horizon: int = 300
    c_limit: float = 1000.0
    r_grid: tuple[float, ...] = (0.053, 0.353, 0.653)
    p_max: float = 90.0
    p_step: float = 10.0
    p_tol: float = 2.0
    min_region: float = 1.0
    uniform_p_step: float = 10.0
    adaptive: bool = True
    impulse_velocities: tuple[tuple[float, ...], ...] = (
        (-0.5, 0.0),
        (0.5, 0.0),
        (-0.5, 3.0),
        (0.5, -3.0),
    )
    recovery_angles: tuple[tuple[float, ...], ...] = ()
    cop_margin: float = 0.003
    angle_margin: float = 0.03
    held_plans: bool = False

    def record(self) -> dict:
        """The settings as a library file stores them and its key hashes them.

        ``held_plans`` only when set: a build without them keeps the record and
        the key (the shipped files their names) it had before the setting existed.
        """
        settings = asdict(self)
        if not self.held_plans:
            del settings["held_plans"]
        return settings

    def key(self, robot: Robot) -> str:
        """Hash of these settings with the robot model and the file schema."""
        text = json.dumps(
            {"settings": self.record(), "model": robot.model_hash, "schema": SCHEMA_VERSION},
            sort_keys=True,
        )
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Chain:
    """The trajectories one task produced, with their regions along p.

    Attributes:
        name: Task name. kind: "constant", "impulse" or "recovery".
        trajectories: (xs, us, K) each. pushes: (p, r) each. regions: (p_lo, p_hi,
        r_lo, r_hi) each. costs: total cost each. solves: optimisations run.
        infeasible_at: First push found infeasible (nan if none) [N].
    """

    name: str
    kind: str
    trajectories: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    pushes: list[tuple[float, float]] = field(default_factory=list)
    regions: list[tuple[float, float, float, float]] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    solves: int = 0
    infeasible_at: float = math.nan


def closed_loop_cost(
    robot: Robot, result: TrajectoryResult, push: tuple[float, float], problem: Problem
) -> float:
    """``C'``: total cost of a trajectory's neighbouring-optimal control under another push.

    The law ``u = us[k] - K[k] (x - xs[k])`` (eq. 4) is brought inside the torque
    box and the foot rows at the true state, nearest in the Euclidean norm: the
    run-time torque QP's rows at the state, with the whole sole
    (:func:`rt_balance.trajopt.ddp.policy_rollout`). The QP's end-of-step rows
    are left out: they move the torques only where the centre of pressure drifts
    past an edge within the step, and cost three robot derivatives a knot.

    Args:
        robot: The model. result: A TrajectoryResult (xs, us, K).
        push: (p, r) held constant. problem: The Problem of that push (for its cost).

    Returns:
        The total cost (eq. 1 plus the terminal value), or ``inf`` if the robot falls
        (a joint beyond its limit, or the centre of pressure off the sole or the
        foot lifting, at any knot with its torque, as :meth:`Robot.fell` judges).
    """
    from rt_balance.trajopt.ddp import policy_rollout

    p, r = push
    if not np.allclose(problem.push, (p, r)):
        raise ValueError(f"the problem's push is not the constant push {push}.")
    whole_sole = replace(problem, cop_margin=0.0, angle_margin=0.0)
    rollout = policy_rollout(whole_sole, result.xs, result.us, result.K)
    if rollout is None:
        return math.inf
    xs, us, force = rollout
    q = xs[:, : robot.nq]
    rows = whole_sole.foot_values(us, force)
    if (
        np.any(q < robot.q_lower)
        or np.any(q > robot.q_upper)
        or rows[:, :2].max() > 0.0
        or force[:, 1].min() <= 0.0
        or robot.fell(xs[-1], us[-1], p, r) is not None
    ):
        return math.inf
    return problem.total_cost(xs, us)


class _Solver:
    """Optimal trajectories along one chain, cached by push, each warm-started from the nearest."""

    def __init__(self, robot: Robot, x0: np.ndarray, r: float, settings: BuildSettings) -> None:
        from rt_balance.trajopt.optimal import held_plan, optimal_trajectory

        self.robot, self.x0, self.r, self.settings = robot, x0, r, settings
        self._optimal, self._held_plan = optimal_trajectory, held_plan
        self.cache: dict[float, TrajectoryResult | None] = {}
        self.problems: dict[float, Problem] = {}
        self.solves = 0

    def problem(self, p: float) -> Problem:
        if p not in self.problems:
            s = self.settings
            self.problems[p] = Problem.build(
                self.robot,
                self.x0,
                (p, self.r),
                s.horizon,
                cop_margin=s.cop_margin,
                angle_margin=s.angle_margin,
            )
        return self.problems[p]

    def optimal(self, p: float) -> TrajectoryResult | None:
        """The optimal trajectory for push p, or None if infeasible.

        The first push of a chain is solved from standing still (initializer, then
        DDP); every later one by DDP warm-started from the nearest solved push
        (IV.B), and a push where that DDP finds no feasible trajectory ends the
        growth, as in the paper ("until ... DDP can not find a feasible optimal
        solution"). A cold initializer there as well cost minutes per push at the
        end of each chain, where the pushes are beyond recovery.
        """
        if p not in self.cache:
            solved = [q for q, res in self.cache.items() if res is not None]
            warm = self.cache[min(solved, key=lambda q: abs(q - p))] if solved else None
            res = self._solve(p, warm)
            self.solves += 1
            self.cache[p] = res if res.feasible else None
        return self.cache[p]

    def _solve(self, p: float, warm: TrajectoryResult | None) -> TrajectoryResult:
        s = self.settings
        res = self._optimal(
            self.robot,
            self.x0,
            (p, self.r),
            s.horizon,
            warm_start=warm,
            cop_margin=s.cop_margin,
            angle_margin=s.angle_margin,
        )
        if s.held_plans and res.feasible and res.solver == "ddp":
            res = self._held_plan(res, self.problem(p)) or res
        return res

    def gap(self, law_p: float, push_p: float) -> float:
        """``|C'(push_p) - C(push_p)|`` using the optimal trajectory of law_p."""
        law, opt = self.optimal(law_p), self.optimal(push_p)
        if law is None or opt is None:
            return math.inf
        c_prime = closed_loop_cost(self.robot, law, (push_p, self.r), self.problem(push_p))
        return abs(c_prime - opt.cost)

    def furthest(self, start: float, sign: float, ok: Callable[[float], bool]) -> float:
        """Largest |p| past start (towards sign) with ok(p): steps of ``p_step``, then bisection."""
        s = self.settings
        good, p = start, start + sign * s.p_step
        while True:
            if sign * p > s.p_max + 1e-9:
                return good
            if not ok(p):
                bad = p
                break
            good, p = p, p + sign * s.p_step
        while abs(bad - good) > s.p_tol:
            mid = round(0.5 * (good + bad), 6)
            if ok(mid):
                good = mid
            else:
                bad = mid
        return good


def _adaptive_chain(
    robot: Robot, r: float, sign: float, r_range: tuple[float, float], settings: BuildSettings
) -> Chain:
    """One direction of the adaptive grid (IV.C) at push location r."""
    solver = _Solver(robot, np.zeros(robot.nx), r, settings)
    chain = Chain(f"constant r={r:g} {'forward' if sign > 0 else 'backward'}", "constant")
    current = 0.0
    lower = 0.0
    if solver.optimal(0.0) is None:
        chain.infeasible_at = 0.0
        return chain
    while True:
        upper = solver.furthest(
            current, sign, lambda p, c=current: solver.gap(c, p) < settings.c_limit
        )
        _save(chain, solver, current, lower, upper, r_range, sign)
        if (
            solver.optimal(upper + sign * settings.p_tol) is None
            or sign * upper >= settings.p_max - 1e-9
        ):
            chain.infeasible_at = upper + sign * settings.p_tol
            break
        boundary = upper
        nxt = solver.furthest(
            boundary,
            sign,
            lambda p, b=boundary: (
                solver.optimal(p) is not None and solver.gap(p, b) < settings.c_limit
            ),
        )
        if abs(nxt - boundary) < settings.min_region:
            break
        lower, current = boundary, nxt
    chain.solves = solver.solves
    return chain


def _save(
    chain: Chain,
    solver: _Solver,
    p: float,
    lower: float,
    upper: float,
    r_range: tuple[float, float],
    sign: float,
) -> None:
    res = solver.optimal(p)
    if res is None:
        raise RuntimeError(f"no feasible trajectory cached for the saved push {p} N.")
    lo, hi = (lower, upper) if sign > 0 else (upper, lower)
    chain.trajectories.append((res.xs, res.us, res.K))
    chain.pushes.append((p, solver.r))
    chain.regions.append((lo, hi, *r_range))
    chain.costs.append(res.cost)


def _uniform_point(
    robot: Robot,
    x0: np.ndarray,
    p: float,
    r: float,
    region: tuple[float, ...],
    kind: str,
    settings: BuildSettings,
) -> Chain:
    """One grid point of the uniform grid (IV.A)."""
    solver = _Solver(robot, x0, r, settings)
    chain = Chain(f"{kind} x0={np.round(x0, 3).tolist()} p={p:g} r={r:g}", kind)
    res = solver.optimal(p)
    if res is None:
        chain.infeasible_at = p
    else:
        chain.trajectories.append((res.xs, res.us, res.K))
        chain.pushes.append((p, r))
        p_lo, p_hi, r_lo, r_hi = region
        chain.regions.append((p_lo, p_hi, r_lo, r_hi))
        chain.costs.append(res.cost)
    chain.solves = solver.solves
    return chain


def _row_ranges(r_grid: Iterable[float], head: float) -> list[tuple[float, float]]:
    """The band of r each grid location covers: halfway to its neighbours, 0 to the head overall."""
    r = sorted(r_grid)
    edges = [0.0, *[(a + b) / 2 for a, b in itertools.pairwise(r)], head]
    return list(itertools.pairwise(edges))


def _tasks(robot: Robot, settings: BuildSettings) -> list[tuple[str, Callable[..., Chain], tuple]]:
    """The independent pieces of work of a build, each (name, function, arguments)."""
    tasks: list[tuple[str, Callable[..., Chain], tuple]] = []
    rows = _row_ranges(settings.r_grid, robot.head)
    zero = np.zeros(robot.nx)
    for r, band in zip(sorted(settings.r_grid), rows, strict=True):
        if settings.adaptive:
            for sign in (1.0, -1.0):
                tasks.append(
                    (
                        f"adaptive r={r:g} sign={sign:+g}",
                        _adaptive_chain,
                        (robot, r, sign, band, settings),
                    )
                )
        else:
            n = int(settings.p_max // settings.uniform_p_step)
            for i in range(-n, n + 1):
                p = i * settings.uniform_p_step
                half = 0.5 * settings.uniform_p_step
                tasks.append(
                    (
                        f"uniform p={p:g} r={r:g}",
                        _uniform_point,
                        (robot, zero, p, r, (p - half, p + half, *band), "constant", settings),
                    )
                )
    for kind, starts in (
        ("impulse", settings.impulse_velocities),
        ("recovery", settings.recovery_angles),
    ):
        for s in starts:
            x0 = np.zeros(robot.nx)
            if kind == "impulse":
                x0[robot.nq :] = _per_joint(robot, s, "impulse velocity")
            else:
                x0[: robot.nq] = _per_joint(robot, s, "recovery angle")
            tasks.append(
                (
                    f"{kind} {list(s)}",
                    _uniform_point,
                    (robot, x0, 0.0, 0.0, (0.0, 0.0, 0.0, robot.head), kind, settings),
                )
            )
    return tasks


def _per_joint(robot: Robot, values: tuple[float, ...], what: str) -> np.ndarray:
    """(nq,) one value per joint: as given, or two values for the first and the last joint.

    Two values (ankle, hip) fit any chain: the joints between them get zero, so the
    default instantaneous pushes of the two-link robot serve the three-link human.
    """
    v = np.asarray(values, dtype=float)
    if v.shape == (robot.nq,):
        return v
    if v.shape == (2,):
        out = np.zeros(robot.nq)
        out[0], out[-1] = v
        return out
    raise ValueError(
        f"a {what} needs {robot.nq} values (or 2: the first and the last joint), got {len(v)}."
    )


def _expected_cost(task: tuple[str, Callable[..., Chain], tuple]) -> tuple[int, float, float]:
    """Sort key submitting the longest tasks first, so that a pool ends on short ones.

    Adaptive chains before single points; among them the higher push location
    and the forward direction first (the head row's forward chain holds the most
    trajectories: 11 of 37 in the default library, at about 60 optimisations).
    """
    _, fn, args = task
    if fn is _adaptive_chain:
        _, r, sign, _, _ = args
        return 0, -r, -sign
    return 1, 0.0, 0.0


def _run_task(fn: Callable[..., Chain], args: tuple) -> Chain:
    return fn(*args)


def _checkpoint(folder: Path, name: str) -> Path:
    return folder / (hashlib.sha256(name.encode()).hexdigest()[:16] + ".npz")


def _write_chain(path: Path, chain: Chain) -> None:
    """Write one finished task atomically."""
    arrays: dict[str, np.ndarray] = {
        "meta": np.array(
            json.dumps(
                {
                    "name": chain.name,
                    "kind": chain.kind,
                    "pushes": chain.pushes,
                    "regions": chain.regions,
                    "costs": chain.costs,
                    "solves": chain.solves,
                    "infeasible_at": None
                    if math.isnan(chain.infeasible_at)
                    else chain.infeasible_at,
                }
            )
        )
    }
    for i, (xs, us, K) in enumerate(chain.trajectories):
        arrays[f"xs{i}"], arrays[f"us{i}"], arrays[f"K{i}"] = xs, us, K
    with atomic_write(path) as f:
        np.savez(f, **arrays)


def _read_chain(path: Path) -> Chain:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        n = len(meta["pushes"])
        trajs = [(data[f"xs{i}"], data[f"us{i}"], data[f"K{i}"]) for i in range(n)]
    chain = Chain(meta["name"], meta["kind"], trajs)
    chain.pushes = [tuple(p) for p in meta["pushes"]]
    chain.regions = [tuple(r) for r in meta["regions"]]
    chain.costs = list(meta["costs"])
    chain.solves = meta["solves"]
    chain.infeasible_at = math.nan if meta["infeasible_at"] is None else meta["infeasible_at"]
    return chain


def build_library(
    robot: Robot,
    settings: BuildSettings | None = None,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    work_dir: Path | None = None,
    progress: Callable[[int, int, Chain], None] | None = None,
) -> TrajectoryLibrary:
    """Build a library: every task on an executor, checkpointed, then assembled.

    Args:
        robot: The model.
        settings: What to build (default: :class:`BuildSettings`).
        workers: Local worker processes (1: in this process).
        scheduler: Address of a Dask scheduler (``tcp://host:port``); overrides workers.
        work_dir: Checkpoint folder (default: a folder under the cache keyed by the
            settings); finished tasks found there are not run again.
        progress: Called as ``progress(done, total, chain)`` after each task.

    Returns:
        The library, its settings and per-chain statistics in ``library.settings``.
    """
    from .store import cache_dir

    settings = settings or BuildSettings()
    key = settings.key(robot)
    folder = Path(work_dir) if work_dir else cache_dir() / f"build-{key[:16]}"
    folder.mkdir(parents=True, exist_ok=True)
    tasks = _tasks(robot, settings)
    chains: dict[str, Chain] = {}
    todo = []
    for name, fn, args in tasks:
        path = _checkpoint(folder, name)
        if path.is_file():
            try:
                chains[name] = _read_chain(path)
                continue
            except (OSError, ValueError, KeyError) as err:
                log.warning("checkpoint %s unreadable (%s): running it again", path.name, err)
        todo.append((name, fn, args))
    done = len(chains)
    if done:
        log.info("resuming: %d of %d tasks already done in %s", done, len(tasks), folder)
    todo.sort(key=_expected_cost)
    t0 = time.perf_counter()
    with _executor(workers, scheduler) as pool:
        futures = {pool.submit(_run_task, fn, args): name for name, fn, args in todo}
        for fut in cf.as_completed(futures):
            name = futures[fut]
            chain = fut.result()
            _write_chain(_checkpoint(folder, name), chain)
            chains[name] = chain
            done += 1
            log.info(
                "[%d/%d] %s: %d trajectories, %d solves (%.1f s)",
                done,
                len(tasks),
                chain.name,
                len(chain.trajectories),
                chain.solves,
                time.perf_counter() - t0,
            )
            if progress:
                progress(done, len(tasks), chain)
    return _assemble(robot, settings, [chains[name] for name, _, _ in tasks])


class _InProcess(cf.Executor):
    """An executor that runs each task at once, in this process."""

    def submit(self, fn: Callable, /, *args: object, **kwargs: object) -> cf.Future:  # type: ignore[override]
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as err:  # handed to the caller through the future
            fut.set_exception(err)
        return fut


@contextlib.contextmanager
def _executor(workers: int, scheduler: str | None) -> Iterator[cf.Executor]:
    """A Dask cluster's executor, a local process pool, or this process; closed after use."""
    if scheduler:
        from distributed import Client

        with Client(scheduler) as client:
            yield client.get_executor()
    elif workers > 1:
        with cf.ProcessPoolExecutor(max_workers=workers) as pool:
            yield pool
    else:
        yield _InProcess()


def _assemble(robot: Robot, settings: BuildSettings, chains: list[Chain]) -> TrajectoryLibrary:
    """One library from the chains; impulse and recovery trajectories share the zero-push cell."""
    trajs, pushes, regions, kinds, costs = [], [], [], [], []
    zero_lo, zero_hi = -math.inf, math.inf
    for chain in chains:
        if chain.kind == "constant" and chain.pushes and chain.pushes[0][0] == 0.0:
            lo, hi = chain.regions[0][:2]
            if hi > 0:
                zero_hi = min(zero_hi, hi)
            if lo < 0:
                zero_lo = max(zero_lo, lo)
    zero_lo = -settings.p_tol if not math.isfinite(zero_lo) else zero_lo
    zero_hi = settings.p_tol if not math.isfinite(zero_hi) else zero_hi
    stats = []
    for chain in chains:
        for traj, push, region, cost in zip(
            chain.trajectories, chain.pushes, chain.regions, chain.costs, strict=True
        ):
            if chain.kind != "constant":
                region = (zero_lo, zero_hi, 0.0, robot.head)
            trajs.append(traj)
            pushes.append(push)
            regions.append(region)
            kinds.append(chain.kind)
            costs.append(cost)
        stats.append(
            {
                "name": chain.name,
                "trajectories": len(chain.trajectories),
                "solves": chain.solves,
                "infeasible_at": None if math.isnan(chain.infeasible_at) else chain.infeasible_at,
            }
        )
    meta = {"build": settings.record(), "chains": stats}
    return TrajectoryLibrary.from_trajectories(
        robot, trajs, np.array(pushes), np.array(regions), kinds, np.array(costs), meta
    )
