"""Exact triangle rasterisation in numpy: coverage counts and the nearest triangle per pixel.

Pixel (x, y) covers [x, x+1) x [y, y+1) and is sampled at its centre (x + 0.5, y + 0.5). The
top-left fill rule assigns a pixel centre on a shared edge to exactly one of the two triangles,
so layer counts do not double shared edges (OpenCV's fillConvexPoly does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

# Triangles are rasterised in buckets of square tiles of these sizes (pixels); larger ones
# one at a time.
_TILES_PX = (5, 8, 12, 20, 32)


@dataclass(frozen=True)
class Raster:
    """``count`` [H, W] number of triangles covering each pixel centre; ``top`` [H, W] index
    of the nearest (smallest depth) covering triangle or -1; ``depth`` [H, W] its depth (m,
    inf where empty); ``bary`` [H, W, 3] the barycentric weights of the pixel centre in the top
    triangle (its vertices in order); ``count_marked`` [H, W] how many of the covering
    triangles are marked (``rasterize(..., marked=)``; 0 when none are)."""

    count: np.ndarray
    top: np.ndarray
    depth: np.ndarray
    bary: np.ndarray
    count_marked: np.ndarray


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


def rasterize(tri_px: np.ndarray, tri_depth: np.ndarray, width: int, height: int,
              marked: np.ndarray | None = None) -> Raster:
    """Rasterise triangles [T, 3, 2] (pixel coordinates) with vertex depths [T, 3] (m);
    ``marked`` [T] bool selects the triangles counted in ``count_marked``. Compiled (numba);
    :func:`rasterize_reference` is the vectorised numpy form it is tested against."""
    tri_px = np.ascontiguousarray(tri_px, dtype=np.float64).reshape(-1, 3, 2)
    tri_depth = np.ascontiguousarray(tri_depth, dtype=np.float64).reshape(-1, 3)
    mark = (np.zeros(len(tri_px), dtype=np.bool_) if marked is None
            else np.ascontiguousarray(marked, dtype=np.bool_))
    count = np.zeros((height, width), dtype=np.int32)
    count_marked = np.zeros((height, width), dtype=np.int32)
    top = np.full((height, width), -1, dtype=np.int64)
    depth = np.full((height, width), np.inf)
    weights = np.zeros((height, width, 3), dtype=np.float32)
    _raster_kernel(tri_px, tri_depth, mark, count, count_marked, top, depth, weights)
    return Raster(count, top, depth, weights, count_marked)


@njit(cache=True)
def _raster_kernel(tri_px: np.ndarray, tri_depth: np.ndarray, marked: np.ndarray,
                   count: np.ndarray, count_marked: np.ndarray, top: np.ndarray,
                   depth: np.ndarray, weights: np.ndarray) -> None:
    height, width = count.shape
    for t in range(tri_px.shape[0]):
        ax, ay = tri_px[t, 0, 0], tri_px[t, 0, 1]
        bx, by = tri_px[t, 1, 0], tri_px[t, 1, 1]
        cx, cy = tri_px[t, 2, 0], tri_px[t, 2, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) <= 1e-12:
            continue
        sign = -1.0 if area < 0 else 1.0
        # Edge k is opposite vertex k: (b, c), (c, a), (a, b); top-left rule per edge.
        e0dx, e0dy = (cx - bx) * sign, (cy - by) * sign
        e1dx, e1dy = (ax - cx) * sign, (ay - cy) * sign
        e2dx, e2dy = (bx - ax) * sign, (by - ay) * sign
        tl0 = e0dy < 0 or (e0dy == 0 and e0dx > 0)
        tl1 = e1dy < 0 or (e1dy == 0 and e1dx > 0)
        tl2 = e2dy < 0 or (e2dy == 0 and e2dx > 0)
        x0 = max(0, int(np.floor(min(ax, bx, cx) - 0.5)))
        x1 = min(width - 1, int(np.ceil(max(ax, bx, cx))))
        y0 = max(0, int(np.floor(min(ay, by, cy) - 0.5)))
        y1 = min(height - 1, int(np.ceil(max(ay, by, cy))))
        inv = 1.0 / abs(area)
        for y in range(y0, y1 + 1):
            py = y + 0.5
            for x in range(x0, x1 + 1):
                px = x + 0.5
                w0 = e0dx * (py - by) - e0dy * (px - bx)
                if not (w0 > 0 or (w0 == 0 and tl0)):
                    continue
                w1 = e1dx * (py - cy) - e1dy * (px - cx)
                if not (w1 > 0 or (w1 == 0 and tl1)):
                    continue
                w2 = e2dx * (py - ay) - e2dy * (px - ax)
                if not (w2 > 0 or (w2 == 0 and tl2)):
                    continue
                b0, b1, b2 = w0 * inv, w1 * inv, w2 * inv
                z = b0 * tri_depth[t, 0] + b1 * tri_depth[t, 1] + b2 * tri_depth[t, 2]
                count[y, x] += 1
                if marked[t]:
                    count_marked[y, x] += 1
                if z < depth[y, x]:  # ties keep the lower triangle index
                    depth[y, x] = z
                    top[y, x] = t
                    weights[y, x, 0] = b0
                    weights[y, x, 1] = b1
                    weights[y, x, 2] = b2


def rasterize_reference(tri_px: np.ndarray, tri_depth: np.ndarray, width: int, height: int,
                        marked: np.ndarray | None = None) -> Raster:
    """The same as :func:`rasterize` in vectorised numpy (tiles of candidate pixels)."""
    tri_px = np.asarray(tri_px, dtype=float)
    tri_depth = np.asarray(tri_depth, dtype=float)
    count = np.zeros(width * height, dtype=np.int32)
    depth = np.full(width * height, np.inf)
    top = np.full(width * height, -1, dtype=np.int64)
    weights = np.zeros((width * height, 3), dtype=np.float32)

    def result(count_marked: np.ndarray) -> Raster:
        return Raster(count.reshape(height, width), top.reshape(height, width),
                      depth.reshape(height, width), weights.reshape(height, width, 3),
                      count_marked.reshape(height, width))

    if len(tri_px) == 0:
        return result(np.zeros(width * height, dtype=np.int32))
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
    count[:] = np.bincount(pix, minlength=width * height)
    count_marked = (np.zeros(width * height, dtype=np.int32) if marked is None else
                    np.bincount(pix[marked[tri_idx]], minlength=width * height).astype(np.int32))
    order = np.lexsort((tri_idx, z, pix))
    first = np.unique(pix[order], return_index=True)[1]
    winners = order[first]
    top[pix[winners]] = tri_idx[winners]
    depth[pix[winners]] = z[winners]
    # Weight k belongs to the vertex opposite edge k: (b,c)->a, (c,a)->b, (a,b)->c.
    weights[pix[winners]] = bary[winners]
    return result(count_marked)
