"""Rerun recording: read the .rrd back and find every signal, one row per step."""

import time

import numpy as np
import pytest
from rerun.chunk import RrdReader

import rt_balance as rb
from rt_balance.controllers import BalanceController, LqrGainScheduling
from rt_balance.cost import Cost, lqr
from rt_balance.library.store import TrajectoryLibrary
from rt_balance.loop import quiet_gc, run
from rt_balance.plant import PushProfile, ReplayBackend, SimulatedRobot
from rt_balance.recording import (
    FIGURE_ENTITIES,
    Recording,
    RecordingError,
    scalar_entities,
)

ROBOT = rb.Robot.paper()
STEPS = 130


def read(path):
    """entity path -> (steps, sim_time [s], values) of its non-static rows, and the static names."""
    rows, names = {}, {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        path_ = chunk.entity_path.lstrip("/")
        cols = batch.schema.names
        if chunk.is_static:
            if "SeriesLines:names" in cols:
                names[path_] = batch.column("SeriesLines:names").to_pylist()[0]
            continue
        steps = batch.column("step").to_pylist()
        sim_time = (
            batch.column("sim_time").to_pylist() if "sim_time" in cols else [None] * len(steps)
        )
        value_col = [c for c in cols if c not in ("rerun.controls.RowId", "step", "sim_time")]
        values = {c: batch.column(c).to_pylist() for c in value_col}
        entry = rows.setdefault(path_, {"step": [], "sim_time": [], "values": {}})
        entry["step"] += steps
        entry["sim_time"] += sim_time
        for c, v in values.items():
            entry["values"].setdefault(c, []).extend(v)
    return rows, names


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    sim = SimulatedRobot(ROBOT, PushProfile.constant(20.0, ROBOT.head), seed=2)
    ctrl = LqrGainScheduling(ROBOT, use_truth=True)
    truths, commands = [], []

    class Spy:
        """Records what the loop hands the recorder, and forwards it."""

        def __init__(self):
            self.rec = Recording(ROBOT, path, info="test run", chunk=50)

        def log_step(self, info, truth, t, cycle_time, slack):
            truths.append(truth.x.copy())
            commands.append(info.u.copy())
            self.rec.log_step(info, truth, t, cycle_time, slack)

        def close(self):
            return self.rec.close()

    summary = run(sim, ctrl, STEPS, robot=ROBOT, recorder=Spy())
    assert summary.balanced and summary.recording == path
    return read(path), np.array(truths), np.array(commands), path


def test_every_signal_has_one_row_per_step(recorded):
    (rows, names), _, _, path = recorded
    blueprints = RrdReader(str(path)).blueprints()
    assert [b.application_id for b in blueprints] == ["rt_balance"]
    expected = [*scalar_entities(ROBOT), *FIGURE_ENTITIES]
    assert not set(expected) - set(rows), f"missing {set(expected) - set(rows)}"
    for path in expected:
        steps = sorted(rows[path]["step"])
        assert steps == list(range(STEPS)), path
        times = sorted(t.total_seconds() for t in rows[path]["sim_time"])
        assert np.allclose(times, np.arange(STEPS) * ROBOT.T), path
    for path, series in scalar_entities(ROBOT).items():
        assert names[path] == series
        widths = {len(v) for v in rows[path]["values"]["Scalars:scalars"]}
        assert widths == {len(series)}, path


def _ordered(entry):
    order = np.argsort(entry["step"])
    return np.array(entry["values"]["Scalars:scalars"], dtype=float)[order]


def test_recorded_values_are_the_steps_signals(recorded):
    (rows, _), truths, commands, _ = recorded
    nq = ROBOT.nq
    assert np.allclose(_ordered(rows["angles/true"]), truths[:, :nq])
    assert np.allclose(_ordered(rows["velocities/true"]), truths[:, nq:])
    assert np.allclose(_ordered(rows["torques/applied"]), commands)
    assert np.allclose(_ordered(rows["push/true"]), 20.0)
    assert np.allclose(_ordered(rows["push/estimate"]), 20.0)  # the truth, as given
    cop = _ordered(rows["cop/true"])[:, 0]
    expected = [ROBOT.cop(x, u, 20.0, ROBOT.head) for x, u in zip(truths, commands, strict=True)]
    assert np.allclose(cop, expected)
    assert np.all(_ordered(rows["qp/status"])[:, 0] == 0)  # solved every step
    assert np.all(np.isfinite(_ordered(rows["timing/compute"])))


def test_stick_figure_and_push_arrow(recorded):
    (rows, _), truths, _, _ = recorded
    order = np.argsort(rows["robot/body"]["step"])
    strips = [rows["robot/body"]["values"]["LineStrips3D:strips"][i] for i in order]
    last = np.array(strips[-1][0])
    pts = ROBOT.points(truths[-1][: ROBOT.nq])
    assert np.allclose(last[-1], [pts["head"][0], 0.0, pts["head"][1]], atol=1e-6)
    assert np.allclose(last[0], [0.0, 0.0, 0.0])
    order = np.argsort(rows["robot/push"]["step"])
    vectors = np.array(rows["robot/push"]["values"]["Arrows3D:vectors"]).reshape(-1, 3)[order]
    origins = np.array(rows["robot/push"]["values"]["Arrows3D:origins"]).reshape(-1, 3)[order]
    assert np.allclose(vectors[:, 0], 0.2)  # 20 N at 1 cm per newton, pointing forward
    tip = origins[-1] + vectors[-1]
    assert np.allclose(tip[::2], ROBOT.push_point(truths[-1][: ROBOT.nq], ROBOT.head), atol=1e-6)


def log_step_times(path, steps, chunk=1000):
    """Wall and thread CPU times [s] of each ``log_step`` of a closed-loop run, in quiet_gc."""
    sim = SimulatedRobot(ROBOT, PushProfile.constant(10.0, ROBOT.head))
    ctrl = LqrGainScheduling(ROBOT, use_truth=True)
    rec = Recording(ROBOT, path, chunk=chunk)
    z = sim.reset()
    wall, cpu = [], []
    with quiet_gc():
        for k in range(steps):
            u = ctrl.step(z, sim.truth)
            c0, t0 = time.thread_time(), time.perf_counter()
            rec.log_step(ctrl.last, sim.truth, k * ROBOT.T)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            z = sim.apply(u)
    rec.close()
    assert rec.rows == steps
    return np.array(wall), np.array(cpu)


def test_logging_a_step_is_cheap(tmp_path):
    wall, _ = log_step_times(tmp_path / "cheap.rrd", 300, chunk=100)
    # Guard with headroom: the goal is a whole step with recording p99 <= 2 ms.
    assert np.median(wall) < 1e-3


def test_recording_spreads_each_chunk_over_the_steps(tmp_path):
    """Guard: no step pays for a whole chunk (the goal: step with recording p99 <= 2 ms).

    2100 steps with the default chunk of 1000 cross two chunk ends; the p99 and
    the worst of the thread's CPU time per ``log_step`` are guarded (CPU time:
    the other jobs on this shared machine do not count).
    """
    _, cpu = log_step_times(tmp_path / "chunks.rrd", 2100)
    assert np.percentile(cpu, 99) < 1.5e-3
    assert max(cpu) < 10e-3


def test_unwritable_or_wrong_paths_are_refused(tmp_path):
    with pytest.raises(RecordingError, match="cannot write"):
        Recording(ROBOT, "/proc/no/such/run.rrd")
    with pytest.raises(RecordingError, match=r"\.rrd"):
        Recording(ROBOT, tmp_path / "run.txt")
    rec = Recording(ROBOT, tmp_path / "closed.rrd")
    rec.close()
    with pytest.raises(RecordingError, match="closed"):
        rec.log_step(None, None, 0.0)


def test_a_replayed_log_records_without_a_truth(tmp_path):
    sim = SimulatedRobot(ROBOT, PushProfile.constant(10.0, ROBOT.head), seed=4)
    ctrl = LqrGainScheduling(ROBOT, use_truth=True)
    zs = [sim.reset()]
    for _ in range(59):
        zs.append(sim.apply(ctrl.step(zs[-1], sim.truth)))
    replay = ReplayBackend(np.array(zs))
    path = tmp_path / "replay.rrd"
    # The library controller with the EKF on a one-trajectory library: the LQR at rest.
    law = lqr(ROBOT, ROBOT.equilibrium(0.0, ROBOT.head), Cost.paper(ROBOT))
    xs, us, gains = np.zeros((31, ROBOT.nx)), np.zeros((30, ROBOT.nu)), np.tile(law.K, (30, 1, 1))
    library = TrajectoryLibrary.from_trajectories(
        ROBOT, [(xs, us, gains)], [(0.0, ROBOT.head)], [(-100.0, 100.0, 0.0, ROBOT.head)]
    )
    ctrl = BalanceController(ROBOT, library)
    summary = run(replay, ctrl, 100, robot=ROBOT, recorder=Recording(ROBOT, path))
    assert summary.steps == 59 and np.isnan(summary.cost) and np.isnan(summary.p_true)
    rows, _ = read(path)
    assert sorted(rows["angles/estimate"]["step"]) == list(range(59))
    assert np.all(np.isnan(_ordered(rows["angles/true"])))
    assert np.allclose(_ordered(rows["angles/measured"]), np.array(zs)[:59, : ROBOT.nq])
    assert len(replay.commands) == 59
