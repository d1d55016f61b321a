"""Per-frame labels from the mesh: node pixels and visibility, and the occlusion-layer image.

Classes of the label image (``LAYER_CLASSES``): background, sleeve (a sleeve is the top fabric),
and body with 0, 1 or 2+ layers of fabric folded over it. Layers are counted with the back-layer
triangles (one per thickness of garment, whichever side faces up) by exact rasterisation; a pixel
where the arm is in front of the cloth is background. A node is visible when the fabric on top at
its pixel is the fabric around the node itself (canonical coordinates within ~1.5 mesh spacings)
and no arm is in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topofold_sim.camera import CameraConfig
from topofold_sim.garment import SLEEVE_LEFT, SLEEVE_RIGHT, JacketMesh
from topofold_sim.raster import Raster, rasterize

LAYER_CLASSES: tuple[str, ...] = ("background", "sleeve", "body_0", "body_1", "body_2plus")
BACKGROUND, SLEEVE, BODY_0, BODY_1, BODY_2PLUS = range(5)
# The fabric on top counts as the node's own within this many mesh spacings (canonical uv).
OWN_FABRIC_SPACINGS = 1.5
# Something in PyBullet's depth image this much closer than the cloth is an occluder (the arm).
OCCLUDER_MARGIN_M = 0.02


@dataclass(frozen=True)
class FrameLabels:
    """``layers`` [H, W] uint8 class ids; ``top_triangle`` [H, W] (-1 = no cloth);
    ``cloth_depth_m`` [H, W] depth of the cloth on top (inf = none)."""

    layers: np.ndarray
    top_triangle: np.ndarray
    cloth_depth_m: np.ndarray


def rasterize_cloth(mesh: JacketMesh, positions: np.ndarray, camera: CameraConfig) -> Raster:
    """The cloth rasterised in the camera image, counting the back-layer triangles over each
    pixel (``count_marked``): one pass gives the labels and the drawn cloth."""
    px, depth = camera.project(positions)
    return rasterize(px[mesh.triangles], depth[mesh.triangles], camera.width_px,
                     camera.height_px, marked=mesh.triangle_layer == 0)


def layer_labels(mesh: JacketMesh, positions: np.ndarray, camera: CameraConfig,
                 scene_depth_m: np.ndarray | None = None, raster: Raster | None = None
                 ) -> FrameLabels:
    """The occlusion-layer label image of the cloth at ``positions`` [N, 3] (table frame);
    pass the frame's ``raster`` of the same positions to save a second rasterisation."""
    r_all = raster if raster is not None else rasterize_cloth(mesh, positions, camera)
    layers = np.full((camera.height_px, camera.width_px), BACKGROUND, dtype=np.uint8)
    cloth = r_all.top >= 0
    top_part = np.where(cloth, mesh.triangle_part[np.maximum(r_all.top, 0)], -1)
    is_sleeve = cloth & np.isin(top_part, (SLEEVE_LEFT, SLEEVE_RIGHT))
    over = np.clip(r_all.count_marked - 1, 0, 2)
    layers[cloth] = (BODY_0 + over[cloth]).astype(np.uint8)
    layers[is_sleeve] = SLEEVE
    if scene_depth_m is not None:
        occluded = cloth & (scene_depth_m < r_all.depth - OCCLUDER_MARGIN_M)
        layers[occluded] = BACKGROUND
    return FrameLabels(layers=layers, top_triangle=r_all.top, cloth_depth_m=r_all.depth)


def node_visibility(mesh: JacketMesh, positions: np.ndarray, node_vertices: dict[int, int],
                    node_uv: dict[int, np.ndarray], camera: CameraConfig, labels: FrameLabels,
                    scene_depth_m: np.ndarray | None = None
                    ) -> tuple[dict[int, tuple[float, float]], dict[int, bool]]:
    """Pixel (u, v) and visibility of every node."""
    ids = list(node_vertices)
    verts = np.array([node_vertices[i] for i in ids])
    px, depth = camera.project(positions[verts])
    tri_uv = mesh.uv[mesh.triangles].mean(axis=1)  # [M, 2]
    radius = OWN_FABRIC_SPACINGS * mesh.spacing_m
    pixels: dict[int, tuple[float, float]] = {}
    visible: dict[int, bool] = {}
    h, w = labels.top_triangle.shape
    for k, nid in enumerate(ids):
        u, v = px[k]
        pixels[nid] = (float(u), float(v))
        x, y = int(np.floor(u)), int(np.floor(v))
        if not (0 <= x < w and 0 <= y < h):
            visible[nid] = False
            continue
        window = labels.top_triangle[max(0, y - 1):y + 2, max(0, x - 1):x + 2].ravel()
        window = window[window >= 0]
        own = bool(len(window)) and bool(
            (np.linalg.norm(tri_uv[window] - node_uv[nid], axis=1) <= radius).any())
        if own and scene_depth_m is not None:
            own = bool(scene_depth_m[y, x] >= depth[k] - OCCLUDER_MARGIN_M - 0.01)
        visible[nid] = own
    return pixels, visible
