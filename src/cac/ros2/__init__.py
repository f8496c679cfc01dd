"""ROS 2 deployment of an exported TurtleBot3 controller (rclpy is imported only by ``main``).

The node logic (:class:`~cac.ros2.core.TrackingCore`) is plain Python and is tested without ROS;
the node (:class:`~cac.ros2.node.TrackingNode`) binds it to any rclpy-like node object;
:func:`~cac.ros2.node.main` starts it with rclpy.
"""
