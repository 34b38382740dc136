"""Rerun recording of a run: every signal of every step, and a blueprint of the paper's figures.

Timelines: ``step`` (sequence, the control step k) and ``sim_time`` (duration,
k T seconds). Every entity below has exactly one row per step (``nan`` where a
signal does not exist, such as the truth of a replayed log). Stable entity paths
(``n`` the robot's sizes; angles and velocities in joint order):

=========================== ======== =====================================================
path                        values   meaning
=========================== ======== =====================================================
angles/true                 nq       true joint angles [rad]
angles/estimate             nq       EKF estimate x_hat [rad]
angles/reference            nq       library (or LQR) reference x_bar [rad]
angles/measured             nq       measured angles, z[:nq] [rad]
velocities/true             nv       true joint velocities [rad/s]
velocities/estimate         nv       estimate [rad/s]
velocities/reference        nv       reference [rad/s]
torques/applied             nu       command u sent to the robot [N m]
torques/desired             nu       u_des of eq. (7), before the QP [N m]
torques/reference           nu       u_bar [N m]
push/true, push/estimate    1        push p, p_hat [N]
push_location/true          1        push location r [m]
push_location/estimate      1        r_hat [m]
measurement/force           2        measured ankle force (f_x, f_z) [N]
estimate/covariance         nx + 2   diagonal of the EKF covariance P(k|k)
estimate/nis                1        normalised innovation squared
estimate/force_bias         1        the estimated offset of the measured f_z [N]
estimate/faults             3        components dropped, components gated, re-initialised (0/1)
library/choice              2        trajectory index, knot index (-1: none)
qp/active                   limits   1 where the command sits on a limit (names logged static)
qp/status                   2        status code (see :data:`QP_STATUS`), fallback (0/1)
cop/true                    1        centre of pressure of the true state and command [m]
cop/estimate                1        centre of pressure at the estimate [m]
timing/compute              1        controller step time [ms]
timing/cycle                1        previous whole cycle, with the recording [ms]
timing/slack                1        slack to the deadline [ms] (nan on the simulated clock)
robot/body                  strip    stick figure of the true posture (estimate if no truth)
robot/push                  arrow    the true push, ending at its point (1 cm per N)
robot/foot                  strip    the sole (static)
=========================== ======== =====================================================

Recording stays cheap for the loop: :meth:`Recording.log_step` writes into
preallocated arrays; every ``chunk`` steps the rows are copied aside, and each
later step turns one entity's rows into columns and sends them with
``rr.send_columns`` (so no step pays for a whole chunk: building them all at once
took about 10 ms, building the stick figure from a list of strips alone 10 to
30 ms, from one (n, nq + 1, 3) array 0.3 ms); :meth:`Recording.close` sends
the rest.
"""

from __future__ import annotations

import functools
import logging
import math
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.blueprint as rrb

from rt_balance.controllers import StepInfo
from rt_balance.plant import Truth
from rt_balance.robot import Robot
from rt_balance.torque_qp import limit_names

__all__ = [
    "FIGURE_ENTITIES",
    "QP_STATUS",
    "Recording",
    "RecordingError",
    "blueprint",
    "default_path",
    "scalar_entities",
]

log = logging.getLogger(__name__)

QP_STATUS = (
    "solved",
    "max_iter",
    "primal_infeasible",
    "dual_infeasible",
    "non_finite",
    "violated",
    "bad_input",
    "end_infeasible",
    "infeasible",
    "joint_infeasible",
)
"""QP status codes logged under ``qp/status`` (index in this tuple)."""

PUSH_ARROW_SCALE = 0.01
"""Length of the push arrow per newton [m/N]."""


class RecordingError(ValueError):
    """A recording that cannot be written, with the reason in one sentence."""


