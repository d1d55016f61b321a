"""topofold_perception: keypoint and segmentation networks, peak decoding, occlusion rules,
graph assembly and the per-frame tracker. Its ROS nodes live in node.py."""

import topofold  # noqa: F401  (pins OpenBLAS's kernels before numpy loads: topofold/repro.py)
