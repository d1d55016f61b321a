"""The sim's fabric against a textile lab's test: Peirce's cantilever (``topofold sim
cantilever``).

A strip of the jacket's fabric (its areal density: ``ClothConfig.mass_kg`` over the flat
jacket's area, one layer; the jacket mesh's 2.5 cm spacing; the same solver and substep) is
clamped and extended ``overhang_m`` past the clamp's edge; once still, the chord from the edge
to the free end makes the angle θ below the horizontal, and Peirce's bending length is

    c = L (cos(θ/2) / (8 tan θ))^(1/3)

(the standard reads L at θ = 41.5°, where c = L/2; ASTM D1388). c³ is the bending rigidity over
the weight per area, so it compares the sim's cloth with a measured fabric of any weight.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from topofold_sim.cloth import ClothConfig, PBDCloth, triangle_areas
from topofold_sim.garment import JacketParams, build_jacket_mesh

STRIP_WIDTH_M = 0.05
CLAMPED_M = 0.10
CLAMP_HEIGHT_M = 0.5


@dataclass(frozen=True)
class Cantilever:
    bend_stiffness: float
    overhang_m: float
    droop_deg: float  # the chord's angle below the horizontal
    bending_length_m: float  # Peirce's c; NaN once the strip hangs straight down


def jacket_areal_density(cfg: ClothConfig | None = None, spacing_m: float = 0.025) -> float:
    """kg/m^2 of the sim's fabric: the jacket's mass over its triangles' area."""
    cfg = cfg or ClothConfig()
    mesh = build_jacket_mesh(JacketParams(), spacing_m)
    return cfg.mass_kg / float(triangle_areas(mesh.triangles, mesh.rest).sum())


def strip_mesh(overhang_m: float, spacing_m: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
    """A flat strip from -CLAMPED_M to ``overhang_m`` along x: rest [N, 3], triangles [M, 3]
    (a grid, the diagonals alternating)."""
    xs = np.arange(-CLAMPED_M, overhang_m + 1e-9, spacing_m)
    ys = np.arange(0.0, STRIP_WIDTH_M + 1e-9, spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    rest = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    ny = len(ys)
    tris = []
    for i in range(len(xs) - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [[a, b, c], [a, c, d]] if (i + j) % 2 == 0 else [[a, b, d], [b, c, d]]
    return rest, np.array(tris, dtype=np.int64)


def cantilever(bend_stiffness: float, overhang_m: float, cfg: ClothConfig | None = None,
               settle_s: float = 4.0, dt_s: float = 1.0 / 240.0) -> Cantilever:
    """Peirce's test of the sim's fabric with this bending stiffness (module docstring)."""
    cfg = cfg or ClothConfig()
    rest, tris = strip_mesh(overhang_m)
    density = jacket_areal_density(cfg)
    strip_cfg = dataclasses.replace(cfg, bend_stiffness=bend_stiffness,
                                    mass_kg=density * float(triangle_areas(tris, rest).sum()))
    x = rest + [0.0, 0.0, CLAMP_HEIGHT_M]
    cloth = PBDCloth(tris, rest, x, strip_cfg)
    clamped = np.nonzero(rest[:, 0] <= 1e-9)[0]
    cloth.pin(clamped, x[clamped])
    for _ in range(round(settle_s / dt_s)):
        cloth.step(dt_s)
    end = cloth.x[np.isclose(rest[:, 0], rest[:, 0].max())].mean(axis=0)
    theta = math.atan2(CLAMP_HEIGHT_M - end[2], end[0])
    c = overhang_m * (math.cos(theta / 2) / (8 * math.tan(theta))) ** (1 / 3) \
        if 0 < theta < math.radians(89.5) else math.nan
    return Cantilever(bend_stiffness, overhang_m, math.degrees(theta), c)
