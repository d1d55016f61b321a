"""topofold_perception: keypoint and segmentation networks, peak decoding, occlusion rules,
graph assembly and the per-frame tracker. Its ROS nodes live in node.py."""
