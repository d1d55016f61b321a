"""topofold_sim: the PyBullet bench (jacket mesh, Franka Panda, overhead camera), ground-truth
graphs and labels, seeded scenarios and dataset generation. Its ROS node lives in node.py."""

import topofold  # noqa: F401  (pins OpenBLAS's kernels before numpy loads: topofold/repro.py)
