"""TopoFold: the `topofold` command and the project's own ROS 2 tools (launch, topic, bag)."""

from topofold import repro as _repro

__version__ = "0.1.0"

# OpenBLAS's kernels pinned before numpy loads them, so the sim gives the same numbers on every
# CPU kind that runs them (topofold/repro.py); every TopoFold package imports this first.
_repro.pin_blas_kernels()
