"""Drawing the cloth ourselves from the label raster, and compositing it over PyBullet's image
of the table and the arm.

One exact rasterisation of the cloth per frame (:func:`topofold_sim.labels.rasterize_cloth`)
gives the occlusion labels *and* the cloth's pixels: each pixel's texture coordinate is the
barycentric blend of its top triangle's, shaded by a Lambert term on the triangle's normal
(two-sided fabric); with a look's ``occlusion`` > 0, darkened where nearer fabric rises
over the pixel within a few pixels
(:func:`occlusion`: screen-space ambient occlusion on the cloth's depth, so the lower side of
an upper layer's edge and the bottom of a deep wrinkle are darker, as under a room's diffuse
light). Flat layers of one colour lie parallel: under the Lambert term alone a sleeve laid
on the body had the body's shade to the pixel, and its edge was not in the image at all.
PyBullet then only draws the table and the arm, and that background is reused while the arm
does not move. Copying the cloth into a PyBullet soft body and letting
TinyRenderer draw it cost ~22 + 40 ms per frame here; this costs a few.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topofold_sim.appearance import TEXTURE_PX, Appearance, texture_image
from topofold_sim.garment import JacketMesh, texture_coordinates
from topofold_sim.raster import Raster

# Segmentation id of cloth pixels in a Frame (PyBullet body ids are small non-negative ints).
CLOTH_SEGMENTATION_ID = 1_000_000
AMBIENT = 0.45
DIFFUSE = 0.55
# Ambient occlusion: the rise of nearer fabric within OCCLUSION_RADIUS_PX, less
# OCCLUSION_DEADBAND_M (a gentle slope's own rise over the radius), over OCCLUSION_FULL_M
# gives the occlusion in [0, 1]; it takes up to the look's ``occlusion`` of the light.
OCCLUSION_RADIUS_PX = 3
OCCLUSION_DEADBAND_M = 0.003
OCCLUSION_FULL_M = 0.006


def occlusion(depth_m: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[H, W] in [0, 1]: how far nearer cloth within ``OCCLUSION_RADIUS_PX`` rises over each
    cloth pixel (0 off the cloth), softened over a pixel."""
    if not mask.any():
        return np.zeros(mask.shape, dtype=np.float32)
    far = float(depth_m[mask].max())
    d = np.where(mask, depth_m, far).astype(np.float32)
    r = OCCLUSION_RADIUS_PX
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    rise = d - cv2.erode(d, disc)  # erode = the nearest depth around the pixel
    occ = np.clip((rise - OCCLUSION_DEADBAND_M) / OCCLUSION_FULL_M, 0.0, 1.0)
    occ = cv2.GaussianBlur(occ, (3, 3), 0)
    return np.where(mask, occ, 0.0).astype(np.float32)


@dataclass(frozen=True)
class ClothImage:
    """``rgb`` [H, W, 3] uint8 (0 where no cloth), ``mask`` [H, W] bool, ``depth_m`` [H, W]."""

    rgb: np.ndarray
    mask: np.ndarray
    depth_m: np.ndarray


class ClothPainter:
    """Shades the cloth pixels of a raster with the garment's texture and the light."""

    def __init__(self, mesh: JacketMesh, look: Appearance) -> None:
        self._mesh = mesh
        self._tc = texture_coordinates(mesh)
        self._texture = texture_image(mesh.params, look)
        light = np.asarray(look.light_direction, dtype=float)
        self._light = light / np.linalg.norm(light)
        self._occlusion = float(look.occlusion)

    def paint(self, raster: Raster, positions: np.ndarray) -> ClothImage:
        mask = raster.top >= 0
        h, w = mask.shape
        rgb = np.zeros((h, w, 3), dtype=np.uint8)
        tri = raster.top[mask]
        if len(tri) == 0:
            return ClothImage(rgb=rgb, mask=mask, depth_m=raster.depth)
        verts = self._mesh.triangles[tri]  # [K, 3]
        bary = raster.bary[mask].astype(float)  # [K, 3]
        tc = np.einsum("kj,kjc->kc", bary, self._tc[verts])
        col = np.clip(((1.0 - tc[:, 1]) * TEXTURE_PX).astype(np.int64), 0, TEXTURE_PX - 1)
        row_u = np.clip((tc[:, 0] * TEXTURE_PX).astype(np.int64), 0, TEXTURE_PX - 1)
        colour = self._texture[col, row_u]
        a, b, c = (positions[self._mesh.triangles[:, k]] for k in range(3))
        normals = np.cross(b - a, c - a)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        lambert = np.abs(normals @ self._light)[tri]
        shade = AMBIENT + DIFFUSE * lambert
        if self._occlusion > 0:
            shade = shade * (1.0 - self._occlusion * occlusion(raster.depth, mask)[mask])
        rgb[mask] = np.clip(colour * shade[:, None] * 255.0, 0, 255).astype(np.uint8)
        return ClothImage(rgb=rgb, mask=mask, depth_m=raster.depth)


def composite(background_rgb: np.ndarray, background_depth_m: np.ndarray,
              background_seg: np.ndarray, cloth: ClothImage
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cloth drawn where it is nearer the camera than the background (the arm above it
    hides it): (rgb, depth, segmentation)."""
    front = cloth.mask & (cloth.depth_m < background_depth_m)
    rgb = np.where(front[..., None], cloth.rgb, background_rgb)
    depth = np.where(front, cloth.depth_m, background_depth_m).astype(np.float32)
    seg = np.where(front, CLOTH_SEGMENTATION_ID, background_seg).astype(np.int32)
    return rgb, depth, seg
