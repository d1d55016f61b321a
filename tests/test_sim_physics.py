"""topofold_sim with PyBullet: the bench, a seeded fling and its determinism (small cases)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.helpers.truth_checks import truth_problems
from topofold_sim import fingerprint
from topofold_sim.scene import Bench
from topofold_sim.session import SimSession

# A plain drop (no drags, no sleeves moved): the quickest valid fling, the fingerprint's.
QUICK = fingerprint.quick_config()

_HASH_SCRIPT = """
import sys
from topofold_sim.fingerprint import positions_sha256
print(positions_sha256(int(sys.argv[1])))
"""


def _positions_hash(seed: int) -> str:
    out = subprocess.run([sys.executable, "-c", _HASH_SCRIPT, str(seed)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


def test_same_seed_same_vertex_positions_in_fresh_processes() -> None:
    assert _positions_hash(5) == _positions_hash(5)


def test_home_pose_is_out_of_view_and_limits_are_enforced() -> None:
    with Bench() as bench:
        assert (bench.render().segmentation == bench.arm.body).sum() == 0
        report = bench.step(np.full(7, 100.0), False)
        assert set(report.velocity_clamped) == set(range(7))
        assert np.all(np.abs(bench.arm.qd) <= 2.61 + 1e-12)


def test_quick_fling_gives_a_valid_labelled_state() -> None:
    session = SimSession(QUICK)
    try:
        session.reset(3)
        obs = session.observe()
        graph = obs.truth
        assert 0.6 < graph.area_ratio <= 1.05
        pos = session.bench.cloth_positions()
        assert pos[:, 2].min() > -0.02 and pos[:, 2].max() < 0.1  # on the table
        assert all(e.d_ij + 1e-9 >= e.length for e in graph.edges)
        visible = [n for n in graph.nodes if n.visible]
        assert len(visible) >= len(graph.nodes) // 2
        for n in visible:  # every visible node lies on cloth (corners: within a pixel)
            u, v = int(n.pixel[0]), int(n.pixel[1])
            assert (obs.labels.layers[v - 1:v + 2, u - 1:u + 2] != 0).any(), n
        h, w = obs.frame.rgb.shape[:2]
        assert (h, w) == (256, 256) and obs.frame.depth_m.min() > 0.5
        # The camera image agrees with the labels: cloth pixels do not look like the table.
        rgb = obs.frame.rgb.astype(float)
        cloth = obs.labels.layers != 0
        table = np.median(rgb[~cloth], axis=0)
        assert np.median(np.abs(rgb[cloth] - table).sum(axis=1)) > 30
        # and the cloth is nearer the camera than the table where the labels put it.
        assert np.median(obs.frame.depth_m[cloth]) < np.median(obs.frame.depth_m[~cloth])
    finally:
        session.close()


def test_the_render_cues_change_the_look_not_the_jacket() -> None:
    """FlingConfig.render_cues (the closed loop for cue-trained weights) draws the seed's look
    with the cues; the seed's garment, its fling and its ground truth stay as without them."""
    from dataclasses import replace

    runs = {}
    for cues in (False, True):
        session = SimSession(replace(QUICK, fling=replace(QUICK.fling, render_cues=cues)))
        try:
            session.reset(3)
            obs = session.observe()
            runs[cues] = (session.scenario.appearance, session.bench.cloth_positions(),
                          obs.frame.rgb, obs.truth)
        finally:
            session.close()
    (plain, pos, rgb, truth), (cued, pos_c, rgb_c, truth_c) = runs[False], runs[True]
    assert plain.occlusion == 0.0 and plain.band_shade == 1.0 and plain.seam_shade == 1.0
    assert cued.occlusion > 0.0 and cued.band_shade < 1.0 and cued.seam_shade < 1.0
    assert cued.body_rgb == plain.body_rgb and cued.light_direction == plain.light_direction
    assert np.array_equal(pos, pos_c)
    assert [(n.id, n.type, n.pixel) for n in truth.nodes] == \
        [(n.id, n.type, n.pixel) for n in truth_c.nodes]
    assert np.abs(rgb.astype(int) - rgb_c).sum(axis=2).astype(bool).mean() > 0.01


def test_malformed_command_never_reaches_the_physics() -> None:
    session = SimSession(QUICK)
    try:
        session.reset(1)
        before = session.bench.arm.q.copy()
        from topofold_sim.errors import SimError
        for bad in (np.full(7, np.nan), np.zeros(6), np.array([np.inf] * 7)):
            with pytest.raises(SimError):
                session.step(bad, False)
        assert np.array_equal(session.bench.arm.q, before)
    finally:
        session.close()


def test_same_seed_same_vertex_positions_after_a_fold_in_one_process() -> None:
    """The cloth solver keeps no hidden state: two sessions of one seed, one sleeve fold each,
    end with identical vertex positions (PyBullet's own cloth could not promise this)."""
    from topofold_sim.scripted import fold_demo

    ends = []
    for _ in range(2):
        session = SimSession(QUICK)
        try:
            result = fold_demo(2, session=session, snapshots=False, only=("sleeve_left",))
            assert not result.exploded and result.area_ratios[-1] < result.area_ratios[0]
            ends.append(session.bench.cloth_positions())
            obs = session.observe()  # the truth after a real fold is as valid as a flat one
            regions = [r.members for r in session.truth._regions.values()]
            assert truth_problems(obs.truth, obs.labels.layers, regions,
                                  session.mesh.num_vertices) == []
            # The fold was seen: the sleeve's fabric turned over (folded at its root, so the
            # crease is the sleeve's root node and no new node is made).
            assert session.fold_events and session.fold_events[-1].folded_vertices > 20
        finally:
            session.close()
    assert np.array_equal(ends[0], ends[1])


def test_the_nudge_slides_the_garment_once_after_the_first_fold_lets_go() -> None:
    """``bench fold --disturb nudge``: not while the first fold holds the cloth, once when its
    gripper is open in the leave stage, never again; the same seed, the same nudge."""
    from types import SimpleNamespace

    from topofold.inprocess import Nudge

    session = SimSession(QUICK)
    try:
        session.reset(2)
        nudge = Nudge(2)
        assert np.allclose(nudge.shift_xy_m, Nudge(2).shift_xy_m)
        assert 0.06 <= np.linalg.norm(nudge.shift_xy_m) <= 0.10
        assert 10 <= abs(np.degrees(nudge.rotation_rad)) <= 20
        before = session.bench.cloth_positions()
        for stage, folds_done in (("place", 0), ("leave", 1)):
            nudge(session, SimpleNamespace(stage=stage, folds_done=folds_done))
        assert np.array_equal(session.bench.cloth_positions(), before)
        ctrl = SimpleNamespace(stage="leave", folds_done=0)
        nudge(session, ctrl)
        after = session.bench.cloth_positions()
        assert np.allclose(after.mean(axis=0)[:2] - before.mean(axis=0)[:2], nudge.shift_xy_m)
        nudge(session, ctrl)
        assert np.array_equal(session.bench.cloth_positions(), after)
        assert "slid" in nudge.describe()
        for _ in range(15):  # it lies as it lay: nothing springs or slides
            session.step(np.zeros(7), False)
        drift = np.linalg.norm(session.bench.cloth_positions() - after, axis=1)
        assert drift.max() < 0.01, f"a vertex moved {drift.max() * 100:.1f} cm after the nudge"
    finally:
        session.close()
