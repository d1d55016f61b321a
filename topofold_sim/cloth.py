"""Position-based cloth (PBD with small steps) in numpy: the jacket's physics.

Why not PyBullet's soft body: on this machine its self-colliding mass-spring cloth exploded
during the first sleeve fold on every seed tried (0-4, with and without the arm; see the sim
issue), kept process-global random state (the n-th cloth of a process differed), and cost
~17 ms per 1/240 s step. This solver is ours, small and deterministic: PyBullet still holds the
table, the Panda and the renderer; the cloth's vertices are copied into a render-only soft body.

Per substep of length h (Macklin et al., "Small Steps in Physics Simulation", 2019):

1. predict ``p = x + h v + h^2 g`` (velocities damped by ``exp(-damping h)``); pinned vertices
   move to their targets and have zero inverse mass;
2. ``iterations`` Gauss-Seidel sweeps over the distance constraints (stretch along mesh edges,
   bending across the two triangles of each interior edge), coloured so that each colour is one
   vectorised update with no vertex touched twice;
3. self-collision: vertex-triangle pairs found with a k-d tree; a vertex keeps the side of the
   triangle it was on at the start of the substep, at least ``thickness_m`` away;
4. the table: ``z >= radius_m`` with Coulomb friction on the tangential displacement;
5. ``v = (p - x) / h``, ``x = p``.

| call | in | out |
| --- | --- | --- |
| ``PBDCloth(triangles, rest, positions, cfg)`` | [M, 3] int, [N, 3] m, [N, 3] m | — |
| ``pin(vertices, targets)`` / ``unpin()`` | [K] int, [K, 3] m | — |
| ``step(dt)`` | s | advances ``positions`` by ``cfg.substeps``-many substeps |
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from topofold_sim.errors import SimError

GRAVITY_M_S2 = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class ClothConfig:
    """Fabric and solver parameters (a light cotton jacket)."""

    mass_kg: float = 0.2
    stretch_stiffness: float = 1.0  # per sweep, in (0, 1]
    bend_stiffness: float = 0.02  # per sweep; low: the cloth drapes and folds
    damping_per_s: float = 2.0
    iterations: int = 2
    thickness_m: float = 0.004  # self-collision distance
    radius_m: float = 0.002  # vertex height above the table at rest
    table_friction: float = 0.8
    self_friction: float = 0.5  # fraction of relative tangential velocity removed on contact
    max_speed_m_s: float = 4.0  # velocity clamp (a runaway vertex cannot blow the cloth up)
    candidate_margin_m: float = 0.01  # collision pairs are re-found after moving half this

    def __post_init__(self) -> None:
        if not (0 < self.mass_kg < 5):
            raise SimError(f"cloth mass {self.mass_kg} kg must be in (0, 5)")
        if not (0 < self.stretch_stiffness <= 1 and 0 <= self.bend_stiffness <= 1):
            raise SimError("stiffnesses are per-sweep fractions in (0, 1]")
        if self.iterations < 1 or self.thickness_m <= 0 or self.radius_m < 0:
            raise SimError("iterations >= 1, thickness > 0 and radius >= 0 are required")


def unique_edges(triangles: np.ndarray) -> np.ndarray:
    """[E, 2] sorted vertex pairs of the triangles' edges."""
    t = triangles
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def bending_pairs(triangles: np.ndarray) -> np.ndarray:
    """[B, 2] the two vertices opposite each interior edge (shared by two triangles)."""
    t = triangles
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    opposite = np.concatenate([t[:, 2], t[:, 0], t[:, 1]])
    key = np.sort(edges, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opposite = key[order], opposite[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    pairs = np.stack([opposite[:-1][same], opposite[1:][same]], axis=1)
    pairs = np.sort(pairs[pairs[:, 0] != pairs[:, 1]], axis=1)
    return np.unique(pairs, axis=0)


def colour_constraints(pairs: np.ndarray, num_vertices: int) -> list[np.ndarray]:
    """Greedy colouring: index arrays into ``pairs``, none sharing a vertex within a colour."""
    used: list[set[int]] = []
    colour_of = np.empty(len(pairs), dtype=np.int64)
    vertex_colours: list[set[int]] = [set() for _ in range(num_vertices)]
    for k, (i, j) in enumerate(pairs):
        taken = vertex_colours[i] | vertex_colours[j]
        c = 0
        while c in taken:
            c += 1
        if c == len(used):
            used.append(set())
        colour_of[k] = c
        vertex_colours[i].add(c)
        vertex_colours[j].add(c)
    return [np.nonzero(colour_of == c)[0] for c in range(len(used))]


def vertex_masses(triangles: np.ndarray, rest: np.ndarray, total_kg: float) -> np.ndarray:
    """Lumped masses: a third of each rest triangle's area to each of its vertices."""
    a, b, c = (rest[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    m = np.zeros(len(rest))
    for k in range(3):
        np.add.at(m, triangles[:, k], area / 3)
    if np.any(m <= 0):
        raise SimError("every cloth vertex must belong to a triangle of non-zero area")
    return m * (total_kg / m.sum())


class PBDCloth:
    """The cloth state and its solver; see the module docstring."""

    def __init__(self, triangles: np.ndarray, rest: np.ndarray, positions: np.ndarray,
                 cfg: ClothConfig | None = None) -> None:
        self.cfg = cfg or ClothConfig()
        n = len(rest)
        if positions.shape != (n, 3) or not np.all(np.isfinite(positions)):
            raise SimError(f"cloth positions must be {n} finite 3-vectors")
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.x = np.array(positions, dtype=float)
        self.v = np.zeros_like(self.x)
        self.mass = vertex_masses(self.triangles, rest, self.cfg.mass_kg)
        self._w_free = 1.0 / self.mass
        self.w = self._w_free.copy()
        stretch = unique_edges(self.triangles)
        bend = bending_pairs(self.triangles)
        pairs = np.concatenate([stretch, bend])
        self._i, self._j = pairs[:, 0], pairs[:, 1]
        self._rest = np.linalg.norm(rest[self._i] - rest[self._j], axis=1)
        self._k = np.concatenate([np.full(len(stretch), self.cfg.stretch_stiffness),
                                  np.full(len(bend), self.cfg.bend_stiffness)])
        self._colours = [(self._i[c], self._j[c], self._rest[c], self._k[c])
                         for c in colour_constraints(pairs, n)]
        self.edges = stretch
        self._exclude = _excluded_pair_keys(self.triangles, stretch, n)
        self._pinned = np.zeros(0, dtype=np.int64)
        self._pin_targets = np.zeros((0, 3))
        self._candidates: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64),) * 2
        self._x_at_candidates: np.ndarray | None = None
        self._reach = float(np.linalg.norm(
            rest[self.triangles] - rest[self.triangles].mean(axis=1, keepdims=True),
            axis=2).max())
        self.contacts = 0  # self-collision constraints active in the last substep

    @property
    def num_vertices(self) -> int:
        return len(self.x)

    @property
    def pinned(self) -> np.ndarray:
        return self._pinned

    def pin(self, vertices: np.ndarray, targets: np.ndarray) -> None:
        """Hold ``vertices`` at ``targets`` (moved there at the next substep)."""
        vertices = np.asarray(vertices, dtype=np.int64)
        targets = np.asarray(targets, dtype=float).reshape(len(vertices), 3)
        self._pinned, self._pin_targets = vertices, targets
        self.w = self._w_free.copy()
        self.w[vertices] = 0.0

    def unpin(self) -> None:
        self.pin(np.zeros(0, dtype=np.int64), np.zeros((0, 3)))

    def step(self, dt: float, substeps: int = 1) -> None:
        h = dt / substeps
        for _ in range(substeps):
            self._substep(h)

    # -- the solver ----------------------------------------------------------------------
    def _substep(self, h: float) -> None:
        cfg = self.cfg
        x = self.x
        v = self.v * np.exp(-cfg.damping_per_s * h) + h * GRAVITY_M_S2
        p = x + h * v
        if len(self._pinned):
            p[self._pinned] = self._pin_targets
        self._refresh_candidates(h)
        side = self._sides(x)
        predicted_z = p[:, 2].copy()
        for _ in range(cfg.iterations):
            self._solve_distances(p)
            np.maximum(p[:, 2], cfg.radius_m, out=p[:, 2])
            # Fabric lying on the table cannot be pushed into it: it takes no share of a
            # self-collision correction (otherwise the table pushes it back through the top).
            on_table = p[:, 2] <= cfg.radius_m + 1e-4
            self._solve_self_collisions(p, side, np.where(on_table, 0.0, self.w))
        in_contact = self._solve_table(p, x, predicted_z)
        v = (p - x) / h
        self._self_friction(v)
        v[in_contact, 2] = np.maximum(v[in_contact, 2], 0.0)
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        v *= np.minimum(1.0, cfg.max_speed_m_s / np.maximum(speed, 1e-12))
        if len(self._pinned):
            v[self._pinned] = 0.0
        self.x, self.v = p, v

    def _solve_distances(self, p: np.ndarray) -> None:
        w = self.w
        for i, j, rest, k in self._colours:
            d = p[i] - p[j]
            length = np.sqrt(np.einsum("ij,ij->i", d, d))
            wi, wj = w[i], w[j]
            s = (k * (length - rest) / np.maximum((wi + wj) * length, 1e-12))[:, None] * d
            p[i] -= wi[:, None] * s
            p[j] += wj[:, None] * s

    def _refresh_candidates(self, h: float) -> None:
        """Vertex-triangle pairs that can touch before the positions move ``margin`` more."""
        margin = self.cfg.candidate_margin_m
        if self._x_at_candidates is not None:
            moved = np.linalg.norm(self.x - self._x_at_candidates, axis=1).max()
            if moved < margin / 2:
                return
        centres = self.x[self.triangles].mean(axis=1)
        radius = self._reach + self.cfg.thickness_m + margin
        pairs = cKDTree(centres).sparse_distance_matrix(cKDTree(self.x), radius,
                                                        output_type="ndarray")
        tri = pairs["i"].astype(np.int64)
        ver = pairs["j"].astype(np.int64)
        keys = tri * self.num_vertices + ver
        pos = np.searchsorted(self._exclude, keys)
        pos = np.minimum(pos, len(self._exclude) - 1)
        keep = np.nonzero(self._exclude[pos] != keys)[0]
        ver, tri = ver[keep], tri[keep]
        # Keep the pairs that can meet before the next refresh: the vertex over (or near) the
        # triangle and within the collision distance plus the margin of its plane.
        x = self.x
        a, b, c = (x[self.triangles[tri, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        n /= np.maximum(np.linalg.norm(n, axis=1), 1e-12)[:, None]
        near = (np.abs(np.einsum("ij,ij->i", n, x[ver] - a))
                < self.cfg.thickness_m + 2 * margin)
        near &= np.all(_barycentric(x[ver], a, b, c) >= -0.35, axis=1)
        self._candidates = (ver[near], tri[near])
        self._x_at_candidates = self.x.copy()

    def _sides(self, x: np.ndarray) -> np.ndarray:
        ver, tri = self._candidates
        a, b, c = (x[self.triangles[tri, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        s = np.einsum("ij,ij->i", n, x[ver] - a)
        return np.where(s >= 0, 1.0, -1.0)

    def _solve_self_collisions(self, p: np.ndarray, side: np.ndarray, w: np.ndarray) -> None:
        ver, tri = self._candidates
        self.contacts = 0
        if len(ver) == 0:
            return
        t = self.triangles[tri]
        a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n, axis=1)
        good = nn > 1e-12
        n = n / np.where(good, nn, 1.0)[:, None]
        q = p[ver]
        bary = _barycentric(q, a, b, c)
        inside = good & np.all(bary >= -0.02, axis=1)
        dist = side * np.einsum("ij,ij->i", n, q - a)
        act = np.nonzero(inside & (dist < self.cfg.thickness_m)
                         & (dist > -2 * self.cfg.thickness_m - 0.02))[0]
        self.contacts = len(act)
        if len(act) == 0:
            return
        ver, t, n, bary, side = ver[act], t[act], n[act], bary[act], side[act]
        wv = w[ver]
        wt = w[t]
        # A triangle lying on the table has nothing under it: whatever is near it goes on top.
        flat = np.all(wt == 0, axis=1) & (wv > 0)
        up = np.where(n[:, 2] >= 0, 1.0, -1.0)
        side = np.where(flat, up, side)
        c_val = np.where(flat, side * np.einsum("ij,ij->i", n, q[act] - a[act]),
                         dist[act]) - self.cfg.thickness_m  # < 0: violated
        denom = wv + np.einsum("ij,ij->i", bary ** 2, wt)
        ok = denom > 0
        lam = np.where(ok, c_val / np.where(ok, denom, 1.0), 0.0)
        # No point moves further than the penetration: a barely-weighted triangle corner
        # would otherwise take a huge step when the rest of the pair cannot move.
        reach = np.maximum(wv, (wt * np.abs(bary)).max(axis=1))
        lam = np.clip(lam, c_val / np.maximum(reach, 1e-12), 0.0)
        dirn = (side * lam)[:, None] * n
        index = np.concatenate([ver, t[:, 0], t[:, 1], t[:, 2]])
        moves = np.concatenate([-wv[:, None] * dirn] + [(wt[:, k] * bary[:, k])[:, None] * dirn
                                                       for k in range(3)])
        p += _scatter_mean(index, moves, len(p))
        self._contact = (ver, t, n, bary)

    def _self_friction(self, v: np.ndarray) -> None:
        if not self.contacts or self.cfg.self_friction <= 0:
            return
        ver, t, n, bary = self._contact
        rel = v[ver] - np.einsum("ij,ijk->ik", bary, v[t])
        tangential = rel - np.einsum("ij,ij->i", rel, n)[:, None] * n
        share = self.w[ver] / np.maximum(self.w[ver] + np.einsum("ij,ij->i", bary ** 2,
                                                                   self.w[t]), 1e-12)
        v += _scatter_sum(ver, -self.cfg.self_friction * share[:, None] * tangential, len(v))

    def _solve_table(self, p: np.ndarray, x: np.ndarray, predicted_z: np.ndarray
                     ) -> np.ndarray:
        """Project onto the table and apply Coulomb friction to the vertices touching it; the
        normal impulse is the penetration of the prediction (PBD friction, Macklin 2014)."""
        r = self.cfg.radius_m
        np.maximum(p[:, 2], r, out=p[:, 2])
        touching = np.nonzero((p[:, 2] <= r + 1e-6) & (self.w > 0))[0]
        if len(touching) == 0:
            return touching
        depth = np.maximum(r - predicted_z[touching], 0.0)
        slide = p[touching, :2] - x[touching, :2]
        dist = np.linalg.norm(slide, axis=1)
        limit = self.cfg.table_friction * depth
        keep = np.where(dist > limit, 1.0 - limit / np.maximum(dist, 1e-12), 0.0)
        p[touching, :2] = x[touching, :2] + slide * keep[:, None]
        return touching


def _scatter_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """[n, 3] sums of ``values`` [K, 3] grouped by ``index`` [K] (bincount: fast)."""
    return np.stack([np.bincount(index, values[:, k], n) for k in range(3)], axis=1)


def _scatter_mean(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    count = np.bincount(index, minlength=n)
    return _scatter_sum(index, values, n) / np.maximum(count, 1)[:, None]


def _barycentric(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """[K, 3] barycentric coordinates of q's projection onto triangles (a, b, c)."""
    v0, v1, v2 = b - a, c - a, q - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-18, den, 1e-18)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - bv - bw, bv, bw], axis=1)


def _excluded_pair_keys(triangles: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """Sorted keys ``tri * n + vertex`` of pairs that never collide: a triangle's own vertices
    and their one-ring neighbours (near seams the layers meet there by construction)."""
    neighbours: list[set[int]] = [{i} for i in range(n)]
    for i, j in edges:
        neighbours[i].add(int(j))
        neighbours[j].add(int(i))
    keys: list[int] = []
    for t, (a, b, c) in enumerate(triangles):
        for v in neighbours[a] | neighbours[b] | neighbours[c]:
            keys.append(t * n + v)
    return np.unique(np.array(keys, dtype=np.int64))
