"""ROS 2 nodes of topofold_control besides the controller (``topofold_control.node``)."""
