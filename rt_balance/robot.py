"""The robot: a planar serial chain standing on a foot, pushed horizontally.

Notation (shared by every module of the package):

* ``q`` (nq,) joint angles [rad], zero upright, positive leaning the body back
  (every joint turns about -y); ``v`` (nv,) joint velocities [rad/s].
* ``x = (q, v)`` (nx = nq + nv,) the state; ``u`` (nu = nv,) joint torques [N m].
* A push is a horizontal world force ``p`` [N] (positive forward, +x) acting on
  link ``push_link`` at distance ``r`` [m] above that link's joint. It stays
  horizontal in the world whatever the posture.
* ``f = (f_x, f_z)`` [N] is the force the foot exerts on the first link at the
  ankle, in the world frame.

The continuous dynamics are Pinocchio's ABA, ``M(q) a + b(q, v) = u + J_c(q)^T F``.
The push enters as the generalised force ``tau_push = J_c(q)^T F`` of the world
force ``F = (p, 0, 0)`` at its point ``c(q, r)``: this is the joint torque that a
Pinocchio external force produces, passed through the torque argument so that
its exact dependence on ``q`` (the force turning with the world, not with the
link) enters the Jacobians.

The discrete step of the paper's eq. (2) is one semi-implicit Euler step of
``T = 0.01 s``::

    v+ = v + T a(q, v, u, p, r)        q+ = q + T v+

the single model shared by the trajectory optimisers, the EKF and the library.
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numba
import numpy as np
import pinocchio as pin
import proxsuite

__all__ = [
    "INTEGRATORS",
    "AnkleForceDerivatives",
    "Equilibrium",
    "Foot",
    "Robot",
    "RobotModelError",
    "StepDerivatives",
    "TrajectoryDerivatives",
]

TIME_STEP = 0.01
"""Control period T [s] of the paper (100 Hz)."""

_AXIS = np.array([0.0, -1.0, 0.0])

_KNOT_CHUNK = 16
"""Knots per bank (one Pinocchio call, :class:`_Bank`) in :meth:`Robot.trajectory_derivatives`."""

_HESSIAN_STEP = 1e-5
"""Central-difference step of :meth:`Robot.ankle_force_hessian` [rad, rad/s]."""

INTEGRATORS = ("euler", "taylor", "taylor_mid", "rk4")
"""The one-step predictions of :meth:`Robot.predict_derivatives`."""


class RobotModelError(ValueError):
    """A robot description that cannot be used, with the reason in one sentence."""


@dataclass(frozen=True)
class Foot:
    """Foot geometry (the paper gives only its length).

    Attributes:
        length: Sole length [m]; the paper's foot is 0.2 m long.
        ankle_x: Horizontal position of the ankle above the sole's centre [m]
            (0: the foot is symmetric about the ankle).
        ankle_height: Height of the ankle above the sole [m] (0: ankle at sole height).

    """

    length: float = 0.2
    ankle_x: float = 0.0
    ankle_height: float = 0.0

    @property
    def heel(self) -> float:
        """Heel position relative to the ankle [m] (negative: behind)."""
        return -0.5 * self.length - self.ankle_x

    @property
    def toe(self) -> float:
        """Toe position relative to the ankle [m]."""
        return 0.5 * self.length - self.ankle_x


@dataclass(frozen=True)
class StepDerivatives:
    """The discrete step ``x+ = f(x, u, p, r)`` and its Jacobians.

    Attributes:
        x_next: (nx,) the next state.
        fx: (nx, nx) df/dx.
        fu: (nx, nu) df/du.
        fp: (nx,) df/dp [per N].
        fr: (nx,) df/dr [per m].

    """

    x_next: np.ndarray
    fx: np.ndarray
    fu: np.ndarray
    fp: np.ndarray
    fr: np.ndarray


@dataclass(frozen=True)
class AnkleForceDerivatives:
    """The ankle force ``f = (f_x, f_z)`` [N] and its Jacobians.

    ``f`` is affine in ``u``: ``f(u) = f + du (u' - u)`` exactly.

    Attributes:
        f: (2,) ankle force [N].
        dx: (2, nx) df/dx.
        du: (2, nu) df/du.
        dp: (2,) df/dp.
        dr: (2,) df/dr.
        a: (nv,) the joint accelerations [rad/s^2] at the point, by ABA.
        minv: (nv, nu) their slope in u, ``M(q)^-1``: ``a(u') = a + minv (u' - u)``
            exactly (at a fixed state and push the accelerations are affine in u).

    """

    f: np.ndarray
    dx: np.ndarray
    du: np.ndarray
    dp: np.ndarray
    dr: np.ndarray
    a: np.ndarray
    minv: np.ndarray


@dataclass(frozen=True)
class TrajectoryDerivatives:
    """The discrete step and the ankle force along a trajectory, with their Jacobians.

    Knot k holds ``f(x_k, u_k, p_k, r_k)`` of eq. (2) and the ankle force at the
    same point; both come from one ABA-derivative evaluation per knot.

    Attributes:
        x_next: (N, nx) the next states.
        fx: (N, nx, nx) df/dx. fu: (N, nx, nu) df/du.
        force: (N, 2) ankle force (f_x, f_z) [N].
        force_x: (N, 2, nx) its Jacobian w.r.t. x. force_u: (N, 2, nu) w.r.t. u.

    """

    x_next: np.ndarray
    fx: np.ndarray
    fu: np.ndarray
    force: np.ndarray
    force_x: np.ndarray
    force_u: np.ndarray


@dataclass(frozen=True)
class Equilibrium:
    """A static posture under a constant push.

    Attributes:
        x: (nx,) the state, zero velocity.
        u: (nu,) the joint torques that hold it [N m] (zero when gravity and the
            push balance inside the joint limits).
        p: Push [N].
        r: Push location [m].

    """

    x: np.ndarray
    u: np.ndarray
    p: float
    r: float


@dataclass
class Robot:
    """A planar serial chain on a foot, with its limits, push and dynamics.

    Build it with :meth:`paper` or :meth:`from_urdf`. One instance keeps one
    Pinocchio ``Data`` (and one per bank size, on its tree of copies, :class:`_Bank`):
    it is not safe to share across threads.

    Attributes:
        model: The Pinocchio model.
        name: Robot name from the URDF.
        urdf_text: The URDF it was built from (hashed into :attr:`model_hash`).
        foot: Foot geometry.
        push_link: Index (0-based, from the ankle) of the link the push acts on.
        T: Time step of the discrete dynamics [s].

    """

    model: pin.Model
    name: str
    urdf_text: str
    foot: Foot = field(default_factory=Foot)
    push_link: int = -1
    T: float = TIME_STEP

    def __post_init__(self) -> None:
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.nv = self.model.nv
        self.nu = self.model.nv
        self.nx = self.nq + self.nv
        self.joint_names = list(self.model.names[1:])
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.v_max = self.model.velocityLimit.copy()
        self.u_max = self.model.effortLimit.copy()
        self.g = -float(self.model.gravity.linear[2])
        self.total_mass = float(sum(inertia.mass for inertia in self.model.inertias))
        self.lengths = self._link_lengths()
        self.link_names = [self.model.frames[self._link_frame(j)].name for j in range(self.nq)]
        if self.push_link < 0:
            self.push_link += self.nq
        if not 0 <= self.push_link < self.nq:
            raise RobotModelError(f"push link {self.push_link} is not a link of {self.name}.")
        self._base = self.model.jointPlacements[1].translation[::2].tolist()
        # The kernels' chain: the first joint's (x, z) [m], then every link's length [m].
        self._chain = np.concatenate((self._base, self.lengths)).astype(float)
        # ABA's accelerations as a view into ``data`` (each call overwrites them
        # in place), for the torque QP's compiled code. The filters' banks have
        # their own (_Bank).
        self._ddq = self.data.ddq
        self._banks: dict[int, _Bank] = {}
        self._r_limit = float(self.lengths[self.push_link]) + 1e-12
        # Each link's mass-weighted segment (x, z) [kg m] in its own frame: its mass
        # times its centre of mass, plus the mass of the links above it times its length.
        n = self.nq
        masses = np.array([self.model.inertias[j + 1].mass for j in range(n)])
        self._segments = np.array([self.model.inertias[j + 1].lever[::2] for j in range(n)])
        self._segments *= masses[:, None]
        self._segments[:-1, 1] += np.cumsum(masses[::-1])[::-1][1:] * self.lengths[:-1]
        self._weight = self.total_mass * self.g

    # ------------------------------------------------------------------ building

    @classmethod
    def paper(cls, **kwargs: object) -> Robot:
        """The two-link robot of the paper's Table I (``urdf/two_link.urdf``)."""
        return cls.from_urdf(bundled_urdf("two_link"), **kwargs)

    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        foot: Foot | None = None,
        push_link: int | str = -1,
        T: float = TIME_STEP,
    ) -> Robot:
        """Load a planar chain from a URDF file.

        Args:
            path: URDF file. Its joints must form one serial chain of revolute
                joints about -y, each stacked on its parent's local z axis, with
                a fixed frame named ``head`` at the top of the last link.
            foot: Foot geometry; the paper's 0.2 m symmetric foot by default.
            push_link: The link pushed, by index from the ankle or by name
                (default: the top link, the torso).
            T: Time step [s].

        Raises:
            RobotModelError: The file is missing, unreadable or not such a chain.

        """
        path = Path(path)
        if not path.is_file():
            raise RobotModelError(f"URDF file not found: {path}.")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise RobotModelError(f"URDF file {path} could not be read: {err}.") from err
        return cls.from_text(text, foot, push_link, T, where=f"URDF file {path}")

    @classmethod
    def from_text(
        cls,
        text: str,
        foot: Foot | None = None,
        push_link: int | str = -1,
        T: float = TIME_STEP,
        where: str = "the URDF",
    ) -> Robot:
        """Build from URDF text; the arguments are those of :meth:`from_urdf`.

        Raises:
            RobotModelError: The text is not a URDF of the expected chain.
        """
        try:
            model = pin.buildModelFromXML(text)
        except (ValueError, RuntimeError) as err:
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise RobotModelError(f"{where} could not be parsed: {reason}.") from err
        _check_chain(model, where)
        if isinstance(push_link, str):
            names = [model.frames[f].name for f in _body_frames(model)]
            if push_link not in names:
                raise RobotModelError(f"push link '{push_link}' is not one of {names}.")
            push_link = names.index(push_link)
        return cls(model, model.name, text, foot or Foot(), int(push_link), float(T))

    def __reduce__(self) -> tuple:
        """Pickle as the URDF text and settings (for process pools and Dask workers)."""
        return (Robot.from_text, (self.urdf_text, self.foot, self.push_link, self.T))

    def _link_frame(self, j: int) -> int:
        return _body_frames(self.model)[j]

    def _link_lengths(self) -> np.ndarray:
        """Length of each link [m]: to the next joint, the last one to ``head``."""
        lengths = [self.model.jointPlacements[j + 2].translation[2] for j in range(self.nq - 1)]
        head = self.model.frames[self.model.getFrameId("head")]
        lengths.append(head.placement.translation[2])
        return np.array(lengths)

    @property
    def head(self) -> float:
        """Push location of the head on the top link [m]."""
        return float(self.lengths[-1])

    @property
    def model_hash(self) -> str:
        """SHA-256 of everything that shapes the dynamics (URDF, foot, push link, T)."""
        key = f"{self.urdf_text}|{self.foot}|{self.push_link}|{self.T!r}".encode()
        return hashlib.sha256(key).hexdigest()

    # ---------------------------------------------------------------- validation

    def check_push(self, p: float, r: float) -> None:
        """Raise ``ValueError`` unless the push is finite and on the pushed link."""
        if not (math.isfinite(p) and math.isfinite(r)):
            raise ValueError(f"push ({p}, {r}) is not finite.")
        length = self.lengths[self.push_link]
        if not 0.0 <= r <= length + 1e-12:
            raise ValueError(
                f"push location r = {r} m is off the {self.link_names[self.push_link]}, "
                f"which spans 0 to {length} m."
            )

    def _check_state(self, x: np.ndarray, u: np.ndarray, p: float, r: float) -> None:
        if x.shape != (self.nx,) or u.shape != (self.nu,):
            raise ValueError(
                f"state must have shape ({self.nx},) and control ({self.nu},), "
                f"got {x.shape} and {u.shape}."
            )
        if not math.isfinite(sum(x.tolist()) + sum(u.tolist())):
            raise ValueError("state or control is not finite.")
        self.check_push(p, r)

    # ---------------------------------------------------------------- kinematics

    def _push_terms(self, q: np.ndarray, p: float, r: float) -> tuple[np.ndarray, np.ndarray]:
        """Generalised force of the push and its derivatives, by planar kinematics.

        With absolute link angles ``phi_j = q_0 + ... + q_j`` and joint ``i`` at
        ``o_i``, the push point is ``c = o_k + r (-sin phi_k, cos phi_k)`` on link
        ``k``. For a joint ``i <= k`` (rotation about -y)::

            dc_x/dq_i = o_iz - c_z          tau_push = p dc_x/dq
            d tau_i/dq_j = p (o_max(i,j),x - c_x)      d tau_i/dr = -p cos phi_k

        Compiled (:func:`_push_kernel`): for a handful of joints the interpreter's
        overhead is most of the cost.

        Returns:
            tau: (nq,) ``J_c^T F`` [N m];
            w: (nq, nq + 2) ``[d tau/dq | d tau/dp | d tau/dr]``.

        """
        n = self.nq
        tau, w = np.empty(n), np.empty((n, n + 2))
        _push_kernel(q, float(p), float(r), self._chain, self.push_link, tau, w)
        return tau, w

    def _push_torque(self, q: np.ndarray, p: float, r: float) -> np.ndarray:
        """Generalised force ``J_c^T F`` (nq,) [N m] of the push alone (see :meth:`_push_terms`).

        Only the joints' heights enter, ``tau_i = p (o_iz - c_z)``: the cheap
        version for a rollout, which needs no derivative.
        """
        tau = np.empty(self.nq)
        _push_torque_kernel(q, float(p), float(r), self._chain, self.push_link, tau)
        return tau

    def _push_point(self, q: np.ndarray, r: float) -> np.ndarray:
        """World position (x, z) [m] of the push point at ``r`` on the pushed link."""
        pin.forwardKinematics(self.model, self.data, q)
        top = self.data.oMi[self.push_link + 1]
        return (top.translation + r * top.rotation[:, 2])[::2].copy()

    def points(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Points for drawing, each (x, z) [m]: every joint, the head, each link's CoM.

        Keys are the joint names, ``"head"`` and ``"com_<link>"``.
        """
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        out: dict[str, np.ndarray] = {}
        for i, name in enumerate(self.joint_names, start=1):
            out[name] = self.data.oMi[i].translation[::2].copy()
        top = self.data.oMi[self.nq]
        out["head"] = (top.translation + top.rotation[:, 2] * self.head)[::2].copy()
        for i, link in enumerate(self.link_names, start=1):
            lever = self.model.inertias[i].lever
            out[f"com_{link}"] = self.data.oMi[i].act(lever)[::2].copy()
        return out

    def push_point(self, q: np.ndarray, r: float) -> np.ndarray:
        """World position (x, z) [m] of the push point at ``r`` on the pushed link."""
        return self._push_point(np.asarray(q, dtype=float), r)

    # ------------------------------------------------------------------ dynamics

    def acceleration(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> np.ndarray:
        """Joint accelerations (nv,) [rad/s^2] by ABA."""
        self._check_state(x, u, p, r)
        q, v = x[: self.nq], x[self.nq :]
        tau = u + self._push_terms(q, p, r)[0] if p else u
        return pin.aba(self.model, self.data, q, v, tau).copy()

    def step(self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0) -> np.ndarray:
        """Discrete dynamics of eq. (2): one semi-implicit Euler step of T. Returns (nx,)."""
        a = self.acceleration(x, u, p, r)
        v = x[self.nq :] + self.T * a
        return np.concatenate((x[: self.nq] + self.T * v, v))

    def _accel_derivatives(
        self, x: np.ndarray, u: np.ndarray, p: float, r: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Accelerations and all their Jacobians.

        Returns:
            a: (nv,) accelerations [rad/s^2];
            jac: (nv, nx + nu + 2) ``[da/dq | da/dv | da/du | da/dp | da/dr]``,
            where the push adds ``Minv d tau_push/d(q, p, r)`` to Pinocchio's terms.

        """
        nq = self.nq
        q = x[:nq]
        tau_p, w = self._push_terms(q, p, r)
        tau_p += u
        a_q, a_v, minv = pin.computeABADerivatives(self.model, self.data, q, x[nq:], tau_p)
        jac = np.empty((nq, self.nx + self.nu + 2))
        _accel_jacobian_kernel(a_q, a_v, minv, w, jac)
        return self.data.ddq.copy(), jac

    def step_derivatives(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> StepDerivatives:
        """The discrete step and its analytic Jacobians w.r.t. x, u, p and r.

        From the semi-implicit Euler step, with ``a_*`` the ABA derivatives::

            dv+/d. = T a_.  (+ I for v)       dq+/d. = dq/d. + T dv+/d.
        """
        self._check_state(x, u, p, r)
        x_next, jac = np.empty(self.nx), np.empty((self.nx, self.nx + self.nu + 2))
        self._step_into(x, u, p, r, "euler", x_next, jac)
        return self._step_record(x_next, jac)

    def _step_record(self, x_next: np.ndarray, jac: np.ndarray) -> StepDerivatives:
        """The :class:`StepDerivatives` of ``x_next`` (nx,) and ``jac`` (nx, nx + nu + 2)."""
        nx, nu = self.nx, self.nu
        return StepDerivatives(
            x_next, jac[:, :nx], jac[:, nx : nx + nu], jac[:, nx + nu], jac[:, nx + nu + 1]
        )

    def _step_into(
        self,
        x: np.ndarray,
        u: np.ndarray,
        p: float,
        r: float,
        integrator: str,
        x_next: np.ndarray,
        jac: np.ndarray,
    ) -> None:
        """The next state (by one of :data:`INTEGRATORS`) and the Euler step's Jacobians, unchecked.

        Into ``x_next`` (nx,) and ``jac`` (nx, nx + nu + 2) ``[fx | fu | fp | fr]``.
        """
        a, jac_a = self._accel_derivatives(x, u, p, r)
        _euler_jacobian_kernel(jac_a, self.T, jac)
        if integrator == "euler":
            _euler_state_kernel(x, a, self.T, x_next)
            return
        if integrator == "taylor":
            _taylor_state_kernel(x, a, jac_a, self.T, x_next)
            return
        nq, h = self.nq, self.T
        model, data = self.model, self.data
        p, r = float(p), float(r)
        if integrator == "taylor_mid":
            rate, s, tau = np.empty(self.nx), np.empty(self.nx), np.empty(nq)
            _mid_point_kernel(x, a, jac_a, h, u, p, r, self._chain, self.push_link, rate, s, tau)
            _snap_step_kernel(x, rate, pin.aba(model, data, s[:nq], s[nq:], tau), h, x_next)
            return
        rates = np.empty((4, self.nx))
        rates[0, :nq] = x[nq:]
        rates[0, nq:] = a
        s, tau = np.empty(self.nx), np.empty(nq)
        for i, c in enumerate((0.5 * h, 0.5 * h, h)):
            _rk4_stage_kernel(x, rates[i], c, u, p, r, self._chain, self.push_link, s, tau)
            rates[i + 1, :nq] = s[nq:]
            rates[i + 1, nq:] = pin.aba(model, data, s[:nq], s[nq:], tau)
        _rk4_sum_kernel(x, rates, h, x_next)

    def _bank(self, n: int) -> _Bank:
        """The scratch of a bank of n filters (made at the first call for that n)."""
        bank = self._banks.get(n)
        if bank is None:
            bank = self._banks[n] = _Bank(self.model, n, self.nx + self.nu + 2)
        return bank

    def _bank_predict(
        self,
        b: _Bank,
        xs: np.ndarray,
        u: np.ndarray,
        p: np.ndarray,
        r: np.ndarray,
        integrator: str,
        x_next: np.ndarray,
        jac: np.ndarray,
    ) -> None:
        """:meth:`predict_derivatives_many` from the bank ``b``'s ABA derivatives at ``xs``.

        For a bank of filters, without allocation: their compiled code split
        the points into ``b`` (:func:`_bank_terms_kernel`, which checks them)
        and called :meth:`_Bank.derivatives`; one compiled call then steps them
        all into ``x_next`` (n, nx) and ``jac`` (n, nx, nx + nu + 2), with one
        Pinocchio call for ``"taylor_mid"``'s mid-step and one per further RK4
        stage. The same computation as the public method (its sums in another
        order, to 1 ulp). ``xs`` (n, nx), ``u`` (nu,), ``p`` and ``r`` (n,) must
        have their shapes; ``integrator`` is one of :data:`INTEGRATORS`, unchecked.
        """
        h = self.T
        _bank_step_kernel(
            xs, b.ddq, b.a_q, b.a_v, b.minv, b.w, h, b.jac_a, x_next, jac, integrator == "taylor"
        )
        if integrator == "taylor_mid":
            args = (self._chain, self.push_link, b.rates, b.q, b.v, b.tau)
            _bank_mid_kernel(xs, b.ddq, b.jac_a, h, u, p, r, *args)
            b.accelerations()
            _bank_snap_kernel(xs, b.rates, b.ddq, h, x_next)
            return
        if integrator != "rk4":
            return
        args = (b.ddq, h, u, p, r, self._chain, self.push_link, b.q, b.v, b.tau, x_next)
        for stage in range(1, 4):
            _bank_rk4_kernel(xs, b.rates, stage, *args)
            b.accelerations()
        _bank_rk4_kernel(xs, b.rates, 4, *args)

    def predict_derivatives_many(
        self,
        xs: np.ndarray,
        u: np.ndarray,
        p: np.ndarray,
        r: np.ndarray,
        integrator: str = "rk4",
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_derivatives` at n points.

        For a bank of filters sharing the torque: one check for all the points.

        Args:
            xs: (n, nx) states. u: (nu,) torque [N m]. p, r: (n,) pushes [N], locations [m].
            integrator: One of :data:`INTEGRATORS`, as :meth:`predict_derivatives`.

        Returns:
            x_next (n, nx) and jac (n, nx, nx + nu + 2) ``[fx | fu | fp | fr]``.

        Raises:
            ValueError: A shape, a non-finite value or a push off the link.
        """
        p, r = self._check_many(xs, u, p, r)
        _check_integrator(integrator)
        n = xs.shape[0]
        x_next, jac = np.empty((n, self.nx)), np.empty((n, self.nx, self.nx + self.nu + 2))
        for j in range(n):
            self._step_into(xs[j], u, p[j], r[j], integrator, x_next[j], jac[j])
        return x_next, jac

    def _check_many(
        self, xs: np.ndarray, u: np.ndarray, p: np.ndarray, r: np.ndarray
    ) -> tuple[list[float], list[float]]:
        """``p`` and ``r`` as lists of floats, once xs (n, nx), u (nu,), p, r (n,) are checked."""
        n = xs.shape[0] if xs.ndim == 2 else -1
        if xs.shape != (n, self.nx) or u.shape != (self.nu,) or not p.shape == r.shape == (n,):
            raise ValueError(
                f"need xs (n, {self.nx}), u ({self.nu},), p and r (n,), got {xs.shape}, "
                f"{u.shape}, {p.shape} and {r.shape}."
            )
        if not math.isfinite(float(xs.sum()) + sum(u.tolist())):
            raise ValueError("state or control is not finite.")
        ps, rs = p.tolist(), r.tolist()
        for pj, rj in zip(ps, rs, strict=True):
            self.check_push(pj, rj)
        return ps, rs

    def predict_derivatives(
        self,
        x: np.ndarray,
        u: np.ndarray,
        p: float = 0.0,
        r: float = 0.0,
        integrator: str = "rk4",
    ) -> StepDerivatives:
        """The state one period T ahead, with the Jacobians of :meth:`step_derivatives`.

        For an estimator's prediction, whose model must match the continuous
        dynamics rather than the optimiser's discrete eq. (2). With the torque
        and push held over T, along closed-loop recoveries (the paper's robot:
        42 N and -38 N at the head, 49.7 N at r = 0.353 m; the three-link human:
        20 N at the head; the largest error of any step against the 1 kHz RK4
        plant, paper's robot | three-link human):

        * ``"rk4"``: one classical RK4 step of T (three more ABA calls): 1e-7 |
          3e-7 rad and 6e-6 | 3e-5 rad/s;
        * ``"taylor"``: the Taylor step of :func:`_taylor_state_kernel`, from the
          ABA derivatives the Jacobians need anyway: 1.7e-6 | 1.7e-5 rad and
          7e-4 | 7e-3 rad/s;
        * ``"taylor_mid"``: the Taylor step carried to the snap, which one more
          ABA call at its mid-step gives (:func:`_snap_step_kernel`): 1.1e-8 |
          6.3e-8 rad and 1.1e-5 | 5.2e-5 rad/s (RK4 on the same runs: 8.6e-9 |
          2.5e-7 rad and 8.7e-7 | 2.2e-5 rad/s);
        * ``"euler"``: the semi-implicit Euler step of eq. (2): 9e-3 | 5e-3 rad
          and 1.5e-2 | 4e-2 rad/s.

        The ankle force measures the ankle angle to 2e-5 rad (444 N/rad against
        0.01 N of noise), so the Euler step's error would swamp what the force
        says about the push. The Jacobians (for the covariance) stay those of
        the Euler step, first-order accurate in T.

        Raises:
            ValueError: A shape, a non-finite value, a push off the link or an
                unknown integrator.

        Returns:
            ``x_next`` (nx,), ``fx``, ``fu``, ``fp``, ``fr`` as :meth:`step_derivatives`.
        """
        self._check_state(x, u, p, r)
        _check_integrator(integrator)
        x_next, jac = np.empty(self.nx), np.empty((self.nx, self.nx + self.nu + 2))
        self._step_into(x, u, p, r, integrator, x_next, jac)
        return self._step_record(x_next, jac)

    # --------------------------------------------------------------- ankle force

    def ankle_force(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> np.ndarray:
        """The force (f_x, f_z) [N] the foot exerts on the first link, world frame.

        Newton on the whole body: ``f = m a_com - F_push - m g``.
        """
        a = self.acceleration(x, u, p, r)
        pin.centerOfMass(self.model, self.data, x[: self.nq], x[self.nq :], a)
        acom = self.data.acom[0]
        m = self.total_mass
        return np.array([m * acom[0] - p, m * (acom[2] + self.g)])

    def ankle_force_derivatives(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> AnkleForceDerivatives:
        """The ankle force and its Jacobians w.r.t. x, u, p and r.

        ``f = hdot_lin(q, v, a) - (p, 0) + (0, m g)`` with ``hdot`` the rate of
        the linear momentum; its derivatives come from Pinocchio's centroidal
        dynamics derivatives chained with the ABA derivatives.
        """
        self._check_state(x, u, p, r)
        nx, nu = self.nx, self.nu
        f, jac = np.empty(2), np.empty((2, nx + nu + 2))
        a, jac_a = self._force_into(x, u, p, r, f, jac)
        return AnkleForceDerivatives(
            f,
            jac[:, :nx],
            jac[:, nx : nx + nu],
            jac[:, nx + nu],
            jac[:, nx + nu + 1],
            a,
            jac_a[:, nx : nx + nu],
        )

    def _force_into(
        self, x: np.ndarray, u: np.ndarray, p: float, r: float, f: np.ndarray, jac: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ankle force into ``f`` (2,), its Jacobian into ``jac`` (2, nx + nu + 2), unchecked.

        Returns the accelerations (nv,) and their Jacobian (nv, nx + nu + 2).
        """
        nq = self.nq
        a, jac_a = self._accel_derivatives(x, u, p, r)
        _, h_q, h_v, h_a = pin.computeCentroidalDynamicsDerivatives(
            self.model, self.data, x[:nq], x[nq:], a
        )
        _force_kernel(
            h_q, h_v, h_a, jac_a, self.data.dhg.linear, float(p), self.total_mass * self.g, f, jac
        )
        return a, jac_a

    def ankle_force_derivatives_many(
        self, xs: np.ndarray, u: np.ndarray, p: np.ndarray, r: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ankle_force_derivatives` at n points sharing u, with one check for all.

        Args:
            xs: (n, nx) states. u: (nu,) torque [N m]. p, r: (n,) pushes [N], locations [m].

        Returns:
            f (n, 2) [N] and jac (n, 2, nx + nu + 2) ``[df/dx | df/du | df/dp | df/dr]``.

        Raises:
            ValueError: A shape, a non-finite value or a push off the link.
        """
        p, r = self._check_many(xs, u, p, r)
        n = xs.shape[0]
        f, jac = np.empty((n, 2)), np.empty((n, 2, self.nx + self.nu + 2))
        for j in range(n):
            self._force_into(xs[j], u, p[j], r[j], f[j], jac[j])
        return f, jac

    def ankle_force_hessian(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> np.ndarray:
        """Second derivatives of the ankle force w.r.t. the state, (2, nx, nx) [N per unit^2].

        Central differences (step :data:`_HESSIAN_STEP`) of the analytic
        Jacobian of :meth:`ankle_force_derivatives`, symmetrised; ``[i]`` is the
        Hessian of ``f_x`` (i = 0) or ``f_z`` (i = 1). The force is quadratic in
        the velocities, so that block is exact to rounding.
        """
        self._check_state(x, u, p, r)
        nx = self.nx
        hessian = np.empty((2, nx, nx))
        for j in range(nx):
            dx = np.zeros(nx)
            dx[j] = _HESSIAN_STEP
            ahead = self.ankle_force_derivatives(x + dx, u, p, r).dx
            behind = self.ankle_force_derivatives(x - dx, u, p, r).dx
            hessian[:, :, j] = (ahead - behind) / (2.0 * _HESSIAN_STEP)
        return 0.5 * (hessian + hessian.transpose(0, 2, 1))

    def step_and_force(
        self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` and :meth:`ankle_force` at one point from one ABA call.

        Returns:
            x_next: (nx,) the next state of eq. (2); f: (2,) the ankle force
            (f_x, f_z) [N] at (x, u).
        """
        self._check_state(x, u, p, r)
        nq = self.nq
        q, v = x[:nq], x[nq:]
        tau = u + self._push_torque(q, p, r) if p else u
        a = pin.aba(self.model, self.data, q, v, tau)
        v_next = v + self.T * a
        pin.centerOfMass(self.model, self.data, q, v, a)
        acom = self.data.acom[0]
        m = self.total_mass
        f = np.array([m * acom[0] - p, m * (acom[2] + self.g)])
        return np.concatenate((q + self.T * v_next, v_next)), f

    def ankle_force_control_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``df/du`` (2, nu) of the ankle force at the angles q [N per N m].

        The force is affine in u (see :class:`AnkleForceDerivatives`), and its
        slope ``m J_com(q) M(q)^-1`` (rows x and z) depends on the angles alone.
        """
        q = np.asarray(q, dtype=float)
        pin.computeMinverse(self.model, self.data, q)
        minv = np.triu(self.data.Minv)  # Pinocchio fills the upper triangle.
        minv = minv + np.triu(minv, 1).T
        jcom = pin.jacobianCenterOfMass(self.model, self.data, q)
        return self.total_mass * jcom[::2] @ minv

    def trajectory_derivatives(
        self, xs: np.ndarray, us: np.ndarray, push: np.ndarray
    ) -> TrajectoryDerivatives:
        """:meth:`step_derivatives` and :meth:`ankle_force_derivatives` at N points.

        One ABA-derivative evaluation per knot, on a :class:`_Bank` of
        :data:`_KNOT_CHUNK` knots: per chunk one compiled call splits the
        states and torques, one Pinocchio call evaluates them all, and
        one compiled call does the rest (the push's terms, the chain rule
        through ``M^-1``, eq. 2, and the ankle force with the centre of mass's
        kinematics in closed form, as the filters' ``_com_force_kernel``; it
        equals :meth:`ankle_force_derivatives`, which uses Pinocchio's
        centroidal derivatives, to about 1e-13), writing into the outputs. The
        Jacobians w.r.t. p and r are left out of the result.

        Args:
            xs: (N, nx) states. us: (N, nu) torques [N m]. push: (N, 2) ``(p, r)``.

        Raises:
            ValueError: A shape, a non-finite value or a push off the link.
        """
        nx, nu = self.nx, self.nu
        xs = np.ascontiguousarray(xs, dtype=float)
        us = np.ascontiguousarray(us, dtype=float)
        push = np.asarray(push, dtype=float)
        N = xs.shape[0]
        if xs.shape != (N, nx) or us.shape != (N, nu) or push.shape != (N, 2):
            raise ValueError(
                f"need xs (N, {nx}), us (N, {nu}) and push (N, 2), "
                f"got {xs.shape}, {us.shape} and {push.shape}."
            )
        if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
            raise ValueError("state or control is not finite.")
        length = self.lengths[self.push_link]
        on_link = (push[:, 1] >= 0.0) & (push[:, 1] <= length + 1e-12)
        if not (np.all(np.isfinite(push)) and np.all(on_link)):
            raise ValueError(f"every push must be finite and lie on the link (0 to {length} m).")
        width = nx + nu + 2
        x_next = np.empty((N, nx))
        jac = np.empty((N, nx, width))
        force = np.empty((N, 2))
        force_jac = np.empty((N, 2, width))
        chain, link, T = self._chain, self.push_link, self.T
        p, r = np.ascontiguousarray(push[:, 0]), np.ascontiguousarray(push[:, 1])
        b = self._bank(_KNOT_CHUNK)
        for start in range(0, N, _KNOT_CHUNK):
            stop = min(start + _KNOT_CHUNK, N)
            # Checked above: the kernel's own checks are off (r_limit inf).
            _bank_terms_kernel(
                xs[start:stop], us[start:stop], p[start:stop], r[start:stop], chain, link,
                math.inf, b.q, b.v, b.tau, b.w,
            )  # fmt: skip
            b.derivatives()
            _trajectory_chunk_kernel(
                start, stop - start, xs, p, b.ddq, b.a_q, b.a_v, b.minv, b.q, b.v, b.w,
                self._segments, T, self._weight, b.jac_a, x_next, jac, force, force_jac,
            )  # fmt: skip
        return TrajectoryDerivatives(
            x_next,
            jac[:, :, :nx],
            jac[:, :, nx : nx + nu],
            force,
            force_jac[:, :, :nx],
            force_jac[:, :, nx : nx + nu],
        )

    def cop(self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0) -> float:
        """Centre of pressure on the sole, relative to the ankle [m] (forward +).

        Moment balance of the massless foot: ``x_cop = (tau_a - h f_x) / f_z``
        with ``h`` the ankle height; ``nan`` when ``f_z <= 0`` (the foot lifts).
        """
        fx, fz = self.ankle_force(x, u, p, r)
        if fz <= 0.0:
            return math.nan
        return (u[0] - self.foot.ankle_height * fx) / fz

    def tilt_margin(self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0) -> float:
        """Distance from the centre of pressure to the nearer sole edge [m].

        Positive while the foot stays flat; negative (or ``-inf`` when the foot
        lifts) when it tilts.
        """
        c = self.cop(x, u, p, r)
        if math.isnan(c):
            return -math.inf
        return min(c - self.foot.heel, self.foot.toe - c)

    def fell(self, x: np.ndarray, u: np.ndarray, p: float = 0.0, r: float = 0.0) -> str | None:
        """Why the robot has fallen at this state, or ``None`` if it stands.

        A fall is a joint angle beyond its limit or the foot tilting (the centre
        of pressure off the sole, or the foot lifting).
        """
        q = x[: self.nq]
        for i, name in enumerate(self.joint_names):
            if not self.q_lower[i] <= q[i] <= self.q_upper[i]:
                return (
                    f"{name} angle {q[i]:.3f} rad left its limits "
                    f"[{self.q_lower[i]:.2f}, {self.q_upper[i]:.2f}]"
                )
        margin = self.tilt_margin(x, u, p, r)
        if margin < 0.0:
            return (
                "foot lifted"
                if margin == -math.inf
                else f"foot tilted (CoP {-margin:.3f} m off the sole)"
            )
        return None

    # --------------------------------------------------------------- equilibrium

    def fastest_mode(self) -> float:
        """The fastest mode of the stance [1/s]: the largest |eigenvalue| of ``d(v, a)/d(q, v)``.

        The continuous dynamics linearised about the unpushed equilibrium
        (:meth:`equilibrium`) with its torque held, ``a_q`` and ``a_v`` read off
        the step's Jacobian (``v+ = v + T a``). The paper's robot: 6.6 1/s; the
        three-link human: 20.7 1/s (its knee).
        """
        eq = self.equilibrium(0.0)
        nq = self.nq
        fx = self.step_derivatives(eq.x, eq.u).fx
        A = np.zeros((self.nx, self.nx))
        A[:nq, nq:] = np.eye(nq)
        A[nq:, :nq] = fx[nq:, :nq] / self.T
        A[nq:, nq:] = (fx[nq:, nq:] - np.eye(nq)) / self.T
        return float(np.abs(np.linalg.eigvals(A)).max())

    def static_torque(self, q: np.ndarray, p: float, r: float) -> tuple[np.ndarray, np.ndarray]:
        """Torques that hold ``q`` still under the push, ``u = G(q) - J_c^T F``, and du/dq."""
        tau_p, w = self._push_terms(q, p, r)
        g = pin.computeGeneralizedGravity(self.model, self.data, q).copy()
        dg = pin.computeGeneralizedGravityDerivatives(self.model, self.data, q)
        return g - tau_p, dg - w[:, : self.nq]

    def equilibrium(
        self, p: float = 0.0, r: float | None = None, tol: float = 1e-12
    ) -> Equilibrium:
        """The static equilibrium ``x_d(p, r)`` of the cost, eq. (1).

        The posture inside the joint limits where the holding torques have the
        least ``u^T R u`` (R = I): the zero-torque posture where gravity and the
        push balance, when it lies inside the limits. Solved by box-constrained
        Gauss-Newton from upright, each step a small proxsuite QP inside a
        0.3 rad trust region.

        Args:
            p: Push [N]. r: Push location [m] (default: the head).
            tol: Convergence tolerance on the step [rad].

        """
        r = self.head if r is None else float(r)
        self.check_push(p, r)
        q = np.zeros(self.nq)
        qp = proxsuite.proxqp.dense.QP(self.nq, 0, 0, True)
        qp.settings.eps_abs = 1e-13
        qp.settings.max_iter = 200
        qp.settings.verbose = False
        for it in range(100):
            u, du = self.static_torque(q, p, r)
            H = du.T @ du + 1e-12 * np.eye(self.nq)
            g = du.T @ u
            # The joint limits, and a trust region of 0.3 rad a step.
            lb = np.maximum(self.q_lower - q, -0.3)
            ub = np.minimum(self.q_upper - q, 0.3)
            if it == 0:
                qp.init(H, g, None, None, None, None, None, lb, ub)
            else:
                qp.update(H=H, g=g, l_box=lb, u_box=ub)
            qp.solve()
            step = qp.results.x
            q = np.clip(q + step, self.q_lower, self.q_upper)
            if np.abs(step).max() < tol:
                break
        u = self.static_torque(q, p, r)[0]
        u[np.abs(u) < 1e-9] = 0.0
        return Equilibrium(np.concatenate((q, np.zeros(self.nv))), u, float(p), r)


class _Bank:
    """Scratch of a bank of n points: one Pinocchio tree of n copies of the chain, and its outputs.

    The tree (:func:`_disjoint_copies`) hangs n copies of the robot's chain from
    the universe, so one ABA (or ABA-derivatives) call evaluates all n points:
    its mass matrix is block diagonal, and each copy's block is the robot's at
    that point (equal to a call per point to about 1e-14). One call instead of
    n saves Pinocchio's per-call cost from Python (about 1-2 us each here).
    ``q``, ``v``, ``tau`` (n, nq) are the points' joint vectors (their flat
    views ``flat`` are the tree's), ``w`` (n, nq, nq + 2) the push's terms
    (:func:`_torque_terms_kernel`) and ``jac_a`` (n, nv, width) the
    accelerations' Jacobians (:func:`_accel_jacobian_kernel`), ``u`` (n,
    nu) the points' torques (a filter bank's one torque on every row), ``rates``
    (n, 4, nx) the RK4 stages' rates; ``ddq`` (n, nv) and ``a_q``, ``a_v``,
    ``minv`` (n, nv, nv) the tree's ABA outputs, point by point: views into its
    ``Data`` (its diagonal blocks) that each call overwrites in place, for the
    compiled loops. Unused rows stay finite (zeros), so a partly filled bank
    never feeds Pinocchio a NaN.
    """

    def __init__(self, model: pin.Model, n: int, width: int) -> None:
        nq = model.nq
        self.tree = _disjoint_copies(model, n)
        self.data = self.tree.createData()
        self.q, self.v, self.tau = np.zeros((n, nq)), np.zeros((n, nq)), np.zeros((n, nq))
        self.flat = (self.q.reshape(-1), self.v.reshape(-1), self.tau.reshape(-1))
        self.u = np.empty((n, model.nv))
        self.rates = np.empty((n, 4, 2 * model.nv))
        self.w = np.empty((n, nq, nq + 2))
        self.jac_a = np.empty((n, nq, width))
        pin.computeABADerivatives(self.tree, self.data, *self.flat)  # sizes every output
        d = self.data
        self.ddq = d.ddq.reshape(n, nq)
        self.a_q = _diagonal_blocks(d.ddq_dq, n, nq)
        self.a_v = _diagonal_blocks(d.ddq_dv, n, nq)
        self.minv = _diagonal_blocks(d.Minv, n, nq)
        # Bound calls: a filter makes two a step, and a method's frame and
        # look-ups cost 0.4 us of each (7 us) there.
        self.derivatives = functools.partial(pin.computeABADerivatives, self.tree, d, *self.flat)
        """``()``: ABA and its derivatives at every point, into ``ddq``, ``a_q``, ``a_v``,
        ``minv``."""
        self.accelerations = functools.partial(pin.aba, self.tree, d, *self.flat)
        """``()``: ABA's accelerations at every point, into ``ddq``."""


def _disjoint_copies(model: pin.Model, n: int) -> pin.Model:
    """The serial chain ``model`` n times over, each copy hung from the universe as it is.

    Joint models, placements, inertias, armature and gravity are the chain's;
    copy c's joints are ``c * nq`` to ``(c + 1) * nq - 1`` in q, v and tau.
    """
    tree = pin.Model()
    tree.gravity = model.gravity
    for c in range(n):
        ids = {0: 0}
        for i in range(1, model.njoints):
            ids[i] = tree.addJoint(
                ids[model.parents[i]], model.joints[i], model.jointPlacements[i],
                f"{model.names[i]}_{c}",
            )  # fmt: skip
            tree.appendBodyToJoint(ids[i], model.inertias[i], pin.SE3.Identity())
    tree.armature = np.tile(model.armature, n)
    return tree


def _diagonal_blocks(matrix: np.ndarray, n: int, m: int) -> np.ndarray:
    """The n diagonal (m, m) blocks of a (n m, n m) array, as a read-only (n, m, m) view."""
    s0, s1 = matrix.strides
    return np.lib.stride_tricks.as_strided(
        matrix, shape=(n, m, m), strides=(m * (s0 + s1), s0, s1), writeable=False
    )


def _check_integrator(integrator: str) -> None:
    """Raise ValueError unless ``integrator`` is one of :data:`INTEGRATORS`."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"the integrator must be one of {INTEGRATORS}, got {integrator!r}.")


def bundled_urdf(name: str) -> Path:
    """Path of a robot description shipped with the package (``urdf/<name>.urdf``)."""
    try:
        folder = Path(str(resources.files("rt_balance.urdf")))
    except ModuleNotFoundError:
        # Run from a source checkout: urdf/ sits beside the package folder
        # (an installed wheel carries it as the package rt_balance.urdf).
        folder = Path(__file__).resolve().parent.parent / "urdf"
    path = folder / f"{name}.urdf"
    if not path.is_file():
        raise RobotModelError(f"there is no bundled robot model named '{name}'.")
    return path


def _body_frames(model: pin.Model) -> list[int]:
    """Frame index of each moving link's body, from the ankle up."""
    frames = []
    for j in range(1, model.njoints):
        ids = [
            i
            for i, f in enumerate(model.frames)
            if f.parentJoint == j and f.type == pin.FrameType.BODY and f.name != "head"
        ]
        frames.append(ids[0] if ids else model.getFrameId(model.names[j]))
    return frames


def _check_chain(model: pin.Model, where: str) -> None:
    """Raise :class:`RobotModelError` unless the model is the planar chain we expect."""
    if model.njoints < 2:
        raise RobotModelError(f"{where} has no moving joint.")
    if model.nq != model.njoints - 1 or model.nv != model.nq:
        raise RobotModelError(f"{where} must hold only revolute joints (one angle each).")
    for j in range(1, model.njoints):
        name = model.names[j]
        if model.parents[j] != j - 1:
            raise RobotModelError(f"{where}: joint '{name}' does not stack on the joint below it.")
        joint = model.joints[j]
        axis = None
        if joint.shortname() == "JointModelRevoluteUnaligned":
            axis = np.asarray(joint.extract().axis).ravel()
        elif joint.shortname() == "JointModelRY":
            axis = np.array([0.0, 1.0, 0.0])
        if axis is None or np.abs(axis - _AXIS).max() > 1e-9:
            raise RobotModelError(
                f"{where}: joint '{name}' must be revolute about -y (positive leans back)."
            )
        placement = model.jointPlacements[j]
        if j == 1 and (
            np.abs(placement.rotation - np.eye(3)).max() > 1e-9
            or abs(placement.translation[1]) > 1e-9
        ):
            # The planar kernels (push, centre of mass) take the ankle's frame as the world's.
            raise RobotModelError(
                f"{where}: joint '{name}' must sit unrotated in the sagittal plane (y = 0)."
            )
        if j > 1 and (
            np.abs(placement.rotation - np.eye(3)).max() > 1e-9
            or np.abs(placement.translation[:2]).max() > 1e-9
            or placement.translation[2] <= 0.0
        ):
            raise RobotModelError(
                f"{where}: joint '{name}' must sit on the local z axis of the link below it."
            )
    if (
        not model.existFrame("head")
        or model.frames[model.getFrameId("head")].parentJoint != model.njoints - 1
    ):
        raise RobotModelError(f"{where} has no frame 'head' on its top link.")
    head = model.frames[model.getFrameId("head")].placement.translation
    if np.abs(head[:2]).max() > 1e-9 or head[2] <= 0.0:
        raise RobotModelError(f"{where}: the frame 'head' must sit on the top link's local z axis.")
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    if not (
        np.all(np.isfinite(lower))
        and np.all(np.isfinite(upper))
        and np.all(lower < 0.0)
        and np.all(upper > 0.0)
    ):
        raise RobotModelError(f"{where}: every joint needs finite angle limits around upright.")
    if not (np.all(model.velocityLimit > 0.0) and np.all(model.effortLimit > 0.0)):
        raise RobotModelError(f"{where}: every joint needs positive velocity and effort limits.")
    if any(model.inertias[j].mass <= 0.0 for j in range(1, model.njoints)):
        raise RobotModelError(f"{where}: every moving link needs a positive mass.")


# ------------------------------------------------------------ compiled kernels
#
# The numerical glue around the Pinocchio calls of the per-step methods, for
# any number of joints. A handful of joints makes each NumPy operation cost its
# call overhead, not its arithmetic: these replace a few dozen of them per call.


@numba.njit(cache=True)
def _chain_points_into(
    q: np.ndarray, r: float, chain: np.ndarray, k: int, ox: np.ndarray, oz: np.ndarray
) -> tuple[float, float, float]:
    """Joints ``o_0..o_k`` (x, z) [m] into ``ox``, ``oz``; returns ``c = o_{k+1}`` and cos phi_k.

    ``chain`` (2 + nq,): the first joint's (x, z) [m], then the links' lengths
    [m]; ``k``: the pushed link, pushed ``r`` [m] above its joint. ``ox``,
    ``oz`` may be any writable (k + 1,) views, such as columns of the caller's outputs.
    """
    x, z = chain[0], chain[1]
    phi, c = 0.0, 1.0
    for j in range(k + 1):
        ox[j], oz[j] = x, z
        phi += q[j]
        c = math.cos(phi)
        length = chain[2 + j] if j < k else r
        x -= length * math.sin(phi)
        z += length * c
    return x, z, c


@numba.njit(cache=True)
def _push_kernel(
    q: np.ndarray, p: float, r: float, chain: np.ndarray, k: int, tau: np.ndarray, w: np.ndarray
) -> None:
    """Fill ``tau`` (nq,) and ``w`` (nq, nq + 2) of :meth:`Robot._push_terms`.

    ``tau_i = p (o_iz - c_z)``, ``w_ij = p (o_mx - c_x)`` with ``m = max(i, j)``
    (both up to ``k``), ``w_i,nq = o_iz - c_z``, ``w_i,nq+1 = -p cos phi_k``.
    The joints are first written into ``tau`` and ``w``'s column nq, which
    they then give way to (no arrays made: this runs for every filter mode
    and trajectory knot).
    """
    n = q.shape[0]
    tau[:] = 0.0
    w[:, :] = 0.0
    cx, cz, c = _chain_points_into(q, r, chain, k, w[: k + 1, n], tau[: k + 1])
    for m in range(k + 1):
        jx = tau[m] - cz
        lever = p * (w[m, n] - cx)
        tau[m] = p * jx
        w[m, n] = jx
        w[m, n + 1] = -p * c
        for i in range(m + 1):  # the entries whose larger index is m
            w[i, m] = lever
            w[m, i] = lever


@numba.njit(cache=True)
def _push_torque_kernel(
    q: np.ndarray, p: float, r: float, chain: np.ndarray, k: int, tau: np.ndarray
) -> None:
    """Fill ``tau`` (nq,) with the push's ``J_c^T F`` alone, ``tau_i = p (o_iz - c_z)``.

    The joints' heights are first written into ``tau``, then the push point's
    (RK4's stages call this for every point: no arrays made).
    """
    tau[:] = 0.0
    z, phi = chain[1], 0.0
    for j in range(k + 1):
        tau[j] = z
        phi += q[j]
        z += (chain[2 + j] if j < k else r) * math.cos(phi)
    for m in range(k + 1):
        tau[m] = p * (tau[m] - z)


@numba.njit(cache=True)
def _torque_kernel(
    q: np.ndarray, u: np.ndarray, p: float, r: float, chain: np.ndarray, k: int, tau: np.ndarray
) -> None:
    """The joints' torque ``tau = u + J_c^T F`` (nq,) [N m]: u (nu,) plus the push's."""
    _push_torque_kernel(q, p, r, chain, k, tau)
    for i in range(u.shape[0]):
        tau[i] += u[i]


@numba.njit(cache=True)
def _accel_jacobian_kernel(
    a_q: np.ndarray, a_v: np.ndarray, minv: np.ndarray, w: np.ndarray, jac: np.ndarray
) -> None:
    """``jac`` (nv, nx + nu + 2) = ``[a_q + Minv w_q | a_v | Minv | Minv w_p | Minv w_r]``.

    Pinocchio's ABA derivatives (each (nv, nv)) with the push's terms ``w``
    (nq, nq + 2) of :meth:`Robot._push_terms` chained through ``M^-1``.
    """
    n = a_q.shape[0]
    for i in range(n):
        for j in range(n):
            jac[i, j] = a_q[i, j]
            jac[i, n + j] = a_v[i, j]
            jac[i, 2 * n + j] = minv[i, j]
        for col in range(n + 2):
            acc = 0.0
            for m in range(n):
                acc += minv[i, m] * w[m, col]
            if col < n:
                jac[i, col] += acc
            else:
                jac[i, 2 * n + col] = acc


@numba.njit(cache=True)
def _euler_state_kernel(x: np.ndarray, a: np.ndarray, h: float, x_next: np.ndarray) -> None:
    """Eq. (2): ``v+ = v + h a``, ``q+ = q + h v+`` into ``x_next`` (nx,)."""
    n = a.shape[0]
    for i in range(n):
        v = x[n + i] + h * a[i]
        x_next[n + i] = v
        x_next[i] = x[i] + h * v


@numba.njit(cache=True)
def _taylor_state_kernel(
    x: np.ndarray, a: np.ndarray, jac_a: np.ndarray, h: float, x_next: np.ndarray
) -> None:
    """The Taylor step over h into ``x_next`` (nx,), from the accelerations' derivatives.

    With the jerk ``j = da/dq v + da/dv a`` (``jac_a`` (nv, width) as
    :func:`_accel_jacobian_kernel`; torque and push held): ``v+ = v + h a + h^2/2
    j`` and ``q+ = q + h v + h^2/2 a + h^3/6 j``, so ``q+`` is exact to third
    order and ``v+`` to second, at no extra dynamics call.
    """
    n = a.shape[0]
    for i in range(n):
        jerk = 0.0
        for m in range(n):
            jerk += jac_a[i, m] * x[n + m] + jac_a[i, n + m] * a[m]
        x_next[n + i] = x[n + i] + h * a[i] + 0.5 * h * h * jerk
        x_next[i] = x[i] + h * x[n + i] + 0.5 * h * h * a[i] + (h * h * h / 6.0) * jerk


@numba.njit(cache=True)
def _euler_jacobian_kernel(jac_a: np.ndarray, h: float, jac: np.ndarray) -> None:
    """The Euler step's Jacobian (nx, width) from the accelerations' ``jac_a`` (nv, width).

    ``dv+/d. = h da/d. (+ I for v)`` and ``dq+/d. = dq/d. + h dv+/d.``.
    """
    n, width = jac_a.shape
    for i in range(n):
        for col in range(width):
            jac[i, col] = h * h * jac_a[i, col]
            jac[n + i, col] = h * jac_a[i, col]
        jac[i, i] += 1.0
        jac[i, n + i] += h
        jac[n + i, n + i] += 1.0


@numba.njit(cache=True)
def _torque_terms_kernel(
    x: np.ndarray,
    u: np.ndarray,
    p: float,
    r: float,
    chain: np.ndarray,
    k: int,
    r_limit: float,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    w: np.ndarray,
) -> bool:
    """Split ``x`` (nx,) into ``q``, ``v`` (nq,); ``tau = u + J_c^T F`` and ``w`` (nq, nq + 2).

    ``w`` as :meth:`Robot._push_terms`. Returns the checks of
    :meth:`Robot._check_state` on the values (the sums of x and u finite, p
    and r finite, ``0 <= r <= r_limit``); the outputs are filled either way.
    """
    n = u.shape[0]
    sum_x, sum_u = 0.0, 0.0
    for i in range(x.shape[0]):
        sum_x += x[i]
    for i in range(n):
        sum_u += u[i]
    _push_kernel(x[:n], p, r, chain, k, tau, w)
    for i in range(n):
        q[i] = x[i]
        v[i] = x[n + i]
        tau[i] += u[i]
    return (
        math.isfinite(sum_x + sum_u)
        and math.isfinite(p)
        and math.isfinite(r)
        and 0.0 <= r <= r_limit
    )


@numba.njit(cache=True)
def _euler_step_kernel(
    x: np.ndarray,
    a: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    w: np.ndarray,
    h: float,
    jac_a: np.ndarray,
    x_next: np.ndarray,
    jac: np.ndarray,
    taylor: bool = False,
) -> None:
    """Eq. (2) into ``x_next`` (nx,) and its Jacobian into ``jac`` (nx, nx + nu + 2).

    The accelerations' Jacobian (into ``jac_a`` (nv, nx + nu + 2), see
    :func:`_accel_jacobian_kernel`) from ABA's ``a`` (nv,) and derivatives,
    then :func:`_euler_jacobian_kernel` and :func:`_euler_state_kernel` (with
    ``taylor``, :func:`_taylor_state_kernel` for the state instead).
    """
    _accel_jacobian_kernel(a_q, a_v, minv, w, jac_a)
    _euler_jacobian_kernel(jac_a, h, jac)
    if taylor:
        _taylor_state_kernel(x, a, jac_a, h, x_next)
    else:
        _euler_state_kernel(x, a, h, x_next)


@numba.njit(cache=True)
def _bank_terms_kernel(
    xs: np.ndarray,
    us: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    chain: np.ndarray,
    k: int,
    r_limit: float,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    w: np.ndarray,
) -> bool:
    """:func:`_torque_terms_kernel` at each of the n points ``xs`` (n, nx), ``us`` (n, nu).

    With the pushes ``p``, ``r`` (n,); into the rows of ``q``, ``v``, ``tau``
    (n, nq) and ``w`` (n, nq, nq + 2); True when every point passes its checks.
    """
    ok = True
    for j in range(xs.shape[0]):
        ok &= _torque_terms_kernel(
            xs[j], us[j], p[j], r[j], chain, k, r_limit, q[j], v[j], tau[j], w[j]
        )
    return ok


@numba.njit(cache=True)
def _bank_step_kernel(
    xs: np.ndarray,
    ddq: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    w: np.ndarray,
    h: float,
    jac_a: np.ndarray,
    x_next: np.ndarray,
    jac: np.ndarray,
    taylor: bool,
) -> None:
    """:func:`_euler_step_kernel` at each point, from the points' ABA outputs (:class:`_Bank`)."""
    for j in range(xs.shape[0]):
        _euler_step_kernel(
            xs[j], ddq[j], a_q[j], a_v[j], minv[j], w[j], h, jac_a[j], x_next[j], jac[j], taylor
        )


@numba.njit(cache=True)
def _bank_rk4_kernel(
    xs: np.ndarray,
    rates: np.ndarray,
    stage: int,
    ddq: np.ndarray,
    h: float,
    u: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    chain: np.ndarray,
    k: int,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    x_next: np.ndarray,
) -> None:
    """:func:`_rk4_point_kernel` at each point: RK4 stage ``stage`` of every point's step.

    ``rates`` (n, 4, nx), the rows of ``q``, ``v``, ``tau`` (n, nq) and of
    ``x_next`` (n, nx) per point, each point's ABA accelerations in the rows
    of ``ddq`` (n, nv).
    """
    for j in range(xs.shape[0]):
        _rk4_point_kernel(
            xs[j], rates[j], stage, ddq[j], h, u, p[j], r[j], chain, k, q[j], v[j], tau[j],
            x_next[j],
        )  # fmt: skip


@numba.njit(cache=True)
def _bank_force_kernel(
    q: np.ndarray,
    v: np.ndarray,
    ddq: np.ndarray,
    segments: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    w: np.ndarray,
    p: np.ndarray,
    weight: float,
    jac_a: np.ndarray,
    f: np.ndarray,
    jac: np.ndarray,
) -> None:
    """:func:`_com_force_kernel` at each point, from the points' ABA outputs (:class:`_Bank`)."""
    for j in range(q.shape[0]):
        _com_force_kernel(
            q[j], v[j], ddq[j], segments, a_q[j], a_v[j], minv[j], w[j], p[j], weight,
            jac_a[j], f[j], jac[j],
        )  # fmt: skip


@numba.njit(cache=True)
def _trajectory_chunk_kernel(
    start: int,
    n: int,
    xs: np.ndarray,
    p: np.ndarray,
    ddq: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    w: np.ndarray,
    segments: np.ndarray,
    h: float,
    weight: float,
    jac_a: np.ndarray,
    x_next: np.ndarray,
    jac: np.ndarray,
    force: np.ndarray,
    force_jac: np.ndarray,
) -> None:
    """Knots ``start`` to ``start + n`` of :meth:`Robot.trajectory_derivatives`.

    From each knot's ABA outputs (point i of the :class:`_Bank`'s for knot
    ``start + i``) and its split state and push terms (rows i of ``q``, ``v``
    (n, nq), ``w`` (n, nq, nq + 2)): eq. (2) and its Jacobian into
    ``x_next[k]``, ``jac[k]`` (:func:`_euler_step_kernel`), the ankle force into
    ``force[k]``, ``force_jac[k]`` (:func:`_com_force_from_jacobian` on the
    Euler step's ``jac_a``: the centre of mass's kinematics in closed form,
    ``segments`` as in :func:`_com_force_kernel`). ``xs`` (N, nx), ``p`` (N,) [N].
    """
    for i in range(n):
        k = start + i
        _euler_step_kernel(
            xs[k], ddq[i], a_q[i], a_v[i], minv[i], w[i], h, jac_a[i], x_next[k], jac[k]
        )
        _com_force_from_jacobian(
            q[i], v[i], ddq[i], segments, jac_a[i], p[k], weight, force[k], force_jac[k]
        )


@numba.njit(cache=True)
def _rk4_stage_kernel(
    x: np.ndarray,
    rate: np.ndarray,
    c: float,
    u: np.ndarray,
    p: float,
    r: float,
    chain: np.ndarray,
    k: int,
    s: np.ndarray,
    tau: np.ndarray,
) -> None:
    """An RK4 stage's point ``s = x + c rate`` (nx,) and its torque ``u + J_c^T F`` (nq,)."""
    for i in range(x.shape[0]):
        s[i] = x[i] + c * rate[i]
    _torque_kernel(s[: u.shape[0]], u, p, r, chain, k, tau)


@numba.njit(cache=True)
def _rk4_point_kernel(
    x: np.ndarray,
    rates: np.ndarray,
    stage: int,
    a: np.ndarray,
    h: float,
    u: np.ndarray,
    p: float,
    r: float,
    chain: np.ndarray,
    k: int,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
    x_next: np.ndarray,
) -> None:
    """One RK4 stage over h: the last point's rate, then the next point or the sum.

    Row ``stage - 1`` of ``rates`` (4, nx) becomes ``(v, a)`` of the last point (its
    velocity in ``v`` (nq,), ABA's ``a`` (nv,) there); for stage 1-3 the next
    point ``x + c rates[stage - 1]`` (c = h/2, h/2, h) goes to ``q``, ``v``
    with its torque ``u + J_c^T F`` in ``tau``, as :func:`_rk4_stage_kernel`;
    after stage 4 the RK4 sum goes to ``x_next`` (nx,) (:func:`_rk4_sum_kernel`).
    """
    n = q.shape[0]
    for i in range(n):
        rates[stage - 1, i] = v[i]
        rates[stage - 1, n + i] = a[i]
    if stage < 4:
        c = h if stage == 3 else 0.5 * h
        s = np.empty(x.shape[0])
        _rk4_stage_kernel(x, rates[stage - 1], c, u, p, r, chain, k, s, tau)
        for i in range(n):
            q[i] = s[i]
            v[i] = s[n + i]
    else:
        _rk4_sum_kernel(x, rates, h, x_next)


@numba.njit(cache=True)
def _mid_point_kernel(
    x: np.ndarray,
    a: np.ndarray,
    jac_a: np.ndarray,
    h: float,
    u: np.ndarray,
    p: float,
    r: float,
    chain: np.ndarray,
    k: int,
    rate: np.ndarray,
    s: np.ndarray,
    tau: np.ndarray,
) -> None:
    """The Taylor step's state at ``h/2`` into ``s`` (nx,), its torque ``u + J_c^T F`` into ``tau``.

    As :func:`_taylor_state_kernel` over ``h/2``, with ``a`` (nv,) and the
    jerk ``j = da/dq v + da/dv a`` kept in ``rate`` (nx,) as ``(a, j)`` for
    :func:`_snap_step_kernel` (the dynamics call at ``s`` overwrites ``a``).
    """
    n = a.shape[0]
    for i in range(n):
        jerk = 0.0
        for m in range(n):
            jerk += jac_a[i, m] * x[n + m] + jac_a[i, n + m] * a[m]
        rate[i], rate[n + i] = a[i], jerk
    _taylor_state_kernel(x, a, jac_a, 0.5 * h, s)
    _torque_kernel(s[:n], u, p, r, chain, k, tau)


@numba.njit(cache=True)
def _snap_step_kernel(
    x: np.ndarray, rate: np.ndarray, a_mid: np.ndarray, h: float, x_next: np.ndarray
) -> None:
    """The Taylor step over ``h`` to the snap, which ``a_mid`` gives, into ``x_next`` (nx,).

    With ``(a, j)`` in ``rate`` (nx,) from :func:`_mid_point_kernel` and the
    accelerations ``a_mid`` (nv,) at its mid-step state, the snap ``s`` fits
    ``a(h/2) = a + j h/2 + s h^2/8``, and ``v+ = v + h a + h^2/2 j + h^3/6 s``,
    ``q+ = q + h v + h^2/2 a + h^3/6 j + h^4/24 s``: one dynamics call, where
    RK4 makes three.
    """
    n = a_mid.shape[0]
    for i in range(n):
        a, jerk = rate[i], rate[n + i]
        snap = 8.0 * (a_mid[i] - a - 0.5 * h * jerk) / (h * h)
        x_next[n + i] = x[n + i] + h * (a + h * (0.5 * jerk + (h / 6.0) * snap))
        x_next[i] = x[i] + h * (x[n + i] + h * (0.5 * a + h * (jerk / 6.0 + (h / 24.0) * snap)))


@numba.njit(cache=True)
def _bank_mid_kernel(
    xs: np.ndarray,
    ddq: np.ndarray,
    jac_a: np.ndarray,
    h: float,
    u: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    chain: np.ndarray,
    k: int,
    rates: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    tau: np.ndarray,
) -> None:
    """:func:`_mid_point_kernel` at each point: the mid-step states into the rows of ``q``, ``v``.

    From each point's ABA accelerations (rows of ``ddq`` (n, nv)) and their
    Jacobian (``jac_a`` (n, nv, width)); ``(a, j)`` into ``rates[:, 0]`` (n, 4,
    nx), the torques into the rows of ``tau`` (n, nq).
    """
    n = q.shape[1]
    s = np.empty(2 * n)
    for j in range(xs.shape[0]):
        _mid_point_kernel(
            xs[j], ddq[j], jac_a[j], h, u, p[j], r[j], chain, k, rates[j, 0], s, tau[j]
        )
        for i in range(n):
            q[j, i] = s[i]
            v[j, i] = s[n + i]


@numba.njit(cache=True)
def _bank_snap_kernel(
    xs: np.ndarray, rates: np.ndarray, ddq: np.ndarray, h: float, x_next: np.ndarray
) -> None:
    """:func:`_snap_step_kernel` at each point, ``ddq`` (n, nv) ABA's at the mid-steps."""
    for j in range(xs.shape[0]):
        _snap_step_kernel(xs[j], rates[j, 0], ddq[j], h, x_next[j])


@numba.njit(cache=True)
def _rk4_sum_kernel(x: np.ndarray, rates: np.ndarray, h: float, x_next: np.ndarray) -> None:
    """``x_next = x + h/6 (k1 + 2 k2 + 2 k3 + k4)`` from the stage rates (4, nx)."""
    for i in range(x.shape[0]):
        x_next[i] = x[i] + (h / 6.0) * (
            rates[0, i] + 2.0 * (rates[1, i] + rates[2, i]) + rates[3, i]
        )


@numba.njit(cache=True)
def _force_kernel(
    h_q: np.ndarray,
    h_v: np.ndarray,
    h_a: np.ndarray,
    jac_a: np.ndarray,
    hdot: np.ndarray,
    p: float,
    weight: float,
    f: np.ndarray,
    jac: np.ndarray,
) -> None:
    """The ankle force ``f`` (2,) [N] and its Jacobian ``jac`` (2, nx + nu + 2).

    ``f = hdot_lin(x, z) - (p, 0) + (0, m g)``: the centroidal derivatives
    ``h_q, h_v, h_a`` (6, nv) chained with the accelerations' ``jac_a``
    (nv, nx + nu + 2); ``hdot`` (3,) the rate of the linear momentum [N].
    """
    n, width = jac_a.shape
    for row in range(2):
        src = 2 * row
        for col in range(width):
            acc = 0.0
            for m in range(n):
                acc += h_a[src, m] * jac_a[m, col]
            jac[row, col] = acc
        for j in range(n):
            jac[row, j] += h_q[src, j]
            jac[row, n + j] += h_v[src, j]
    jac[0, width - 2] -= 1.0
    f[0] = hdot[0] - p
    f[1] = hdot[2] + weight


@numba.njit(cache=True)
def _momentum_rate(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, segments: np.ndarray
) -> tuple[float, float]:
    """``m a_com`` (x, z) [N] of the planar chain: ``sum_k (alpha_k J G_k - omega_k^2 G_k)``.

    See :func:`_com_force_kernel` for the notation; ``q, v, a`` (nq,) the joints'
    angles [rad], rates [rad/s] and accelerations [rad/s^2].
    """
    omega, alpha, gx, gz = _world_segments(q, v, a, segments)
    return _momentum_sum(omega, alpha, gx, gz)


@numba.njit(cache=True)
def _momentum_sum(
    omega: np.ndarray, alpha: np.ndarray, gx: np.ndarray, gz: np.ndarray
) -> tuple[float, float]:
    """:func:`_momentum_rate` from the links' :func:`_world_segments` (each (nq,))."""
    fx, fz = 0.0, 0.0
    for k in range(omega.shape[0]):
        fx += -alpha[k] * gz[k] - omega[k] * omega[k] * gx[k]
        fz += alpha[k] * gx[k] - omega[k] * omega[k] * gz[k]
    return fx, fz


@numba.njit(cache=True)
def _world_segments(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, segments: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each link's absolute rate ``omega_k``, acceleration ``alpha_k`` and ``G_k`` (x, z).

    Sums over the joints up to k of ``v``, ``a``; ``G_k = R(phi_k) D_k`` the
    mass-weighted segment ``segments[k]`` [kg m] turned by the absolute angle.
    Each output (nq,).
    """
    n = q.shape[0]
    omega, alpha, gx, gz = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    phi, w, acc = 0.0, 0.0, 0.0
    for k in range(n):
        phi += q[k]
        w += v[k]
        acc += a[k]
        cos, sin = math.cos(phi), math.sin(phi)
        omega[k], alpha[k] = w, acc
        gx[k] = segments[k, 0] * cos - segments[k, 1] * sin
        gz[k] = segments[k, 0] * sin + segments[k, 1] * cos
    return omega, alpha, gx, gz


@numba.njit(cache=True)
def _com_force_kernel(
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    segments: np.ndarray,
    a_q: np.ndarray,
    a_v: np.ndarray,
    minv: np.ndarray,
    w: np.ndarray,
    p: float,
    weight: float,
    jac_a: np.ndarray,
    f: np.ndarray,
    jac: np.ndarray,
) -> None:
    """The ankle force ``f`` (2,) [N] and its Jacobian ``jac`` (2, nx + nu + 2), in closed form.

    For the planar chain, with absolute angles ``phi_k``, rates ``omega_k``
    and accelerations ``alpha_k`` (sums over the joints up to k) and ``G_k =
    R(phi_k) D_k`` each link's mass-weighted segment ``D_k`` (``segments``
    (nq, 2) [kg m]: its mass times its centre of mass, plus the mass above it
    times its length, in its own frame) turned into the world, the rate of
    the linear momentum is ``m a_com = sum_k (alpha_k J G_k - omega_k^2 G_k)``
    with ``J (x, z) = (-z, x)`` (d/dphi of a rotation about -y), so::

        d/dq_j = sum_{k >= j} (-alpha_k G_k - omega_k^2 J G_k)
        d/dv_j = sum_{k >= j} -2 omega_k G_k        d/da_j = sum_{k >= j} J G_k

    chained with the accelerations' Jacobian (:func:`_accel_jacobian_kernel`
    from ABA's ``a`` (nv,), ``a_q``, ``a_v``, ``minv`` and the push's ``w``,
    into ``jac_a`` (nv, nx + nu + 2)); ``f = m a_com - (p, 0) + (0, weight)``,
    ``weight = m g`` [N]. It matches Pinocchio's centroidal derivatives
    (:func:`_force_kernel`) to rounding.
    """
    _accel_jacobian_kernel(a_q, a_v, minv, w, jac_a)
    _com_force_from_jacobian(q, v, a, segments, jac_a, p, weight, f, jac)


@numba.njit(cache=True)
def _com_force_from_jacobian(
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    segments: np.ndarray,
    jac_a: np.ndarray,
    p: float,
    weight: float,
    f: np.ndarray,
    jac: np.ndarray,
) -> None:
    """:func:`_com_force_kernel` given the accelerations' Jacobian ``jac_a`` (nv, nx + nu + 2)."""
    n, width = jac_a.shape
    h = np.zeros((2, 3 * n))  # [d/dq | d/dv | d/da] of m a_com, (x, z) rows
    omegas, alphas, gxs, gzs = _world_segments(q, v, a, segments)
    fx, fz = _momentum_sum(omegas, alphas, gxs, gzs)
    for k in range(n):
        omega, alpha, gx, gz = omegas[k], alphas[k], gxs[k], gzs[k]
        for j in range(k + 1):
            h[0, j] += -alpha * gx + omega * omega * gz
            h[1, j] += -alpha * gz - omega * omega * gx
            h[0, n + j] -= 2.0 * omega * gx
            h[1, n + j] -= 2.0 * omega * gz
            h[0, 2 * n + j] -= gz
            h[1, 2 * n + j] += gx
    for row in range(2):
        for col in range(width):
            acc = 0.0
            for m in range(n):
                acc += h[row, 2 * n + m] * jac_a[m, col]
            jac[row, col] = acc
        for j in range(n):
            jac[row, j] += h[row, j]
            jac[row, n + j] += h[row, n + j]
    jac[0, width - 2] -= 1.0
    f[0] = fx - p
    f[1] = fz + weight