def _scalar_entities(robot: Robot) -> dict[str, list[str]]:
    """Scalar entity path -> series names, in logging order."""
    q = robot.joint_names
    return {
        "angles/true": [f"{j} (true)" for j in q],
        "angles/estimate": [f"{j} (estimate)" for j in q],
        "angles/reference": [f"{j} (library)" for j in q],
        "angles/measured": [f"{j} (measured)" for j in q],
        "velocities/true": [f"{j} (true)" for j in q],
        "velocities/estimate": [f"{j} (estimate)" for j in q],
        "velocities/reference": [f"{j} (library)" for j in q],
        "torques/applied": [f"{j} (applied)" for j in q],
        "torques/desired": [f"{j} (desired)" for j in q],
        "torques/reference": [f"{j} (library)" for j in q],
        "push/true": ["p (true)"],
        "push/estimate": ["p (estimate)"],
        "push_location/true": ["r (true)"],
        "push_location/estimate": ["r (estimate)"],
        "measurement/force": ["f_x", "f_z"],
        "estimate/covariance": [
            *(f"var {j}" for j in q),
            *(f"var v_{j}" for j in q),
            "var p",
            "var r",
        ],
        "estimate/nis": ["nis"],
        "estimate/force_bias": ["f_z offset"],
        "estimate/faults": ["dropped", "gated", "reinitialised"],
        "library/choice": ["trajectory", "knot"],
        "qp/active": list(limit_names(robot)),
        "qp/status": ["status", "fallback"],
        "cop/true": ["CoP (true)"],
        "cop/estimate": ["CoP (estimate)"],
        "timing/compute": ["compute [ms]"],
        "timing/cycle": ["cycle [ms]"],
        "timing/slack": ["slack [ms]"],
    }


FIGURE_ENTITIES = ("robot/body", "robot/push")
"""The per-step entities of the stick figure; the scalar ones are :func:`scalar_entities`."""


def scalar_entities(robot: Robot) -> dict[str, list[str]]:
    """The scalar entity paths of the module docstring with their series names."""
    return _scalar_entities(robot)


def default_path(name: str = "run") -> Path:
    """``logs/<name>.rrd`` under the working directory."""
    return Path("logs") / f"{name}.rrd"


