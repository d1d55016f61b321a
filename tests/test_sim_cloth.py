"""The position-based cloth solver on its own: small seeded cases, no PyBullet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from topofold_sim.cloth import (
    ClothConfig,
    PBDCloth,
    bending_pairs,
)
from topofold_sim.garment import JacketParams, build_jacket_mesh


def _square(n: int = 6, spacing: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    rest = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    tris = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            tris += [(a, b, d), (a, d, c)]
    return np.array(tris), rest


def test_bending_pairs_are_the_vertices_opposite_interior_edges() -> None:
    tris = np.array([(0, 1, 2), (1, 3, 2)])
    assert bending_pairs(tris).tolist() == [[0, 3]]


def test_dropped_sheet_lands_flat_on_the_table_unstretched() -> None:
    tris, rest = _square()
    cloth = PBDCloth(tris, rest, rest + [0, 0, 0.05])
    for _ in range(30):
        cloth.step(1 / 30, 8)
    assert np.allclose(cloth.x[:, 2], cloth.cfg.radius_m, atol=1e-3)
    e = cloth.edges
    ratio = (np.linalg.norm(cloth.x[e[:, 0]] - cloth.x[e[:, 1]], axis=1)
             / np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1))
    assert 0.97 < ratio.min() and ratio.max() < 1.03
    assert np.abs(cloth.v).max() < 0.05


def test_a_sheet_dropped_on_another_stays_on_top() -> None:
    """Self-collision: the upper sheet of two identical ones never passes through the lower."""
    tris, rest = _square()
    n = len(rest)
    both = np.concatenate([tris, tris + n])
    upper = rest + [0.01, 0.01, 0.03]
    cloth = PBDCloth(both, np.concatenate([rest, rest]), np.concatenate([rest, upper]),
                     ClothConfig(mass_kg=0.02))
    for _ in range(30):
        cloth.step(1 / 30, 8)
    gap = cloth.x[n:, 2].mean() - cloth.x[:n, 2].mean()
    assert gap >= 0.8 * cloth.cfg.thickness_m
    assert cloth.x[n:, 2].min() > cloth.x[:n, 2].max() - 1e-3


def test_table_friction_stops_a_sliding_sheet_like_coulomb() -> None:
    """A sheet sliding at v stops within about v^2 / (2 mu g)."""
    tris, rest = _square()
    cloth = PBDCloth(tris, rest, rest + [0, 0, ClothConfig().radius_m])
    for _ in range(5):
        cloth.step(1 / 30, 8)
    start = cloth.x[:, 0].mean()
    v0 = 0.5
    cloth.v[:, 0] = v0
    for _ in range(30):
        cloth.step(1 / 30, 8)
    slid = cloth.x[:, 0].mean() - start
    coulomb = v0 ** 2 / (2 * cloth.cfg.table_friction * 9.81)
    assert 0.5 * coulomb < slid < 1.5 * coulomb
    assert np.abs(cloth.v).max() < 1e-3


def test_pinned_vertices_follow_their_targets_and_fall_when_released() -> None:
    tris, rest = _square()
    cloth = PBDCloth(tris, rest, rest + [0, 0, 0.002])
    cloth.pin(np.array([0]), rest[[0]] + [0.0, 0.0, 0.05])
    for _ in range(15):
        cloth.step(1 / 30, 8)
    assert np.allclose(cloth.x[0], rest[0] + [0, 0, 0.05])
    cloth.unpin()
    for _ in range(30):
        cloth.step(1 / 30, 8)
    assert cloth.x[0, 2] < 0.01  # released, it falls


def test_jacket_layers_keep_their_order_after_a_drop() -> None:
    mesh = build_jacket_mesh(JacketParams())
    cloth = PBDCloth(mesh.triangles, mesh.rest, mesh.rest + [0, 0, 0.05])
    for _ in range(20):
        cloth.step(1 / 30, 8)
    front = (mesh.layer == 1) & ~mesh.stitched
    back = (mesh.layer == 0) & ~mesh.stitched
    assert cloth.x[front, 2].mean() > cloth.x[back, 2].mean() + 0.5 * cloth.cfg.thickness_m


def test_a_released_folded_stack_stays_where_it_was_laid() -> None:
    """Seed 11's jacket, folded three times and let go (tests/golden: the state a quarter
    second after the release, layers interpenetrating where the stack is thick): self-collision
    contacts between the layers must not push it across the table. With table-resting fabric
    locked out of the contact correction only the upper layer moved, along tilted triangles'
    normals: this stack slid 11 cm in 2 s (in the bench it went off the table)."""
    state = np.load(Path(__file__).parent / "golden" / "released_stack_seed11.npz")
    cloth = PBDCloth(state["triangles"], state["rest"], state["x"])
    cloth.v[:] = state["v"]
    start = cloth.x[:, :2].mean(axis=0)
    for _ in range(60):  # 2 s at the sim's 240 Hz
        cloth.step(1 / 30, 8)
    drift = float(np.linalg.norm(cloth.x[:, :2].mean(axis=0) - start))
    assert drift < 0.005, f"the released stack moved {drift * 100:.1f} cm"
    for _ in range(30):  # the interpenetrating layers come apart within 3 s
        cloth.step(1 / 30, 8)
    moves = _tick_moves(cloth, 15)
    assert np.percentile(moves, 99) < 6e-4 and moves.max() < 3e-3, "the stack is not at rest"


def _tick_moves(cloth: PBDCloth, ticks: int) -> np.ndarray:
    """[ticks, N] how far each vertex moved in each of ``ticks`` 30 Hz ticks."""
    moves = []
    for _ in range(ticks):
        x = cloth.x.copy()
        cloth.step(1 / 30, 8)
        moves.append(np.linalg.norm(cloth.x - x, axis=1))
    return np.array(moves)


def _heap(cfg: ClothConfig) -> PBDCloth:
    state = np.load(Path(__file__).parent / "golden" / "heap_seed16.npz")
    cloth = PBDCloth(state["triangles"], state["rest"], state["x"], cfg)
    cloth.v[:] = state["v"]
    return cloth


def _max_stretch(cloth: PBDCloth) -> float:
    rest = np.load(Path(__file__).parent / "golden" / "heap_seed16.npz")["rest"]
    e = cloth.edges
    length = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    return float((np.linalg.norm(cloth.x[e[:, 0]] - cloth.x[e[:, 1]], axis=1) / length).max())


def test_a_heap_of_folded_fabric_comes_to_rest() -> None:
    """Seed 16's jacket after its third body fold (fold bench, full perception; tests/golden:
    the state half a second after the release), a heap 7 cm high where vertices lie pressed
    between the layers above and below. With each contact corrected in turn (Gauss-Seidel)
    such a vertex was thrown back and forth by the sum of its 6-16 contacts, the heap gained
    energy and exploded 2 s later (edges at 3.5x their length: 2 of the 40 closed-loop
    trials). Averaged contacts without bounce settle it."""
    cloth = _heap(ClothConfig())
    for _ in range(90):
        cloth.step(1 / 30, 8)
    moves = _tick_moves(cloth, 15)
    assert np.percentile(moves, 99) < 6e-4 and moves.max() < 3e-3, "the heap is not at rest"
    assert _max_stretch(cloth) < 1.3
    old = _heap(ClothConfig(averaged_contacts=False, contact_bounce=True))
    for _ in range(30):
        old.step(1 / 30, 8)
    assert _max_stretch(old) > 1.5  # the solver before: on its way to blowing up (3.5x at 3 s)


def test_a_cloth_moved_rigidly_keeps_its_shape_and_stays_at_rest() -> None:
    """The nudge of ``bench fold --disturb nudge``: seed 11's settled stack slid 8 cm and
    turned 15 degrees keeps every distance between its vertices and lies as still as before."""
    state = np.load(Path(__file__).parent / "golden" / "released_stack_seed11.npz")
    cloth = PBDCloth(state["triangles"], state["rest"], state["x"])
    cloth.v[:] = state["v"]
    for _ in range(90):
        cloth.step(1 / 30, 8)
    before = cloth.x.copy()
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    cloth.move_rigidly(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.array([0.08, 0, 0]))
    assert np.allclose(cloth.x.mean(axis=0), before.mean(axis=0) + [0.08, 0, 0])
    pairs = np.random.default_rng(0).integers(0, len(before), (500, 2))
    d0 = np.linalg.norm(before[pairs[:, 0]] - before[pairs[:, 1]], axis=1)
    d1 = np.linalg.norm(cloth.x[pairs[:, 0]] - cloth.x[pairs[:, 1]], axis=1)
    assert np.allclose(d0, d1, atol=1e-12) and not cloth.v.any()
    moves = _tick_moves(cloth, 15)
    assert np.percentile(moves, 99) < 6e-4 and moves.max() < 3e-3, "the moved stack stirred"
    cloth.pin(np.array([0]), cloth.x[:1])
    with pytest.raises(ValueError, match="pinned"):
        cloth.move_rigidly(np.eye(3), np.zeros(3))


def test_a_plastic_crease_springs_back_less_than_an_elastic_one():
    """bend_plasticity_per_s: a strip folded in two on the table and held there 1 s keeps
    more of its fold once let go than the elastic cloth (the sim's default) does."""
    import dataclasses

    from topofold_sim.cloth import ClothConfig, PBDCloth
    from topofold_sim.fabric import strip_mesh

    rest, tris = strip_mesh(0.10)  # x from -0.10 to 0.10: fold the x > 0 half over
    end = np.nonzero(np.isclose(rest[:, 0], rest[:, 0].max()))[0]
    results = {}
    for rate in (0.0, 5.0):
        cfg = dataclasses.replace(ClothConfig(), bend_plasticity_per_s=rate)
        x = rest + [0.0, 0.0, cfg.radius_m]
        cloth = PBDCloth(tris, rest, x, cfg)
        start = cloth.x[end].copy()
        for k in range(1, 241):  # the free end over on a half circle about x = 0 in 1 s
            a = np.pi * k / 240
            target = start.copy()
            target[:, 0] = start[:, 0] * np.cos(a)
            target[:, 2] = cfg.radius_m + 0.004 + start[:, 0] * np.sin(a)
            cloth.pin(end, target)
            cloth.step(1 / 240)
        for _ in range(240):  # held folded
            cloth.step(1 / 240)
        cloth.unpin()
        for _ in range(480):
            cloth.step(1 / 240)
        # off its folded place (x = -0.10): the elastic crease pushes the flap on past it
        results[rate] = float(np.abs(cloth.x[end, 0] + 0.10).mean())
    assert results[5.0] < 0.7 * results[0.0], results


def test_set_fabric_changes_a_fork_and_not_the_cloth_it_came_from():
    from topofold_sim.cloth import PBDCloth
    from topofold_sim.fabric import strip_mesh

    rest, tris = strip_mesh(0.05)
    cloth = PBDCloth(tris, rest, rest + [0.0, 0.0, 0.01])
    other = cloth.fork()
    other.set_fabric(bend_stiffness=0.5)
    assert other.cfg.bend_stiffness == 0.5 and cloth.cfg.bend_stiffness == 0.02
    assert np.all(other._k[other._bend_from:] == 0.5)
    assert np.all(cloth._k[cloth._bend_from:] == 0.02)
    assert np.all(other._k[:other._bend_from] == cloth._k[:cloth._bend_from])
