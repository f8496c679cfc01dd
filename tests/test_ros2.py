import math
from types import SimpleNamespace

import numpy as np
import pytest

from cac.cli import main
from cac.ros2.core import TrackingCore, yaw_from_quaternion
from cac.ros2.node import NodeParameters, TrackingNode, declare_parameters
from cac.ros2.node import main as node_main
from cac.ros2.reference import ReferenceFile, load_reference, save_reference


class FakeClock:
    def __init__(self):
        self.now_s = 0.0

    def __call__(self):
        return self.now_s


class Vec:
    def __init__(self):
        self.x = self.y = self.z = 0.0


class Twist:
    def __init__(self):
        self.linear, self.angular = Vec(), Vec()


class TwistStamped:
    def __init__(self):
        self.header = SimpleNamespace(stamp=None)
        self.twist = Twist()


class FakeNode:
    def __init__(self):
        self.published, self.subscriptions, self.timers = [], {}, []
        self.declared, self.overrides = [], {}  # parameters: (name, default) in order; values

    def create_publisher(self, kind, topic, depth):
        node = self

        class Publisher:
            def publish(self, msg):
                node.published.append((topic, msg))

        return Publisher()

    def create_subscription(self, kind, topic, callback, depth):
        self.subscriptions[topic] = callback

    def create_timer(self, period, callback):
        self.timers.append((period, callback))

    def get_clock(self):
        return SimpleNamespace(now=lambda: SimpleNamespace(to_msg=lambda: "stamp"))

    def declare_parameter(self, name, default):
        self.declared.append((name, default))
        return SimpleNamespace(value=self.overrides.get(name, default))


MESSAGES = SimpleNamespace(
    Twist=Twist, TwistStamped=TwistStamped, Odometry=object, PoseStamped=object
)


