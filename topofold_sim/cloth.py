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
   bending across the two triangles of each interior edge);
3. self-collision: vertex-triangle pairs found with a k-d tree; a vertex keeps the side of the
   triangle it was on at the start of the substep, at least ``thickness_m`` away, both sides
   moving by their inverse masses (fabric on the table too: momentum is conserved), every
   point by the mean of its contacts' corrections (``averaged_contacts``), then
   ``z >= radius_m`` again;
4. the table: ``z >= radius_m`` with Coulomb friction on the tangential displacement;
5. ``v = (p - x) / h``, ``x = p``; a self-contact keeps no separating velocity that the solve
   added (zero restitution, ``contact_bounce=False``), then friction between the layers.

The loops are compiled with numba (:mod:`topofold_sim.cloth_kernels`); candidate pairs come from
scipy's k-d tree and are re-found only after the cloth moved half a margin.

| call | in | out |
| --- | --- | --- |
| ``PBDCloth(triangles, rest, positions, cfg)`` | [M, 3] int, [N, 3] m, [N, 3] m | — |
| ``pin(vertices, targets)`` / ``unpin()`` | [K] int, [K, 3] m | — |
| ``step(dt)`` | s | advances ``positions`` by ``cfg.substeps``-many substeps |
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from topofold_sim import cloth_kernels as kernels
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
    max_speed_m_s: float = 6.0  # velocity clamp: a safety net, far above a fold's ~1.5 m/s
    candidate_margin_m: float = 0.016  # collision pairs are re-found after moving half this
    # Contacts averaged per point (Jacobi) and without bounce. False/True: the Gauss-Seidel
    # contacts of before, whose heaps of folded fabric gained energy and exploded (seeds 16
    # and 27 of the fold bench; tests/golden/heap_seed16.npz).
    averaged_contacts: bool = True
    contact_bounce: bool = False
    # Bending plasticity (a crease that stays): a bending pair bent beyond ``bend_yield`` of
    # its flat length moves its rest length towards its length at this rate (per second, 0 =
    # elastic: a released fold springs back open by the whole of its bend).
    bend_plasticity_per_s: float = 0.0
    bend_yield: float = 0.1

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


