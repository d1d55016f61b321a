"""Small ROS 2 nodes of the tools package (demo nodes used by launch profiles and tests)."""
