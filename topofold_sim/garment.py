"""Parametric two-layer jacket: outline, triangle mesh, part labels and canonical keypoints.

Canonical flat coordinates (u, v) in metres: origin at the body's centre, +v towards the neck,
+u towards the jacket's right sleeve as seen from above with the back on the table. The jacket is
two layers: the back (one piece) and the front (split at the centre into front-left and
front-right), stitched along the side seams, under- and upper-sleeve seams and shoulders, and
open at the hem, the cuffs, the neck and the front opening. Stitched outline vertices are shared
by both layers, which is what sews them together in the simulator.

Sizes are a child's jacket: the ~500-node mesh that PyBullet's mass-spring cloth keeps stable at
2.5 cm spacing (measured on this machine) has to cover both layers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from functools import cached_property
from pathlib import Path

import numpy as np
from matplotlib.path import Path as PolygonPath
from scipy.spatial import Delaunay

from topofold_sim.errors import SimError

# Part labels, one per vertex and per triangle.
PART_NAMES: tuple[str, ...] = ("back", "front_left", "front_right", "sleeve_left",
                               "sleeve_right")
BACK, FRONT_LEFT, FRONT_RIGHT, SLEEVE_LEFT, SLEEVE_RIGHT = range(5)

# Outline segment kinds (right half, from the hem centre anticlockwise to the neck centre).
STITCHED_SEGMENTS = frozenset({"side", "sleeve_under", "sleeve_top", "shoulder"})


@dataclass(frozen=True)
class JacketParams:
    """Garment shape (metres, degrees). Ranges are in ``JACKET_RANGES``."""

    body_width_m: float = 0.30
    body_length_m: float = 0.34
    armhole_depth_m: float = 0.13
    shoulder_drop_m: float = 0.02
    neck_width_m: float = 0.10
    neck_depth_m: float = 0.04
    sleeve_length_m: float = 0.28
    cuff_width_m: float = 0.075
    sleeve_angle_deg: float = 35.0

    def __post_init__(self) -> None:
        for f in fields(self):
            lo, hi = JACKET_RANGES[f.name]
            value = getattr(self, f.name)
            if not (lo - 1e-9 <= value <= hi + 1e-9):
                raise SimError(f"JacketParams.{f.name} = {value} is outside [{lo}, {hi}]")
        if self.neck_width_m >= self.body_width_m - 0.06:
            raise SimError("neck_width_m must leave at least 3 cm of shoulder on each side")

    @property
    def sleeve_root_width_m(self) -> float:
        return self.armhole_depth_m - self.shoulder_drop_m

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


JACKET_RANGES: dict[str, tuple[float, float]] = {
    "body_width_m": (0.26, 0.34),
    "body_length_m": (0.30, 0.38),
    "armhole_depth_m": (0.11, 0.14),
    "shoulder_drop_m": (0.01, 0.03),
    "neck_width_m": (0.08, 0.12),
    "neck_depth_m": (0.03, 0.05),
    "sleeve_length_m": (0.22, 0.34),
    "cuff_width_m": (0.065, 0.09),
    "sleeve_angle_deg": (20.0, 50.0),
}


def sample_jacket_params(rng: np.random.Generator,
                         ranges: dict[str, tuple[float, float]] | None = None) -> JacketParams:
    """Uniformly sampled garment parameters (``ranges`` may narrow ``JACKET_RANGES``)."""
    ranges = ranges or JACKET_RANGES
    values = {name: float(rng.uniform(*ranges.get(name, JACKET_RANGES[name])))
              for name in JACKET_RANGES}
    max_neck = values["body_width_m"] - 0.061
    values["neck_width_m"] = min(values["neck_width_m"], max_neck)
    return JacketParams(**values)


@dataclass(frozen=True)
class Outline:
    """The right half's outline: named corner points (u, v) and the segments between them."""

    points: dict[str, tuple[float, float]]
    segments: tuple[tuple[str, str, str], ...]  # (kind, from, to)
    sleeve_axis: tuple[tuple[float, float], tuple[float, float]]  # root centre, cuff centre


