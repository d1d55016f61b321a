"""Exact triangle rasterisation in numpy: coverage counts and the nearest triangle per pixel.

Pixel (x, y) covers [x, x+1) x [y, y+1) and is sampled at its centre (x + 0.5, y + 0.5). The
top-left fill rule assigns a pixel centre on a shared edge to exactly one of the two triangles,
so layer counts do not double shared edges (OpenCV's fillConvexPoly does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Triangles are rasterised in buckets of square tiles of these sizes (pixels); larger ones
# one at a time.
_TILES_PX = (5, 8, 12, 20, 32)


@dataclass(frozen=True)
class Raster:
    """``count`` [H, W] number of triangles covering each pixel centre; ``top`` [H, W] index
    of the nearest (smallest depth) covering triangle or -1; ``depth`` [H, W] its depth (m,
    inf where empty)."""

    count: np.ndarray
    top: np.ndarray
    depth: np.ndarray


def _fragments(tri_px: np.ndarray, tile: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray]:
    """(triangle index, x, y, barycentric weights [F, 3]) of every covered pixel centre."""
    t = len(tri_px)
    lo = np.floor(tri_px.min(axis=1) - 0.5).astype(np.int64)  # [T, 2]
    offs = np.arange(tile)
    xs = lo[:, 0:1] + offs[None, :]  # [T, tile]
    ys = lo[:, 1:2] + offs[None, :]
    px = np.broadcast_to(xs[:, None, :], (t, tile, tile)) + 0.5
    py = np.broadcast_to(ys[:, :, None], (t, tile, tile)) + 0.5
    a, b, c = tri_px[:, 0], tri_px[:, 1], tri_px[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sign = np.where(area < 0, -1.0, 1.0)

    def edge(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = ((p1[:, 0] - p0[:, 0])[:, None, None] * (py - p0[:, 1][:, None, None])
             - (p1[:, 1] - p0[:, 1])[:, None, None] * (px - p0[:, 0][:, None, None]))
        w = w * sign[:, None, None]
        # Top-left rule in image coordinates (y down) for the sign-normalised triangle.
        dx = (p1[:, 0] - p0[:, 0]) * sign
        dy = (p1[:, 1] - p0[:, 1]) * sign
        top_left = (dy < 0) | ((dy == 0) & (dx > 0))
        return w, top_left

    w0, tl0 = edge(b, c)
    w1, tl1 = edge(c, a)
    w2, tl2 = edge(a, b)

    def ok(w: np.ndarray, tl: np.ndarray) -> np.ndarray:
        return (w > 0) | ((w == 0) & tl[:, None, None])

    inside = ok(w0, tl0) & ok(w1, tl1) & ok(w2, tl2) & (np.abs(area) > 1e-12)[:, None, None]
    ti, iy, ix = np.nonzero(inside)
    denom = np.abs(area)[ti]
    bary = np.stack([w0[ti, iy, ix], w1[ti, iy, ix], w2[ti, iy, ix]], axis=1) / denom[:, None]
    return ti, xs[ti, ix], ys[ti, iy], bary


def rasterize(tri_px: np.ndarray, tri_depth: np.ndarray, width: int, height: int) -> Raster:
    """Rasterise triangles [T, 3, 2] (pixel coordinates) with vertex depths [T, 3] (m)."""
    tri_px = np.asarray(tri_px, dtype=float)
    tri_depth = np.asarray(tri_depth, dtype=float)
    count = np.zeros(width * height, dtype=np.int32)
    depth = np.full(width * height, np.inf)
    top = np.full(width * height, -1, dtype=np.int64)
    if len(tri_px) == 0:
        return Raster(count.reshape(height, width), top.reshape(height, width),
                      depth.reshape(height, width))
    # A tile starting at floor(min - 0.5) must reach past max: extent + 2 pixels suffice.
    need = (tri_px.max(axis=1) - tri_px.min(axis=1)).max(axis=1) + 2.0
    bucket = np.searchsorted(np.asarray(_TILES_PX), need)
    parts = []
    for b, tile in enumerate(_TILES_PX):
        members = np.nonzero(bucket == b)[0]
        if len(members):
            ti, x, y, bary = _fragments(tri_px[members], tile)
            parts.append((members[ti], x, y, bary))
    extent = need
    large = np.nonzero(bucket == len(_TILES_PX))[0]
    for k in large:  # rare: a triangle seen very close, or stretched
        tile = int(np.ceil(extent[k])) + 3
        ti, x, y, bary = _fragments(tri_px[k:k + 1], tile)
        parts.append((np.full(len(ti), k), x, y, bary))
    tri_idx = np.concatenate([p[0] for p in parts])
    xs = np.concatenate([p[1] for p in parts])
    ys = np.concatenate([p[2] for p in parts])
    bary = np.concatenate([p[3] for p in parts])
    keep = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
    tri_idx, xs, ys, bary = tri_idx[keep], xs[keep], ys[keep], bary[keep]
    pix = ys * width + xs
    # Barycentric weight k belongs to the vertex opposite edge k: (b,c)->a, (c,a)->b, (a,b)->c.
    z = (bary * tri_depth[tri_idx]).sum(axis=1)
    np.add.at(count, pix, 1)
    order = np.lexsort((tri_idx, z, pix))
    first = np.unique(pix[order], return_index=True)[1]
    winners = order[first]
    top[pix[winners]] = tri_idx[winners]
    depth[pix[winners]] = z[winners]
    return Raster(count.reshape(height, width), top.reshape(height, width),
                  depth.reshape(height, width))
