"""topofold_dynamics: graph tensors, the corrective and predictive GNNs, training, evaluation
and the deformation Jacobian. Its ROS node lives in node.py."""