def right_half_outline(params: JacketParams) -> Outline:
    """Corner points of the right half, anticlockwise from the hem centre."""
    w, length = params.body_width_m / 2, params.body_length_m / 2
    alpha = math.radians(params.sleeve_angle_deg)
    armpit = (w, length - params.armhole_depth_m)
    shoulder = (w, length - params.shoulder_drop_m)
    root = ((armpit[0] + shoulder[0]) / 2, (armpit[1] + shoulder[1]) / 2)
    axis = (math.cos(alpha), -math.sin(alpha))
    normal = (math.sin(alpha), math.cos(alpha))
    cuff = (root[0] + params.sleeve_length_m * axis[0], root[1] + params.sleeve_length_m * axis[1])
    half_cuff = params.cuff_width_m / 2
    points = {
        "hem_centre": (0.0, -length),
        "hem": (w, -length),
        "armpit": armpit,
        "cuff_under": (cuff[0] - half_cuff * normal[0], cuff[1] - half_cuff * normal[1]),
        "cuff_top": (cuff[0] + half_cuff * normal[0], cuff[1] + half_cuff * normal[1]),
        "shoulder": shoulder,
        "neck": (params.neck_width_m / 2, length),
        "neck_centre": (0.0, length - params.neck_depth_m),
    }
    segments = (
        ("hem", "hem_centre", "hem"),
        ("side", "hem", "armpit"),
        ("sleeve_under", "armpit", "cuff_under"),
        ("cuff", "cuff_under", "cuff_top"),
        ("sleeve_top", "cuff_top", "shoulder"),
        ("shoulder", "shoulder", "neck"),
        ("neckline", "neck", "neck_centre"),
        ("centre", "neck_centre", "hem_centre"),
    )
    return Outline(points=points, segments=segments, sleeve_axis=(root, cuff))


@dataclass(frozen=True)
class JacketMesh:
    """The jacket's triangle mesh in its flat rest state.

    ``uv`` [N, 2] canonical flat coordinates (m); ``rest`` [N, 3] flat rest positions (m, back
    layer at z = 0, front layer above it); ``triangles`` [M, 3] vertex indices; ``part`` [N] and
    ``triangle_part`` [M] labels (PART_NAMES); ``layer`` [N] 0 = back, 1 = front (stitched
    vertices are 0 and ``stitched`` is True); ``keypoints`` names canonical vertices.
    """

    params: JacketParams
    uv: np.ndarray
    rest: np.ndarray
    triangles: np.ndarray
    part: np.ndarray
    triangle_part: np.ndarray
    layer: np.ndarray
    stitched: np.ndarray
    keypoints: dict[str, int]
    spacing_m: float

    @property
    def num_vertices(self) -> int:
        return int(self.uv.shape[0])

    @cached_property
    def edges(self) -> np.ndarray:
        """[E, 2] sorted vertex pairs of the triangles' edges (computed once)."""
        from topofold_sim.cloth import unique_edges

        return unique_edges(self.triangles)

    @cached_property
    def edge_rest_m(self) -> np.ndarray:
        """[E] the edges' lengths in the flat rest state."""
        e = self.edges
        return np.linalg.norm(self.rest[e[:, 0]] - self.rest[e[:, 1]], axis=1)

    def flat_area_m2(self) -> float:
        """Area of the flat garment's outline seen from above (one layer), m^2."""
        back = self.triangles[self.triangle_part_layer() == 0]
        a, b, c = (self.uv[back[:, k]] for k in range(3))
        return float(0.5 * np.abs(_cross2(b - a, c - a)).sum())

    def triangle_part_layer(self) -> np.ndarray:
        """[M] 0 for back-layer triangles, 1 for front-layer ones."""
        return self.triangle_layer

    @property
    def triangle_layer(self) -> np.ndarray:
        front_parts = (FRONT_LEFT, FRONT_RIGHT)
        is_front = np.isin(self.triangle_part, front_parts)
        # Sleeve triangles: front if any of their vertices is a front vertex.
        sleeve = np.isin(self.triangle_part, (SLEEVE_LEFT, SLEEVE_RIGHT))
        is_front |= sleeve & (self.layer[self.triangles] == 1).any(axis=1)
        return is_front.astype(np.int8)


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2D vectors [..., 2]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _sample_segment(a: tuple[float, float], b: tuple[float, float], spacing: float
                    ) -> np.ndarray:
    """Points from a (included) to b (excluded), about ``spacing`` apart."""
    n = max(1, math.ceil(math.dist(a, b) / spacing))
    t = np.arange(n) / n
    return np.asarray(a) + t[:, None] * (np.asarray(b) - np.asarray(a))