def blueprint() -> rrb.Blueprint:
    """The paper's figures (angles, velocities, torques, push estimates) beside the stick figure."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="robot", origin="robot"),
            rrb.Grid(
                rrb.TimeSeriesView(name="joint angles [rad] (Figs. 6, 10, 13)", origin="angles"),
                rrb.TimeSeriesView(
                    name="joint velocities [rad/s] (Figs. 7, 11, 14)", origin="velocities"
                ),
                rrb.TimeSeriesView(name="joint torques [N m] (Figs. 5, 9, 15)", origin="torques"),
                rrb.TimeSeriesView(name="push size [N] (Figs. 8, 12, 16)", origin="push"),
                rrb.TimeSeriesView(name="push location [m]", origin="push_location"),
                rrb.TimeSeriesView(name="centre of pressure [m]", origin="cop"),
            ),
            column_shares=[1, 2],
        ),
        collapse_panels=True,
    )


def _strips(body: np.ndarray, points: int) -> rr.ComponentColumnList:
    """One line strip per row of ``body`` (n, points * 3), as columns of one strip a row."""
    n = body.shape[0]
    return rr.LineStrips3D.columns(strips=body.reshape(n, points, 3)).partition([1] * n)


def _warm_up() -> None:
    """Build (not send) one column of each kind the recording sends.

    rerun sets itself up on first use (a time column took 12 ms the first time,
    0.1 ms after): done here, that lands before the loop, not on a step.
    """
    rr.TimeColumn("step", sequence=np.zeros(1, dtype=np.int64))
    rr.TimeColumn("sim_time", duration=np.zeros(1))
    rr.Scalars.columns(scalars=np.zeros((1, 1)))
    rr.Arrows3D.columns(origins=np.zeros((1, 3)), vectors=np.zeros((1, 3)))
    _strips(np.zeros((1, 3)), 1)


class Recording:
    """A rerun recording of one run, written to an ``.rrd`` file.

    Args:
        robot: The model (sizes, names, stick figure).
        path: The ``.rrd`` file (its folder is created).
        info: Text shown in the recording (controller, push, ...), logged static.
        chunk: Steps buffered between two ``send_columns``.

    Raises:
        RecordingError: The file cannot be written.
    """

    def __init__(self, robot: Robot, path: str | Path, info: str = "", chunk: int = 1000) -> None:
        self.robot = robot
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise RecordingError(f"a recording must be an .rrd file, not {self.path}.")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb"):
                pass
        except OSError as err:
            raise RecordingError(
                f"cannot write the recording {self.path}: {err.strerror or err}."
            ) from err
        self.chunk = max(int(chunk), 1)
        self._series = scalar_entities(robot)
        self._rec = rr.RecordingStream("rt_balance", recording_id=str(uuid.uuid4()))
        self._rec.save(str(self.path), default_blueprint=blueprint())
        self._static(info)
        _warm_up()
        nq, nu, nx = robot.nq, robot.nu, robot.nx
        n = self.chunk
        self._width = {
            "k": 1,
            "t": 1,
            "x": nx,
            "x_hat": nx,
            "x_bar": nx,
            "z": nq + 2,
            "u": nu,
            "u_des": nu,
            "u_bar": nu,
            "push": 2,
            "push_hat": 2,
            "P_diag": nx + 2,
            "nis": 1,
            "force_bias": 1,
            "faults": 3,
            "choice": 2,
            "active": len(self._series["qp/active"]),
            "status": 2,
            "timing": 3,
            "cop": 2,
            "body": (nq + 1) * 3,
            "arrow": 6,
        }
        self._buf = {name: np.full((n, w), math.nan) for name, w in self._width.items()}
        self._fill = 0
        self.rows = 0
        self._closed = False
        self._active_names = self._series["qp/active"]
        self._r_max = float(robot.lengths[robot.push_link])
        self._head = robot.head
        self._queue: list[tuple[str, Callable[[], rr.ComponentColumnList]]] = []
        self._indexes: list[rr.TimeColumn] = []

    def _static(self, info: str) -> None:
        rec = self._rec
        for path, names in self._series.items():
            rec.log(path, rr.SeriesLines(names=names), static=True)
        foot = self.robot.foot
        h = -foot.ankle_height
        rec.log(
            "robot/foot",
            rr.LineStrips3D([[[foot.heel, 0.0, h], [foot.toe, 0.0, h]]], colors=[[90, 90, 90]]),
            static=True,
        )
        rec.log("robot", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("run/info", rr.TextDocument(info or "rt_balance run"), static=True)

    def log_step(
        self,
        info: StepInfo,
        truth: Truth | None,
        t: float,
        cycle_time: float = math.nan,
        slack: float = math.nan,
    ) -> None:
        """Keep one step: array writes, the CoP and the stick figure (about 0.1 ms).

        When ``chunk`` steps are buffered they are handed to a send queue; each
        later call sends one entity's column (one ``send_columns``, ~0.3 ms), so
        no single step pays for a whole chunk.
        """
        if self._closed:
            raise RecordingError(f"the recording {self.path} is closed.")
        b, i = self._buf, self._fill
        b["k"][i, 0] = info.k
        b["t"][i, 0] = t
        if truth is not None:
            x, p, r = np.asarray(truth.x, dtype=float), float(truth.p), float(truth.r)
            b["x"][i] = x
            b["push"][i] = (p, r)
        else:
            x, p, r = info.x_hat, info.p_hat, info.r_hat
            b["x"][i] = math.nan
            b["push"][i] = math.nan
        b["x_hat"][i] = info.x_hat
        b["x_bar"][i] = info.x_bar
        b["z"][i] = info.z
        b["u"][i] = info.u
        b["u_des"][i] = info.u_des
        b["u_bar"][i] = info.u_bar
        b["push_hat"][i] = (info.p_hat, info.r_hat)
        b["P_diag"][i] = info.P_diag
        b["nis"][i, 0] = info.nis
        b["force_bias"][i, 0] = info.force_bias
        b["faults"][i] = (info.dropped, info.gated, float(info.reinitialised))
        b["choice"][i] = (info.traj, info.knot)
        b["active"][i] = [1.0 if name in info.active else 0.0 for name in self._active_names]
        code = QP_STATUS.index(info.qp_status) if info.qp_status in QP_STATUS else -1
        b["status"][i] = (code, float(info.qp_fallback))
        b["timing"][i] = (info.compute_time * 1e3, cycle_time * 1e3, slack * 1e3)
        b["cop"][i] = (
            self._cop(x, info.u, p, r) if truth is not None else math.nan,
            self._cop(info.x_hat, info.u, info.p_hat, info.r_hat),
        )
        self._figure(i, x, p, r)
        self._fill += 1
        if self._fill == self.chunk:
            self._queue_chunk()
        elif self._queue:
            self._send_one()

    def _cop(self, x: np.ndarray, u: np.ndarray, p: float, r: float) -> float:
        if not math.isfinite(sum(x.tolist()) + sum(u.tolist()) + p + r):
            return math.nan
        try:
            return self.robot.cop(x, u, p, min(max(r, 0.0), self._r_max))
        except ValueError:
            return math.nan

    def _figure(self, i: int, x: np.ndarray, p: float, r: float) -> None:
        """Stick figure (joints and head, x-z plane at y = 0) and the push arrow of row i.

        The points of :meth:`Robot.points` and :meth:`Robot.push_point` from one
        forward kinematics pass (those two make one each, and the centres of mass).
        """
        robot = self.robot
        nq = robot.nq
        q = x[:nq] if math.isfinite(float(x[:nq].sum())) else np.zeros(nq)
        pin.forwardKinematics(robot.model, robot.data, np.asarray(q, dtype=float))
        frames = robot.data.oMi
        body = self._buf["body"][i].reshape(nq + 1, 3)
        for j in range(nq):
            joint = frames[j + 1].translation
            body[j] = (joint[0], 0.0, joint[2])
        top = frames[nq]
        head = top.translation + top.rotation[:, 2] * self._head
        body[nq] = (head[0], 0.0, head[2])
        p = p if math.isfinite(p) else 0.0
        r = min(max(r, 0.0), self._r_max) if math.isfinite(r) else self._r_max
        pushed = frames[robot.push_link + 1]
        c = pushed.translation + r * pushed.rotation[:, 2]
        length = PUSH_ARROW_SCALE * p
        self._buf["arrow"][i] = (c[0] - length, 0.0, c[2], length, 0.0, 0.0)

    def _queue_chunk(self) -> None:
        """Move the buffered rows to the send queue (sending what is still queued first)."""
        while self._queue:
            self._send_one()
        n = self._fill
        if n == 0:
            return
        nq = self.robot.nq
        b = {name: a[:n].copy() for name, a in self._buf.items()}
        steps = b["k"][:, 0].astype(np.int64)
        self._indexes = [
            rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("sim_time", duration=b["t"][:, 0]),
        ]
        scalars = {
            "angles/true": b["x"][:, :nq],
            "angles/estimate": b["x_hat"][:, :nq],
            "angles/reference": b["x_bar"][:, :nq],
            "angles/measured": b["z"][:, :nq],
            "velocities/true": b["x"][:, nq:],
            "velocities/estimate": b["x_hat"][:, nq:],
            "velocities/reference": b["x_bar"][:, nq:],
            "torques/applied": b["u"],
            "torques/desired": b["u_des"],
            "torques/reference": b["u_bar"],
            "push/true": b["push"][:, :1],
            "push/estimate": b["push_hat"][:, :1],
            "push_location/true": b["push"][:, 1:],
            "push_location/estimate": b["push_hat"][:, 1:],
            "measurement/force": b["z"][:, nq:],
            "estimate/covariance": b["P_diag"],
            "estimate/nis": b["nis"],
            "estimate/force_bias": b["force_bias"],
            "estimate/faults": b["faults"],
            "library/choice": b["choice"],
            "qp/active": b["active"],
            "qp/status": b["status"],
            "cop/true": b["cop"][:, :1],
            "cop/estimate": b["cop"][:, 1:],
            "timing/compute": b["timing"][:, :1],
            "timing/cycle": b["timing"][:, 1:2],
            "timing/slack": b["timing"][:, 2:],
        }
        self._queue = [
            (path, functools.partial(rr.Scalars.columns, scalars=np.ascontiguousarray(v)))
            for path, v in scalars.items()
        ]
        self._queue.append(("robot/body", functools.partial(_strips, b["body"], nq + 1)))
        self._queue.append(
            (
                "robot/push",
                functools.partial(
                    rr.Arrows3D.columns, origins=b["arrow"][:, :3], vectors=b["arrow"][:, 3:]
                ),
            )
        )
        self.rows += n
        self._fill = 0

    def _send_one(self) -> None:
        """Build the columns of one queued entity and send them."""
        path, columns = self._queue.pop()
        rr.send_columns(path, indexes=self._indexes, columns=columns(), recording=self._rec)

    def close(self) -> Path:
        """Send what is buffered, finish the file and return its path."""
        if not self._closed:
            self._queue_chunk()
            while self._queue:
                self._send_one()
            self._rec.flush()
            self._rec.disconnect()
            self._closed = True
            log.info("recording of %d steps written to %s", self.rows, self.path)
        return self.path
