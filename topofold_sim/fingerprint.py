"""The sim's fingerprint: where a seeded quick fling leaves the cloth, to the last bit.

Two machines that give the same fingerprint draw the same datasets from the same seeds (the
sim is deterministic on one machine; across machines it is so with the same numpy, scipy and
OpenBLAS kernels: ``topofold/repro.py``). ``RECORDED`` is the fingerprint of the draws the
README's figures from session 32 on were measured on; a change to the sim that moves the
cloth changes it, and then it is updated here and the datasets are drawn again.
"""

from __future__ import annotations

import hashlib

import numpy as np

SEED = 5
TICKS = 15
# sha256 of the float64 [N, 3] cloth positions after SEED's quick fling and TICKS control
# periods with the arm still, on OpenBLAS's pinned kernels (repro.PINNED_OPENBLAS_CORE;
# session 32: data/perception of seed 0 drawn with them holds truth digest b8c28e63483b79bd)
RECORDED = "8e6acbee28fd41b79a788c2fd955c82403092624135f87d682989843226baa2c"


def quick_config():
    """The quick fling's session settings: a plain drop, no drags, no sleeves moved."""
    from topofold_sim.scenarios import FlingConfig
    from topofold_sim.session import SessionConfig

    return SessionConfig(fling=FlingConfig(max_drags=0, sleeve_across_probability=0.0))


def positions_sha256(seed: int = SEED, ticks: int = TICKS) -> str:
    """sha256 of the cloth's positions after ``seed``'s quick fling (``quick_config``) and
    ``ticks`` control periods with the arm still."""
    from topofold_sim.session import SimSession

    session = SimSession(quick_config())
    try:
        session.reset(seed)
        for _ in range(ticks):
            session.step(np.zeros(7), False)
        return hashlib.sha256(session.bench.cloth_positions().tobytes()).hexdigest()
    finally:
        session.close()