def _odometry(x, y, yaw, q=None):
    q = q or SimpleNamespace(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    pose = SimpleNamespace(position=SimpleNamespace(x=x, y=y), orientation=q)
    return SimpleNamespace(pose=SimpleNamespace(pose=pose))


def _core(clock, steps=3):
    ref = ReferenceFile(
        "turtlebot",
        0.1,
        np.tile([-1.5, 1.0, math.pi], (steps + 1, 1)),
        np.tile([0.11, 0.2], (steps, 1)),
    )

    def control(x, x_ref, u_ref, t):  # u = u* + K e with a known K
        return u_ref + np.array([-(x[0] - x_ref[0]), -(x[2] - x_ref[2])])

    return TrackingCore(control, ref, np.array([0.0, -1.82]), np.array([0.22, 1.82]), 0.5, clock)


def test_yaw_from_quaternion():
    assert yaw_from_quaternion(0, 0, math.sin(0.4), math.cos(0.4)) == pytest.approx(0.8)
    assert yaw_from_quaternion(0, 0, math.sin(-0.5), math.cos(-0.5)) == pytest.approx(
        2 * math.pi - 1.0
    )


@pytest.mark.parametrize("stamped", [False, True])
def test_node_publishes_the_expected_twist_for_known_odometry(stamped):
    clock, node = FakeClock(), FakeNode()
    TrackingNode(node, _core(clock), MESSAGES, stamped=stamped, dt=0.1)
    assert node.timers[0][0] == 0.1
    node.subscriptions["/odom"](_odometry(-1.45, 1.0, math.pi + 0.1))
    clock.now_s = 0.1
    node.timers[0][1]()
    topic, msg = node.published[-1]
    twist = msg.twist if stamped else msg
    assert topic == "/cmd_vel"
    # v = 0.11 − 0.05 = 0.06; ω = 0.2 − 0.1 = 0.1.
    assert twist.linear.x == pytest.approx(0.06) and twist.angular.z == pytest.approx(0.1)
    if stamped:
        assert msg.header.stamp == "stamp"


def test_node_clamps_and_stops_on_stale_odometry_and_shutdown():
    clock, node = FakeClock(), FakeNode()
    bound = TrackingNode(node, _core(clock), MESSAGES, dt=0.1)
    tick = node.timers[0][1]
    tick()  # no odometry yet
    assert node.published[-1][1].linear.x == 0.0 and node.published[-1][1].angular.z == 0.0
    node.subscriptions["/odom"](_odometry(-3.0, 1.0, math.pi))  # far behind: v saturates
    tick()
    assert node.published[-1][1].linear.x == pytest.approx(0.22)
    clock.now_s = 0.6  # older than the 0.5 s timeout
    tick()
    assert node.published[-1][1].linear.x == 0.0
    node.subscriptions["/odom"](_odometry(-1.5, 1.0, math.pi))
    bound.shutdown()
    assert node.published[-1][1].linear.x == 0.0 and node.published[-1][1].angular.z == 0.0
    statuses = [row["status"] for row in bound.core.log]
    assert statuses == ["stale odometry", "tracking", "stale odometry", "shutdown"]


def test_node_stops_when_the_reference_ends():
    clock, node = FakeClock(), FakeNode()
    TrackingNode(node, _core(clock, steps=2), MESSAGES, dt=0.1)
    node.subscriptions["/odom"](_odometry(-1.5, 1.0, math.pi))
    for _ in range(3):
        node.timers[0][1]()
    assert [m.linear.x for _, m in node.published] == [0.11, 0.11, 0.0]


def _command(node):
    msg = node.published[-1][1]
    return msg.linear.x, msg.angular.z


@pytest.mark.parametrize(
    ("p_x", "quaternion"),
    [
        (math.nan, None),
        (math.inf, None),
        (-1.5, SimpleNamespace(x=0.0, y=0.0, z=math.nan, w=1.0)),
        (-1.5, SimpleNamespace(x=0.0, y=0.0, z=math.inf, w=1.0)),  # atan2 → a finite 3π/4
    ],
)
def test_node_publishes_zero_on_non_finite_odometry_and_recovers(p_x, quaternion):
    clock, node = FakeClock(), FakeNode()
    bound = TrackingNode(node, _core(clock), MESSAGES, dt=0.1)
    tick = node.timers[0][1]
    node.subscriptions["/odom"](_odometry(-1.5, 1.0, math.pi))
    tick()
    node.subscriptions["/odom"](_odometry(p_x, 1.0, math.pi, quaternion))
    tick()
    assert _command(node) == (0.0, 0.0)
    tick()  # the bad pose is still the latest one
    assert _command(node) == (0.0, 0.0)
    node.subscriptions["/odom"](_odometry(-1.45, 1.0, math.pi + 0.1))
    tick()
    assert _command(node) == pytest.approx((0.06, 0.1))
    core = bound.core
    assert [row["status"] for row in core.log] == [
        "tracking",
        "non-finite odometry",
        "non-finite odometry",
        "tracking",
    ]
    assert core.nonfinite_inputs == 2 and core.failed_commands == 0
    assert [row["k"] for row in core.log] == [0, 1, 1, 1] and core.k == 2  # k held, as when stale


@pytest.mark.parametrize("failure", ["nan", "inf", "raise"])
def test_node_publishes_zero_when_the_controller_fails(failure):
    clock, node = FakeClock(), FakeNode()
    core = _core(clock)
    good = core.control
    calls = []

    def control(x, x_ref, u_ref, t):
        calls.append(t)
        if len(calls) != 2:
            return good(x, x_ref, u_ref, t)
        if failure == "raise":
            raise RuntimeError("the controller's output is not finite")
        return np.array([0.1, math.nan if failure == "nan" else math.inf])  # inf would clip to 1.82

    core.control = control
    TrackingNode(node, core, MESSAGES, dt=0.1)
    node.subscriptions["/odom"](_odometry(-1.5, 1.0, math.pi))
    commands = []
    for _ in range(3):
        node.timers[0][1]()
        commands.append(_command(node))
    assert commands == [(0.11, 0.2), (0.0, 0.0), (0.11, 0.2)]
    status = "controller error" if failure == "raise" else "non-finite command"
    assert [row["status"] for row in core.log] == ["tracking", status, "tracking"]
    assert core.failed_commands == 1 and core.nonfinite_inputs == 0
    assert calls == [0.0, 1 / 3, 1 / 3]  # the failed step is retried, not skipped
    expected = "RuntimeError: the controller's output" if failure == "raise" else "u = [0.1, "
    assert core.log[1]["error"].startswith(expected) and "error" not in core.log[0]


def test_node_publishes_zero_far_from_the_reference_and_recovers():
    """A pose jump of 1.5 m is refused (the test's reference sits at p = (-1.5, 1.0)) instead of
    being answered by a saturated command; k is held and tracking resumes near the reference."""
    clock, node = FakeClock(), FakeNode()
    core = _core(clock)
    core.max_error = 1.0
    TrackingNode(node, core, MESSAGES, dt=0.1)
    tick = node.timers[0][1]
    node.subscriptions["/odom"](_odometry(-3.0, 1.0, math.pi))
    tick()
    assert _command(node) == (0.0, 0.0)
    node.subscriptions["/odom"](_odometry(-1.5, 1.8, math.pi))  # 0.8 m away: still tracked
    tick()
    assert _command(node) == pytest.approx((0.11, 0.2))
    assert [row["status"] for row in core.log] == ["far from reference", "tracking"]
    assert core.log[0]["error"] == "position error 1.5 m"
    assert core.far_from_reference == 1 and core.failed_commands == 0 and core.k == 1
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="max_error must be a positive distance"):
            TrackingCore(core.control, core.reference, core.u_min, core.u_max, max_error=bad)
    from cac.ros2.node import _max_error

    assert _max_error(0.0) is None and _max_error(1) == 1.0
    with pytest.raises(ValueError, match="parameter max_error must be >= 0"):
        _max_error(math.nan)


