"""The ROS 2 node: odometry (or a motion-capture pose) in, ``/cmd_vel`` out, at the system's dt.

Run on a TurtleBot3 (ROS 2 Humble or later, with ``pip install ".[deploy]"`` in the same
Python)::

    cac export runs/turtlebot-cac --out tb.onnx
    cac reference --system turtlebot --out ref.npz            # or a CSV
    python -m cac.ros2.node --ros-args -p model:=tb.onnx -p reference:=ref.npz \\
        -p stamped:=false -p odom_topic:=/odom -p log:=run.csv

Parameters: ``model``, ``reference``, ``stamped`` (publish TwistStamped instead of Twist),
``odom_topic``, ``pose_topic`` (a geometry_msgs/PoseStamped topic, e.g. motion capture; used
instead of odometry when set), ``cmd_topic`` (default /cmd_vel), ``odom_timeout`` (s),
``max_error`` (m, default 1.0: zero velocity while the position is farther than this from the
reference; 0.0 turns the check off, a float as ROS types it), ``log`` (CSV of x, x*, u and
per-step latency, written on shutdown).
"""

from __future__ import annotations

import csv
import math
import sys
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cac.ros2.core import TrackingCore, yaw_from_quaternion


class TrackingNode:
    """Bind a :class:`TrackingCore` to an rclpy-like ``node`` (real or fake) and messages."""

    def __init__(
        self,
        node: Any,
        core: TrackingCore,
        messages: Any,
        stamped: bool = False,
        odom_topic: str = "/odom",
        pose_topic: str | None = None,
        cmd_topic: str = "/cmd_vel",
        dt: float = 0.1,
    ) -> None:
        self.node, self.core, self.messages, self.stamped = node, core, messages, stamped
        twist_type = messages.TwistStamped if stamped else messages.Twist
        self.publisher = node.create_publisher(twist_type, cmd_topic, 10)
        if pose_topic:
            node.create_subscription(messages.PoseStamped, pose_topic, self.on_pose, 10)
        else:
            node.create_subscription(messages.Odometry, odom_topic, self.on_odometry, 10)
        self.timer = node.create_timer(dt, self.on_timer)

    def on_odometry(self, msg: Any) -> None:
        self._pose(msg.pose.pose)

    def on_pose(self, msg: Any) -> None:
        self._pose(msg.pose)

    def _pose(self, pose: Any) -> None:
        q = pose.orientation
        self.core.on_odometry(
            pose.position.x, pose.position.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)
        )

    def on_timer(self) -> None:
        self.publish(self.core.tick())

    def publish(self, u: np.ndarray) -> None:
        if self.stamped:
            msg = self.messages.TwistStamped()
            msg.header.stamp = self.node.get_clock().now().to_msg()
            twist = msg.twist
        else:
            msg = self.messages.Twist()
            twist = msg
        twist.linear.x = float(u[0])
        twist.angular.z = float(u[1])
        self.publisher.publish(msg)

    def shutdown(self) -> None:
        self.publish(self.core.shutdown())


@dataclass(frozen=True)
class NodeParameters:
    """The node's ROS parameters, with their defaults (see the module's docstring)."""

    model: str = ""
    reference: str = ""
    stamped: bool = False
    odom_topic: str = "/odom"
    pose_topic: str = ""
    cmd_topic: str = "/cmd_vel"
    odom_timeout: float = 0.5
    max_error: float = 1.0
    log: str = ""


def declare_parameters(node: Any) -> NodeParameters:
    """Declare every :class:`NodeParameters` field on ``node`` (an rclpy node) and read it back."""
    defaults = asdict(NodeParameters())
    return NodeParameters(
        **{name: node.declare_parameter(name, default).value for name, default in defaults.items()}
    )


def _max_error(value: float) -> float | None:
    """The ``max_error`` parameter: metres, 0 for no check; anything else is refused."""
    value = float(value)
    if not 0 <= value < math.inf:
        raise ValueError(f"parameter max_error must be >= 0 m (0: no check), got {value}")
    return value or None


def write_log(path: str, rows: list[dict[str, Any]]) -> None:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> int:
    try:
        import rclpy
        from geometry_msgs import msg as geometry
        from nav_msgs.msg import Odometry
    except ImportError:
        print("cac.ros2.node needs ROS 2 (rclpy) in this Python environment", file=sys.stderr)
        return 2
    from types import SimpleNamespace

    from cac.deploy import load
    from cac.ros2.reference import load_reference

    rclpy.init(args=argv)
    node = rclpy.create_node("cac_tracking")
    params = declare_parameters(node)
    controller = load(params.model, system="turtlebot")
    reference = load_reference(params.reference)
    meta = controller.metadata
    if reference.system != "turtlebot" or abs(reference.dt - meta["dt"]) > 1e-9:
        raise ValueError(
            f"{params.reference} is a {reference.system} reference with dt {reference.dt}; "
            f"the controller needs turtlebot at dt {meta['dt']}"
        )
    core = TrackingCore(
        controller.control,
        reference,
        np.asarray(meta["u_bounds"][0]),
        np.asarray(meta["u_bounds"][1]),
        float(params.odom_timeout),
        clock=lambda: node.get_clock().now().nanoseconds * 1e-9,
        max_steps=int(meta["max_steps"]),
        max_error=_max_error(params.max_error),
    )
    messages = SimpleNamespace(
        Twist=geometry.Twist,
        TwistStamped=geometry.TwistStamped,
        PoseStamped=geometry.PoseStamped,
        Odometry=Odometry,
    )
    bound = TrackingNode(
        node,
        core,
        messages,
        bool(params.stamped),
        params.odom_topic,
        params.pose_topic or None,
        params.cmd_topic,
        float(meta["dt"]),
    )
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        bound.shutdown()
        if params.log:
            write_log(params.log, core.log)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
