"""TopoFold: the `topofold` command and the project's own ROS 2 tools (launch, topic, bag)."""

__version__ = "0.1.0"