def triangle_areas(triangles: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """[M] the area (m^2) of each triangle of vertices ``rest``."""
    a, b, c = (rest[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def vertex_masses(triangles: np.ndarray, rest: np.ndarray, total_kg: float) -> np.ndarray:
    """Lumped masses: a third of each rest triangle's area to each of its vertices."""
    area = triangle_areas(triangles, rest)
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
        self._i, self._j = (np.ascontiguousarray(pairs[:, k]) for k in range(2))
        self._rest = np.linalg.norm(rest[self._i] - rest[self._j], axis=1)
        self._flat_rest = self._rest.copy()
        self._bend_from = len(stretch)
        self._k = np.concatenate([np.full(len(stretch), self.cfg.stretch_stiffness),
                                  np.full(len(bend), self.cfg.bend_stiffness)])
        self.edges = stretch
        self._exclude = _excluded_pair_keys(self.triangles, stretch, n)
        self._pinned = np.zeros(0, dtype=np.int64)
        self._pin_targets = np.zeros((0, 3))
        self._candidates: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64),) * 2
        self._contact = np.zeros(0, dtype=np.bool_)
        self._normals = np.zeros((0, 3))
        self._barys = np.zeros((0, 3))
        self._touching = np.zeros(n, dtype=np.bool_)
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

    def move_rigidly(self, rotation: np.ndarray, shift_m: np.ndarray) -> None:
        """Rotate the cloth by ``rotation`` [3, 3] about its centroid and shift it by
        ``shift_m`` [3], at rest: its shape, layers and contacts as they were."""
        if len(self._pinned):
            raise ValueError("the cloth is pinned (held by the grasp): open it before moving "
                             "the cloth")
        rotation = np.asarray(rotation, dtype=float)
        centre = self.x.mean(axis=0)

        def move(x: np.ndarray) -> np.ndarray:
            return (x - centre) @ rotation.T + centre + np.asarray(shift_m, dtype=float)

        self.x = move(self.x)
        if self._x_at_candidates is not None:
            self._x_at_candidates = move(self._x_at_candidates)
        self._normals = self._normals @ rotation.T
        self.v = np.zeros_like(self.x)

    def fork(self) -> PBDCloth:
        """An independent copy of the state that shares the constant topology (for probing
        the cloth's response, e.g. a finite-difference Jacobian, without touching this one)."""
        other = copy.copy(self)
        other.x, other.v, other.w = self.x.copy(), self.v.copy(), self.w.copy()
        other._contact = self._contact.copy()
        other._normals = self._normals.copy()
        other._barys = self._barys.copy()
        other._touching = self._touching.copy()
        other._rest = self._rest.copy()
        return other

    def set_fabric(self, **changes) -> None:
        """Change ``ClothConfig`` fields of this cloth from now on (a fork's own: the
        stiffness table is copied, not shared), e.g. ``set_fabric(bend_stiffness=0.2)``."""
        self.cfg = dataclasses.replace(self.cfg, **changes)
        self._k = np.concatenate([np.full(self._bend_from, self.cfg.stretch_stiffness),
                                  np.full(len(self._k) - self._bend_from,
                                          self.cfg.bend_stiffness)])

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
        self._refresh_candidates()
        ver, tri = self._candidates
        side = kernels.triangle_sides(x, self.triangles, ver, tri)
        predicted_z = p[:, 2].copy()
        for _ in range(cfg.iterations):
            kernels.solve_distances(p, self.w, self._i, self._j, self._rest, self._k)
            np.maximum(p[:, 2], cfg.radius_m, out=p[:, 2])
            # Both sides of a contact take their mass-weighted share of the correction, fabric
            # on the table too, so a contact moves the pair's centre of mass nowhere; the table
            # then takes back what went into it. (Locking table-resting fabric out of the
            # correction pushed only the upper layer, along the tilted triangle's normal: a
            # released folded stack crept across the table and off it, seed 11.)
            self.contacts = kernels.solve_self_collisions(
                p, self.w, self.triangles, ver, tri, side, cfg.thickness_m, self._contact,
                self._normals, self._barys, cfg.averaged_contacts)
            np.maximum(p[:, 2], cfg.radius_m, out=p[:, 2])
        kernels.solve_table(p, x, self.w, predicted_z, cfg.radius_m, cfg.table_friction,
                            self._touching)
        v_predicted = v
        v = (p - x) / h
        if self.contacts and not cfg.contact_bounce:
            kernels.no_contact_bounce(v, v_predicted, self.w, self.triangles, ver, tri,
                                      self._contact, self._normals, self._barys)
        if self.contacts and cfg.self_friction > 0:
            kernels.self_friction(v, self.w, self.triangles, ver, tri, self._contact,
                                  self._normals, self._barys, cfg.self_friction)
        v[self._touching, 2] = np.maximum(v[self._touching, 2], 0.0)
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        v *= np.minimum(1.0, cfg.max_speed_m_s / np.maximum(speed, 1e-12))
        if len(self._pinned):
            v[self._pinned] = 0.0
        self.x, self.v = p, v
        if cfg.bend_plasticity_per_s > 0:
            self._yield_bends(h)

    def _yield_bends(self, h: float) -> None:
        """Bending plasticity (``ClothConfig.bend_plasticity_per_s``)."""
        b = slice(self._bend_from, None)
        length = np.linalg.norm(self.x[self._i[b]] - self.x[self._j[b]], axis=1)
        rest, flat = self._rest[b], self._flat_rest[b]
        band = self.cfg.bend_yield * flat
        excess = length - rest
        over = np.abs(excess) > band
        rest[over] += min(1.0, self.cfg.bend_plasticity_per_s * h) * (
            excess[over] - np.sign(excess[over]) * band[over])
        np.clip(rest, 0.0, flat, out=rest)  # a view: self._rest changes in place

    def _refresh_candidates(self) -> None:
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
        self._candidates = (np.ascontiguousarray(ver[near]), np.ascontiguousarray(tri[near]))
        k = len(self._candidates[0])
        self._contact = np.zeros(k, dtype=np.bool_)
        self._normals = np.zeros((k, 3))
        self._barys = np.zeros((k, 3))
        self._x_at_candidates = self.x.copy()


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