def _half_mesh(outline: Outline, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-half points [P, 2], triangles [T, 3], and per-point outline kind index (-1 inside).

    Boundary points are sampled along every segment; interior points lie on a hexagonal grid
    kept at least half a spacing from the outline; Delaunay triangles outside are dropped.
    """
    pts, kind = [], []
    kinds = [s[0] for s in outline.segments]
    for k, (_, a, b) in enumerate(outline.segments):
        seg = _sample_segment(outline.points[a], outline.points[b], spacing)
        pts.append(seg)
        kind += [k] * len(seg)
    boundary = np.concatenate(pts)
    poly = PolygonPath(np.vstack([boundary, boundary[:1]]))
    lo, hi = boundary.min(axis=0), boundary.max(axis=0)
    rows = np.arange(lo[1], hi[1] + spacing, spacing * math.sqrt(3) / 2)
    grid = []
    for r, v in enumerate(rows):
        us = np.arange(lo[0] + (spacing / 2 if r % 2 else 0.0), hi[0] + spacing, spacing)
        grid.append(np.stack([us, np.full_like(us, v)], axis=1))
    grid = np.concatenate(grid)
    inside = poly.contains_points(grid)
    grid = grid[inside]
    # Distance of each grid point to the boundary polyline.
    seg_a = boundary
    seg_b = np.roll(boundary, -1, axis=0)
    d = seg_b - seg_a
    t = np.clip(((grid[:, None, :] - seg_a[None]) * d[None]).sum(-1)
                / (d * d).sum(-1)[None], 0, 1)
    closest = seg_a[None] + t[..., None] * d[None]
    dist = np.linalg.norm(grid[:, None, :] - closest, axis=-1).min(axis=1)
    grid = grid[dist > 0.5 * spacing]
    points = np.concatenate([boundary, grid])
    kind_arr = np.concatenate([np.asarray(kind), -np.ones(len(grid), dtype=int)])
    tri = Delaunay(points).simplices
    centroids = points[tri].mean(axis=1)
    keep = poly.contains_points(centroids, radius=-1e-9) | poly.contains_points(centroids,
                                                                                 radius=1e-9)
    tri = tri[keep]
    # Orient anticlockwise in (u, v).
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    cw = _cross2(b - a, c - a) < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    area = 0.5 * np.abs(_cross2(b - a, c - a))
    tri = tri[area > 1e-4 * spacing**2]
    assert len(kinds) == len(outline.segments)
    return points, tri, kind_arr


def build_jacket_mesh(params: JacketParams, spacing_m: float = 0.025,
                      layer_gap_m: float = 0.006) -> JacketMesh:
    """The two-layer jacket mesh of ``params`` with vertices about ``spacing_m`` apart."""
    if not 0.01 <= spacing_m <= 0.06:
        raise SimError(f"spacing_m = {spacing_m} is outside [0.01, 0.06]")
    outline = right_half_outline(params)
    half_pts, half_tri, half_kind = _half_mesh(outline, spacing_m)
    seg_kinds = [s[0] for s in outline.segments]
    kind_name = np.array([seg_kinds[k] if k >= 0 else "inside" for k in half_kind])
    on_centre = np.isclose(half_pts[:, 0], 0.0, atol=1e-9)
    # A point is stitched if it lies on a stitched segment; segment start points belong to the
    # segment that starts there, so corners where an open and a stitched segment meet count
    # as stitched when either side is stitched.
    stitched_half = np.isin(kind_name, list(STITCHED_SEGMENTS))
    for kind, a, _b in outline.segments:
        corner = outline.points[a]
        idx = np.where(np.all(np.isclose(half_pts, corner, atol=1e-9), axis=1))[0]
        prev_kind = seg_kinds[seg_kinds.index(kind) - 1]
        if kind in STITCHED_SEGMENTS or prev_kind in STITCHED_SEGMENTS:
            stitched_half[idx] = True
    n_half = len(half_pts)
    mirror = half_pts * np.array([-1.0, 1.0])

    uv: list[np.ndarray] = []
    layer: list[int] = []
    part: list[int] = []
    stitched: list[bool] = []
    root_u = params.body_width_m / 2

    def add_vertex(p: np.ndarray, lay: int, side: str, is_stitched: bool) -> int:
        uv.append(p)
        layer.append(lay)
        stitched.append(is_stitched)
        if abs(p[0]) > root_u + 1e-9:
            part.append(SLEEVE_RIGHT if side == "right" else SLEEVE_LEFT)
        elif lay == 0:
            part.append(BACK)
        else:
            part.append(FRONT_RIGHT if side == "right" else FRONT_LEFT)
        return len(uv) - 1

    # Back layer: right half, then the left half sharing the centre line.
    back_right = np.array([add_vertex(p, 0, "right", bool(s))
                           for p, s in zip(half_pts, stitched_half, strict=True)])
    back_left = np.empty(n_half, dtype=int)
    for i in range(n_half):
        back_left[i] = back_right[i] if on_centre[i] else add_vertex(
            mirror[i], 0, "left", bool(stitched_half[i]))
    # Front layer: stitched points are the back's own vertices; the centre line is open.
    front_right = np.array([back_right[i] if stitched_half[i] else
                            add_vertex(half_pts[i], 1, "right", False) for i in range(n_half)])
    front_left = np.array([back_left[i] if stitched_half[i] else
                           add_vertex(mirror[i], 1, "left", False) for i in range(n_half)])

    tris = [back_right[half_tri][:, [0, 2, 1]],  # back faces down
            back_left[half_tri],  # mirrored: orientation flips, so keep the order
            front_right[half_tri],
            front_left[half_tri][:, [0, 2, 1]]]
    tri_part_layer = [0, 0, 1, 1]
    tri_side = ["right", "left", "right", "left"]
    triangles = np.concatenate(tris).astype(np.int64)
    uv_arr = np.asarray(uv, dtype=float)
    layer_arr = np.asarray(layer, dtype=np.int8)
    part_arr = np.asarray(part, dtype=np.int8)
    stitched_arr = np.asarray(stitched, dtype=bool)

    tpart = []
    centroid_u = np.concatenate([np.abs(uv_arr[t].mean(axis=1)[:, 0]) for t in tris])
    for t, lay, side in zip(tris, tri_part_layer, tri_side, strict=True):
        if lay == 0:
            tpart += [BACK] * len(t)
        else:
            tpart += [FRONT_RIGHT if side == "right" else FRONT_LEFT] * len(t)
    tpart = np.asarray(tpart, dtype=np.int8)
    sides = np.concatenate([np.full(len(t), s == "right") for t, s in zip(tris, tri_side,
                                                                           strict=True)])
    in_sleeve = centroid_u > root_u
    tpart[in_sleeve & sides] = SLEEVE_RIGHT
    tpart[in_sleeve & ~sides] = SLEEVE_LEFT

    rest = np.zeros((len(uv_arr), 3))
    rest[:, :2] = uv_arr
    rest[layer_arr == 1, 2] = layer_gap_m
    rest[stitched_arr, 2] = layer_gap_m / 2

    def nearest(point: tuple[float, float], candidates: np.ndarray) -> int:
        d = np.linalg.norm(uv_arr[candidates] - np.asarray(point), axis=1)
        return int(candidates[np.argmin(d)])

    all_back = np.where(layer_arr == 0)[0]
    keypoints: dict[str, int] = {}
    for side, sign in (("right", 1.0), ("left", -1.0)):
        for name in ("hem", "armpit", "shoulder", "neck", "cuff_under", "cuff_top"):
            u, v = outline.points[name]
            keypoints[f"{name}_{side}"] = nearest((sign * u, v), all_back)
        (ru, rv), (cu, cv) = outline.sleeve_axis
        for k, s in enumerate(np.linspace(0.0, 1.0, SLEEVE_AXIS_NODES)):
            point = (sign * (ru + s * (cu - ru)), rv + s * (cv - rv))
            keypoints[f"sleeve_{side}_{k}"] = nearest(point, all_back)
    return JacketMesh(params=params, uv=uv_arr, rest=rest, triangles=triangles, part=part_arr,
                      triangle_part=tpart, layer=layer_arr, stitched=stitched_arr,
                      keypoints=keypoints, spacing_m=spacing_m)


# Sleeve-axis samples per sleeve, root (k = 0) to cuff (k = SLEEVE_AXIS_NODES - 1).
SLEEVE_AXIS_NODES = 4


def texture_coordinates(mesh: JacketMesh) -> np.ndarray:
    """[N, 2] texture coordinates in [0, 1]: the canonical (u, v) over a 1 m square."""
    return np.clip(mesh.uv + 0.5, 0.0, 1.0)


def write_obj(mesh: JacketMesh, path: Path, positions: np.ndarray | None = None) -> Path:
    """Write the mesh as a Wavefront OBJ with texture coordinates from the canonical (u, v).

    PyBullet keeps the simulation mesh's vertex order (it splits vertices only in its render
    mesh); :class:`topofold_sim.scene.Cloth` checks the count on load.
    """
    pos = mesh.rest if positions is None else positions
    tex = texture_coordinates(mesh)
    lines = [f"# TopoFold jacket, {mesh.num_vertices} vertices"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in pos]
    lines += [f"vt {s:.6f} {t:.6f}" for s, t in tex]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.triangles]
    path.write_text("\n".join(lines) + "\n")
    return path


def garment_params(text: str) -> JacketParams | None:
    """JacketParams from JSON of some of its fields (the others at JacketParams' defaults),
    None if empty; a SimError saying which fields exist otherwise."""
    if not text:
        return None
    try:
        values = json.loads(text) if isinstance(text, str) else dict(text)
        return JacketParams(**values)
    except (ValueError, TypeError) as err:
        raise SimError(f"garment {text!r}: {err}; give JSON of JacketParams fields: "
                       f"{', '.join(f.name for f in fields(JacketParams))}") from err
