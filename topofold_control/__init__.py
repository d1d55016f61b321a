"""topofold_control: fold planner, four-stage trajectories with slip refinement, the Jacobian
control law, Panda kinematics (pinocchio) and safety. Its ROS node lives in node.py."""
