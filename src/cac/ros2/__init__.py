"""ROS 2 deployment of an exported TurtleBot3 controller (rclpy is imported only by ``main``).

The node logic (:class:`TrackingCore`) is plain Python and is tested without ROS; the node
(:class:`TrackingNode`) binds it to any rclpy-like node object; :func:`main` starts it with rclpy.
"""
