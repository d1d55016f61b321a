"""``topofold launch``: start a node graph from a YAML profile, one supervised process per node.

The ROS-free replacement of ``ros2 launch`` (no launch_ros on PyPI): :mod:`.profile` loads and
validates profiles, :mod:`.supervisor` runs and stops the processes, :mod:`.cli` is the command.
"""
