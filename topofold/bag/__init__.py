"""rosbag2-compatible MCAP bags (a folder with ``metadata.yaml`` + ``<name>_0.mcap``), free of ROS.

The core writes and reads raw CDR messages with the ``mcap`` library; the rclpy parts (recorder,
player) live in :mod:`topofold.ros.bag_record` and :mod:`topofold.ros.bag_play`.
"""

from topofold.bag.errors import BagError
from topofold.bag.metadata import BagMetadata, FileInfo, QosProfile, TopicInfo
from topofold.bag.reader import BagMessage, BagReader
from topofold.bag.writer import BagWriter, WriterConfig

__all__ = [
    "BagError",
    "BagMessage",
    "BagMetadata",
    "BagReader",
    "BagWriter",
    "FileInfo",
    "QosProfile",
    "TopicInfo",
    "WriterConfig",
]
