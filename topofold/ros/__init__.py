"""Thin ROS modules of the tools: the only place in ``topofold`` that imports rclpy."""
