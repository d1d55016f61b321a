"""topofold_dynamics: graph tensors, the corrective and predictive GNNs, training, evaluation
and the deformation Jacobian. Its ROS node lives in node.py."""

import topofold  # noqa: F401  (pins OpenBLAS's kernels before numpy loads: topofold/repro.py)
