"""topofold_control: fold planner, four-stage trajectories with slip refinement, the Jacobian
control law, Panda kinematics (pinocchio) and safety. Its ROS node lives in node.py."""

import topofold  # noqa: F401  (pins OpenBLAS's kernels before numpy loads: topofold/repro.py)
