"""The robot the controller talks to: a backend protocol, the simulated robot, a replay.

Timing convention (fixed project-wide). Step k spans ``[k T, (k + 1) T)``; the
command ``u(k)`` is held over it. The measurement that the controller receives
at the start of step k is::

    z(k) = (q(k), f(x(k), u(k-1), p(k), r(k))) + noise        (nz = nq + 2,)

with ``f`` the ankle force (:meth:`Robot.ankle_force`), ``u(-1) = 0`` and
``p(k), r(k)`` the push at time ``k T``. The noise is Gaussian with covariance
``diag(noise_std^2)``, the paper's ``T = diag(0.01^2)`` by default.

The simulated robot integrates the same model as the controller's (ABA, as
:meth:`Robot.acceleration`) by RK4 at ``substeps / T`` (1 kHz by default) with
the torque held, rather than the controller's one semi-implicit Euler step: the
controller never sees the exact discrete model it was designed on. A fall is
checked at every substep as :meth:`Robot.fell` does (a joint beyond its limit,
the centre of pressure off the sole or the foot lifting). Compiled kernels
around each of RK4's Pinocchio calls do the rest: written with the public
methods, the simulator took 1.5 ms per control step, five times the
controller's.

A :class:`Backend` is whatever sits behind the loop: this simulator, a replayed
log (:class:`ReplayBackend`) or, later, hardware.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numba
import numpy as np
import pinocchio as pin

from rt_balance.robot import Robot, _momentum_rate, _rk4_point_kernel, _torque_terms_kernel

__all__ = [
    "Backend",
    "PushProfile",
    "ReplayBackend",
    "SimulatedRobot",
    "Truth",
]

log = logging.getLogger(__name__)

PAPER_NOISE_STD = 0.01
"""Standard deviation of every measurement channel (the paper's T = diag(0.01^2))."""


@dataclass(frozen=True)
class Truth:
    """The simulated robot's true state and push at the current step.

    Attributes:
        x: (nx,) state. p: push [N]. r: push location [m].
    """

    x: np.ndarray
    p: float
    r: float


@dataclass(frozen=True)
class PushProfile:
    """A push over time: pulses of constant force, and an initial velocity.

    Attributes:
        pulses: ``(start, end, p, r)`` [s, s, N, m], non-overlapping; the push is
            ``p`` at ``r`` for ``start <= t < end`` and zero elsewhere.
        v0: (nv,) initial joint velocities [rad/s] (an instantaneous push), or None.
        name: A short description for logs and summaries.
    """

    pulses: tuple[tuple[float, float, float, float], ...] = ()
    v0: tuple[float, ...] | None = None
    name: str = "none"

    def __post_init__(self) -> None:
        last = -math.inf
        for start, end, p, r in sorted(self.pulses):
            if not all(math.isfinite(v) for v in (start, p, r)) or math.isnan(end):
                raise ValueError(f"push pulse {(start, end, p, r)} is not finite.")
            if end <= start:
                raise ValueError(
                    f"push pulse from {start} s must end after it starts, not {end} s."
                )
            if start < last:
                raise ValueError("push pulses must not overlap.")
            last = end
        if self.v0 is not None and not all(math.isfinite(v) for v in self.v0):
            raise ValueError(f"initial velocity {self.v0} is not finite.")

    @classmethod
    def constant(cls, p: float, r: float, start: float = 0.0) -> PushProfile:
        """A push ``p`` [N] at ``r`` [m] from ``start`` [s] on, for ever."""
        return cls(((start, math.inf, p, r),), name=f"constant {p:g} N at {r:g} m")

    @classmethod
    def pulse(cls, p: float, r: float, duration: float, start: float = 0.0) -> PushProfile:
        """A push ``p`` [N] at ``r`` [m] for ``duration`` [s] from ``start`` [s]."""
        return cls(
            ((start, start + duration, p, r),),
            name=f"pulse {p:g} N at {r:g} m for {duration:g} s",
        )

    @classmethod
    def sequence(
        cls, pushes: Sequence[float], r: float, hold: float = 2.0, start: float = 0.0
    ) -> PushProfile:
        """Constant pushes one after another, each held ``hold`` [s] (the last for ever).

        The paper's robustness test (Figs. 13-16) is ``sequence((15, 45, 25), head)``.
        """
        pulses = []
        for i, p in enumerate(pushes):
            t0 = start + i * hold
            t1 = math.inf if i == len(pushes) - 1 else t0 + hold
            pulses.append((t0, t1, float(p), float(r)))
        sizes = "/".join(f"{p:g}" for p in pushes)
        return cls(tuple(pulses), name=f"sequence {sizes} N at {r:g} m, {hold:g} s each")

    @classmethod
    def impulse(cls, v0: Sequence[float]) -> PushProfile:
        """An instantaneous push: the robot starts upright with velocities ``v0`` [rad/s]."""
        v = tuple(float(a) for a in v0)
        return cls((), v, name=f"impulse v0 = {', '.join(f'{a:g}' for a in v)} rad/s")

    def steady(self, t0: float, t1: float) -> bool:
        """Whether no pulse starts or ends in ``(t0, t1]`` [s]: the push is ``at(t0)`` all along."""
        return not any(t0 < start <= t1 or t0 < end <= t1 for start, end, _, _ in self.pulses)

    def at(self, t: float) -> tuple[float, float]:
        """The push ``(p, r)`` [N, m] at time ``t`` [s]; ``(0, r)`` between pulses.

        Between pulses ``r`` keeps the location of the nearest earlier pulse (of the
        first pulse before any), so that a zero push has a location on the link.
        """
        r = self.pulses[0][3] if self.pulses else 0.0
        for start, end, p, loc in self.pulses:
            if t < start:
                break
            r = loc
            if t < end:
                return p, loc
        return 0.0, r


@runtime_checkable
class Backend(Protocol):
    """Whatever the loop drives: a simulator, a replayed log, hardware.

    ``reset`` returns the first measurement z(0); ``apply(u(k))`` holds u(k) for
    one period and returns z(k + 1) (the module's timing convention).
    """

    T: float

    def reset(self) -> np.ndarray:
        """Start again; return z(0), shape (nz,)."""
        ...

    def apply(self, u: np.ndarray) -> np.ndarray:
        """Hold u (nu,) for one period; return the next measurement (nz,)."""
        ...

    @property
    def truth(self) -> Truth | None:
        """The true state and push at the current step, when known (simulation)."""
        ...

    @property
    def fallen(self) -> str | None:
        """Why the robot fell, or None while it stands."""
        ...

    @property
    def done(self) -> bool:
        """True when the backend has nothing more to give (a replay at its end)."""
        ...


@dataclass
class SimulatedRobot:
    """The robot model integrated finely, pushed and measured with noise.

    Args:
        robot: The model.
        push: The push over time.
        seed: Seed of the measurement noise.
        noise_std: (nz,) or scalar standard deviation of the measurement noise
            [rad, rad, N, N]; 0 for exact measurements.
        substeps: RK4 substeps per period T (10: 1 kHz).
        x0: (nx,) initial state (default upright, with the push's v0).
        tilt_tolerance: How far [m] the centre of pressure may pass a sole edge
            before the foot counts as tilted (0: :meth:`Robot.fell` exactly). A
            CoP a fraction of a millimetre past the toe for a few milliseconds
            turns the foot by a negligible angle; this lets a study say how much
            such excursions matter. The foot lifting is a fall whatever it is.
        force_offset: ``(f_x, f_z)`` [N] added to every measured ankle force: a
            force sensor's offset (the robot is still the model).
    """

    robot: Robot
    push: PushProfile = field(default_factory=PushProfile)
    seed: int = 0
    noise_std: float | np.ndarray = PAPER_NOISE_STD
    substeps: int = 10
    x0: np.ndarray | None = None
    tilt_tolerance: float = 0.0
    force_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        robot = self.robot
        if self.substeps < 1:
            raise ValueError(f"substeps must be at least 1, got {self.substeps}.")
        if not (math.isfinite(self.tilt_tolerance) and self.tilt_tolerance >= 0.0):
            raise ValueError(
                f"tilt_tolerance must be a non-negative length, not {self.tilt_tolerance}."
            )
        self.T = robot.T
        self.nz = robot.nq + 2
        std = np.broadcast_to(np.asarray(self.noise_std, dtype=float), (self.nz,)).copy()
        if not np.all(np.isfinite(std)) or np.any(std < 0.0):
            raise ValueError(f"noise_std must be finite and non-negative, got {self.noise_std}.")
        self._std = std
        offset = np.asarray(self.force_offset, dtype=float)
        if offset.shape != (2,) or not np.all(np.isfinite(offset)):
            raise ValueError(f"force_offset must be two finite forces, not {self.force_offset}.")
        self._offset = np.concatenate((np.zeros(robot.nq), offset))
        if self.push.v0 is not None and len(self.push.v0) != robot.nv:
            raise ValueError(f"initial velocity needs {robot.nv} values, got {len(self.push.v0)}.")
        for _, _, p, r in self.push.pulses:
            robot.check_push(p, r)
        # The substeps' scratch: a stage's q, v, torque and push terms, RK4's rates.
        n = robot.nq
        self._scratch = (np.empty(n), np.empty(n), np.empty(n), np.empty((n, n + 2)))
        self._scratch += (np.empty((4, robot.nx)),)
        foot = robot.foot
        self._fall_args = (robot._segments, robot._weight, foot.ankle_height, foot.heel, foot.toe)
        self._fall_args += (robot.q_lower, robot.q_upper)
        self.reset()

    # --------------------------------------------------------------- protocol

    def reset(self) -> np.ndarray:
        """Start upright (or at x0) at time 0; return z(0)."""
        robot = self.robot
        self._rng = np.random.default_rng(self.seed)
        if self.x0 is not None:
            x = np.array(self.x0, dtype=float)
            if x.shape != (robot.nx,) or not np.all(np.isfinite(x)):
                raise ValueError(f"x0 must be a finite ({robot.nx},) state.")
        else:
            x = np.zeros(robot.nx)
            if self.push.v0 is not None:
                x[robot.nq :] = self.push.v0
        self.x = x
        self.k = 0
        self.u_prev = np.zeros(robot.nu)
        self._fallen: str | None = None
        self.fall_time: float | None = None
        self._check_fall(x, self.u_prev, 0.0)
        return self._measure()

    def apply(self, u: np.ndarray) -> np.ndarray:
        """Hold u(k) for T (saturated to the torque box), step to k+1, return z(k+1)."""
        robot = self.robot
        u = np.asarray(u, dtype=float)
        if u.shape != (robot.nu,):
            raise ValueError(f"torque must have shape ({robot.nu},), got {u.shape}.")
        if not math.isfinite(sum(u.tolist())):
            log.warning("non-finite torque %s at step %d: applying zero", u, self.k)
            u = np.zeros(robot.nu)
        u = np.minimum(np.maximum(u, -robot.u_max), robot.u_max)
        h = self.T / self.substeps
        t = self.k * self.T
        # The stages' push: one look-up when no pulse starts or ends within the
        # step (by a margin that leaves the stage times' rounding to at()).
        push = self.push.at(t) if self.push.steady(t, t + 1.001 * self.T) else None
        x = self.x
        for j in range(self.substeps):
            x = self._substep(x, u, t + j * h, h, push)
        self.x = x
        self.k += 1
        self.u_prev = u
        # The end of the held interval: u(k) with the push just before (k+1) T (a
        # push that ends at (k+1) T meets u(k+1) at the next step's first check).
        t = self.k * self.T
        push_time = math.nextafter(t, 0.0)
        if self._fallen is None:
            p, r = self.push.at(push_time)
            a = self._accelerations(x, u, p, r)
            q, v = self._scratch[:2]
            if a is None or _fall_kernel(q, v, a, u, p, self._edge(), self._fall_args):
                self._check_fall(x, u, t, push_time)
        return self._measure()

    @property
    def truth(self) -> Truth:
        """True state and push at the current step k."""
        p, r = self.push.at(self.k * self.T)
        return Truth(self.x.copy(), p, r)

    @property
    def fallen(self) -> str | None:
        """Why the robot fell (first reason), or None."""
        return self._fallen

    @property
    def done(self) -> bool:
        """A simulation never runs out."""
        return False

    @property
    def time(self) -> float:
        """Current time k T [s]."""
        return self.k * self.T

    # --------------------------------------------------------------- internals

    def _substep(
        self, x: np.ndarray, u: np.ndarray, t: float, h: float, push: tuple[float, float] | None
    ) -> np.ndarray:
        """The fall check at ``(x, t)``, then one RK4 step of ``(q, v)' = (v, a(q, v, u, p, r))``.

        Over ``[t, t + h]`` with the push of each stage's time (``push``: the
        push ``(p, r)`` at every stage; None: looked up at each); returns the
        next state (nx,). A non-finite state is kept as it is, and a step to
        one marks the fall "diverged". The fall check is :func:`_fall_kernel`
        on the first stage's accelerations, with :meth:`_check_fall`'s exact
        verdict wherever it is near a fall.
        """
        robot, (q, v, tau, _, rates) = self.robot, self._scratch
        chain, link = robot._chain, robot.push_link
        p, r = push or self.push.at(t)
        a = self._accelerations(x, u, p, r)
        if a is None:
            self._check_fall(x, u, t)
            return x
        near = self._fallen is None and _fall_kernel(q, v, a, u, p, self._edge(), self._fall_args)
        x_next = np.empty(robot.nx)
        for stage, c in ((1, 0.5), (2, 0.5), (3, 1.0)):
            if push is None:
                p, r = self.push.at(t + c * h)
            _rk4_point_kernel(x, rates, stage, a, h, u, p, r, chain, link, q, v, tau, x_next)
            a = pin.aba(robot.model, robot.data, q, v, tau)
        _rk4_point_kernel(x, rates, 4, a, h, u, p, r, chain, link, q, v, tau, x_next)
        if near:  # after the stages: the exact check calls ABA on the robot's data too
            self._check_fall(x, u, t)
        if not math.isfinite(sum(x_next.tolist())):
            self._mark_fall("the simulation diverged (non-finite state)", t)
            return x
        return x_next

    def _edge(self) -> float:
        """The tilt margin [m] under which :func:`_fall_kernel` defers to the exact check."""
        return 1e-9 - self.tilt_tolerance

    def _accelerations(self, x: np.ndarray, u: np.ndarray, p: float, r: float) -> np.ndarray | None:
        """ABA's accelerations (nv,) at ``x`` (nx,) under ``u`` and the push; None if not finite.

        The point's ``q``, ``v`` and torque are left in the scratch, and the
        accelerations are the robot's data (the next ABA call overwrites them).
        """
        robot, (q, v, tau, w, _) = self.robot, self._scratch
        if not _torque_terms_kernel(
            x, u, p, r, robot._chain, robot.push_link, robot._r_limit, q, v, tau, w
        ):
            return None
        return pin.aba(robot.model, robot.data, q, v, tau)

    def _check_fall(
        self, x: np.ndarray, u: np.ndarray, t: float, push_time: float | None = None
    ) -> None:
        """Mark a fall at time t [s], the push taken at ``push_time`` (default t)."""
        if self._fallen is not None:
            return
        p, r = self.push.at(t if push_time is None else push_time)
        try:
            reason = self.robot.fell(x, u, p, r)
            if (
                reason is not None
                and reason.startswith("foot tilted")
                and self.robot.tilt_margin(x, u, p, r) >= -self.tilt_tolerance
            ):
                reason = None
        except ValueError:
            reason = "the simulation diverged (non-finite state)"
        if reason is not None:
            self._mark_fall(reason, t)

    def _mark_fall(self, reason: str, t: float) -> None:
        if self._fallen is None:
            self._fallen = reason
            self.fall_time = t
            log.info("fell at %.3f s: %s", t, reason)

    def _measure(self) -> np.ndarray:
        """z(k) = (q(k), f(x(k), u(k-1), p(k), r(k)) + force_offset) + noise."""
        robot = self.robot
        p, r = self.push.at(self.k * self.T)
        a = self._accelerations(self.x, self.u_prev, p, r)
        z = np.full(self.nz, math.nan)
        z[: robot.nq] = self.x[: robot.nq]
        if a is not None:
            q, v = self._scratch[:2]
            z[robot.nq :] = _ankle_force_kernel(q, v, a, p, robot._segments, robot._weight)
        return z + self._offset + self._std * self._rng.standard_normal(self.nz)


@dataclass
class ReplayBackend:
    """Measurements played back from a log; the commands are recorded, not acted on.

    Args:
        zs: (K, nz) the measurements z(0), ..., z(K-1).
        T: Period [s].
        truths: Optional per-step truth, K entries.
    """

    zs: np.ndarray
    T: float = 0.01
    truths: Sequence[Truth] | None = None

    def __post_init__(self) -> None:
        self.zs = np.asarray(self.zs, dtype=float)
        if self.zs.ndim != 2 or self.zs.shape[0] < 1:
            raise ValueError(
                f"a replay needs a (K, nz) array of measurements, got {self.zs.shape}."
            )
        if self.truths is not None and len(self.truths) != self.zs.shape[0]:
            raise ValueError("a replay needs one truth per measurement.")
        self.k = 0
        self.commands: list[np.ndarray] = []

    def reset(self) -> np.ndarray:
        """Back to the first measurement."""
        self.k = 0
        self.commands = []
        return self.zs[0].copy()

    def apply(self, u: np.ndarray) -> np.ndarray:
        """Record u; return the next logged measurement (the last one again at the end)."""
        self.commands.append(np.asarray(u, dtype=float).copy())
        self.k = min(self.k + 1, self.zs.shape[0] - 1)
        return self.zs[self.k].copy()

    @property
    def truth(self) -> Truth | None:
        """The logged truth of the current step, if any."""
        return None if self.truths is None else self.truths[self.k]

    @property
    def fallen(self) -> str | None:
        """A replay cannot tell."""
        return None

    @property
    def done(self) -> bool:
        """True once every logged measurement has been handed out."""
        return len(self.commands) >= self.zs.shape[0] - 1


@numba.njit(cache=True)
def _fall_kernel(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, u: np.ndarray, p: float, edge: float, limits: tuple
) -> bool:
    """Whether the point may have fallen: a joint beyond its limit or the foot near tilting.

    At ``q``, ``v`` (nq,) with ABA's ``a`` (nv,) under the torque ``u``
    (nu,) and the push ``p`` [N]: the ankle force in closed form (the robot's
    ``_com_force_kernel``, without its Jacobian; Pinocchio's centre of mass
    to about 1e-13), then :meth:`Robot.cop`'s centre of pressure and
    :meth:`Robot.tilt_margin`'s distance to the nearer sole edge, near a tilt
    below ``edge`` [m] (``1e-9 - tilt_tolerance``). ``limits``: the robot's
    segments [kg m] and weight [N], the foot's ankle height, heel and toe [m],
    the joints' lower and upper limits (nq,) [rad].
    """
    segments, weight, ankle_height, heel, toe, lower, upper = limits
    for i in range(q.shape[0]):
        if not lower[i] <= q[i] <= upper[i]:
            return True
    fx, fz = _ankle_force_kernel(q, v, a, p, segments, weight)
    if not fz > 0.0:
        return True
    c = (u[0] - ankle_height * fx) / fz
    return min(c - heel, toe - c) < edge


@numba.njit(cache=True)
def _ankle_force_kernel(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, p: float, segments: np.ndarray, weight: float
) -> tuple[float, float]:
    """:meth:`Robot.ankle_force` ``(f_x, f_z)`` [N] at ``q``, ``v`` (nq,) with ABA's ``a`` (nv,).

    ``m a_com - (p, 0) + (0, weight)`` with the centre of mass's acceleration
    in closed form (the robot's ``_momentum_rate``; ``segments`` (nq, 2) [kg m],
    ``weight`` [N]).
    """
    fx, fz = _momentum_rate(q, v, a, segments)
    return fx - p, fz + weight
