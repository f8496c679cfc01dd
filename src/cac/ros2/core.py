"""The tracking logic of the ROS 2 node, free of ROS: odometry in, velocity command out."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cac.ros2.reference import ReferenceFile

ControlFn = Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray]
"""(x, x*, u*, t) → applied u, e.g. :meth:`cac.deploy.OnnxController.control`."""


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rad) of a unit quaternion, in [0, 2π) as TurtleBot's θ; NaN if it is not finite.

    atan2 of infinities is finite (atan2(inf, -inf) = 3π/4), so a corrupt quaternion would
    otherwise become a plausible heading instead of being refused by :class:`TrackingCore`.
    """
    if not all(math.isfinite(c) for c in (x, y, z, w)):
        return math.nan
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) % (2 * math.pi)


@dataclass
class TrackingCore:
    """Follow ``reference`` with ``control``; one :meth:`tick` per control period dt.

    The reference starts at the first tick with fresh odometry. A tick publishes zero velocity
    when odometry is older than ``odom_timeout`` seconds (or missing), when the latest pose is
    not finite or (with ``max_error``) too far from the reference, when the controller raises
    or returns a non-finite u, after the reference has ended, and on :meth:`shutdown`;
    otherwise the controller's u clamped to [u_min, u_max]. Like stale odometry, a refused pose
    or command holds the reference index k, so tracking resumes where it stopped once a usable
    pose or command comes again. Every tick appends a row to :attr:`log`; its ``status`` says
    which case it was.
    """

    control: ControlFn
    reference: ReferenceFile
    u_min: np.ndarray
    u_max: np.ndarray
    odom_timeout: float = 0.5
    clock: Callable[[], float] = time.monotonic
    max_steps: int | None = None
    """L_max of the time input t = k / L_max the policy was trained with (the exported
    metadata's ``max_steps``); None uses the reference's own length, which differs for a
    reference that stopped before the horizon."""
    max_error: float | None = None
    """Position error ‖(p_x, p_y) − (p_x*, p_y*)‖ (m) beyond which a pose is refused (an odometry
    jump, a robot pushed away): the policy never saw such errors in training (its initial
    errors are within 0.1 m a coordinate), and would answer with a saturated command. None
    refuses none."""
    x: np.ndarray | None = None
    odom_time: float | None = None
    k: int = 0
    started: bool = False
    nonfinite_inputs: int = 0
    """Ticks that published zero because the latest pose was not finite."""
    far_from_reference: int = 0
    """Ticks that published zero because the pose was more than ``max_error`` from the
    reference."""
    failed_commands: int = 0
    """Ticks that published zero because the controller raised or returned a non-finite u."""
    log: list[dict[str, float | str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.max_error is not None and not 0 < self.max_error < math.inf:
            raise ValueError(f"max_error must be a positive distance in m, got {self.max_error}")

    @property
    def time_scale(self) -> int:
        """The L_max of t = k / L_max."""
        return self.reference.steps if self.max_steps is None else self.max_steps

    def on_odometry(self, p_x: float, p_y: float, theta: float) -> None:
        """Latest pose estimate (TurtleBot3 state x = [p_x, p_y, θ])."""
        self.x = np.array([p_x, p_y, theta % (2 * math.pi)], dtype=np.float64)
        self.odom_time = self.clock()

    def stale(self) -> bool:
        return self.odom_time is None or self.clock() - self.odom_time > self.odom_timeout

    def tick(self) -> np.ndarray:
        """The command for this period: (m,), always finite."""
        zero = np.zeros_like(self.u_min)
        x = self.x
        if x is None or self.stale():
            self._record(zero, "stale odometry")
            return zero
        if not np.isfinite(x).all():
            self.nonfinite_inputs += 1
            self._record(zero, "non-finite odometry")
            return zero
        self.started = True
        if self.k >= self.reference.steps:
            self._record(zero, "reference finished")
            return zero
        x_ref, u_ref = self.reference.x[self.k], self.reference.u[self.k]
        if self.max_error is not None:
            distance = math.hypot(x[0] - x_ref[0], x[1] - x_ref[1])
            if distance > self.max_error:
                self.far_from_reference += 1
                error = f"position error {distance:.3g} m"
                self._record(zero, "far from reference", x_ref, u_ref, error=error)
                return zero
        start = time.perf_counter()
        # Any failure, not only a known one: a crashed node leaves the robot on its last command.
        try:
            u = np.asarray(
                self.control(x, x_ref, u_ref, self.k / self.time_scale), dtype=np.float64
            )
        except Exception as e:
            self.failed_commands += 1
            self._record(zero, "controller error", x_ref, u_ref, error=f"{type(e).__name__}: {e}")
            return zero
        latency = time.perf_counter() - start
        # Before the clamp, which keeps NaN and would turn ±inf into a full-scale command.
        if not np.isfinite(u).all():
            self.failed_commands += 1
            self._record(zero, "non-finite command", x_ref, u_ref, latency, f"u = {u.tolist()}")
            return zero
        u = np.clip(u, self.u_min, self.u_max)
        self._record(u, "tracking", x_ref, u_ref, latency)
        self.k += 1
        return u

    def shutdown(self) -> np.ndarray:
        zero = np.zeros_like(self.u_min)
        self._record(zero, "shutdown")
        return zero

    def _record(
        self,
        u: np.ndarray,
        status: str,
        x_ref: np.ndarray | None = None,
        u_ref: np.ndarray | None = None,
        latency: float = math.nan,
        error: str = "",
    ) -> None:
        row: dict[str, float | str] = {"time": self.clock(), "k": self.k, "status": status}
        for name, values in (("x", self.x), ("x_ref", x_ref), ("u_ref", u_ref), ("u", u)):
            if values is not None:
                row.update({f"{name}{i}": float(v) for i, v in enumerate(values)})
        row["latency_ms"] = 1e3 * latency
        if error:
            row["error"] = error
        self.log.append(row)