def test_declare_parameters_reads_typed_values():
    node = FakeNode()
    node.overrides = {"model": "tb.onnx", "odom_timeout": 0.25, "stamped": True}
    params = declare_parameters(node)
    assert params == NodeParameters(model="tb.onnx", odom_timeout=0.25, stamped=True)
    assert node.declared == [
        ("model", ""),
        ("reference", ""),
        ("stamped", False),
        ("odom_topic", "/odom"),
        ("pose_topic", ""),
        ("cmd_topic", "/cmd_vel"),
        ("odom_timeout", 0.5),
        ("max_error", 1.0),
        ("log", ""),
    ]


def test_yaw_of_a_non_finite_quaternion_is_nan():
    assert math.isnan(yaw_from_quaternion(0.0, 0.0, math.inf, 1.0))
    assert math.isnan(yaw_from_quaternion(math.nan, 0.0, 0.0, 1.0))


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_reference_files_round_trip(tmp_path, suffix, capsys):
    out = tmp_path / f"ref{suffix}"
    argv = ["reference", "--system", "turtlebot", "--out", str(out), "--pattern", "sine"]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 2
    assert "exists; choose another --out, or pass --force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    ref = load_reference(out)
    assert ref.system == "turtlebot" and ref.dt == 0.1 and ref.x.shape == (ref.steps + 1, 3)
    again = tmp_path / f"again{suffix}"
    save_reference(again, ref)
    np.testing.assert_allclose(load_reference(again).x, ref.x, rtol=1e-6)
    (tmp_path / "bad.csv").write_text("nonsense\n")
    with pytest.raises(ValueError, match="not a cac reference file"):
        load_reference(tmp_path / "bad.csv")


def test_node_main_without_ros_is_a_clear_error(capsys):
    assert node_main([]) == 2
    assert "needs ROS 2" in capsys.readouterr().err


def test_time_input_uses_the_trained_horizon_not_the_reference_length():
    # A reference that stopped after 3 steps, for a policy trained with L_max = 200: the
    # policy must see t = k / 200 as in simulation, not k / 3.
    now = [0.0]
    seen = []
    core = _core(lambda: now[0])
    core.control = lambda x, x_ref, u_ref, t: (seen.append(t), u_ref)[1]
    core.max_steps = 200
    core.on_odometry(-1.5, 1.0, math.pi)
    for _ in range(3):
        core.tick()
    assert seen == [0.0, 1 / 200, 2 / 200]
    core.max_steps = None  # without the metadata: the reference's own length, as before
    core.k, seen[:] = 1, []
    core.tick()
    assert seen == [1 / 3]
