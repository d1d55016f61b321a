"""The hem study's replay (topofold_control.hem_study) on a flat jacket: what is held is carried
exactly, and a pinch between the hem corners lets them fall where two pinches do not."""

import numpy as np
import pytest

from topofold_control.hem_study import HemCase, parse_case, replay
from topofold_control.planner import Crease, FoldPlan, PlannerConfig
from topofold_sim.cloth import ClothConfig, PBDCloth
from topofold_sim.garment import JacketParams, build_jacket_mesh
from topofold_sim.truth import TruthGraph

HEM_RIGHT, HEM_LEFT = 0, 9


@pytest.fixture(scope="module")
def flat_case() -> HemCase:
    mesh = build_jacket_mesh(JacketParams())
    truth = TruthGraph(mesh)
    vertex = truth.node_vertices()
    x = mesh.rest.copy()
    x[:, 2] += ClothConfig().radius_m
    cloth = PBDCloth(mesh.triangles, mesh.rest, x)
    hem = x[[vertex[HEM_RIGHT], vertex[HEM_LEFT]]]
    top = x[vertex[4]]  # a neck point: the crease halfway up the body
    crease = Crease(np.array([0.0, (hem[:, 1].mean() + top[1]) / 2, 0.0]),
                    np.array([1.0, 0.0, 0.0]))
    targets = crease.mirror(hem) * [1, 1, 0] + [0, 0, PlannerConfig().place_height_m]
    plan = FoldPlan("body", HEM_RIGHT, crease, (HEM_RIGHT, HEM_LEFT), targets, True,
                    grasp_between=(HEM_RIGHT, HEM_LEFT))
    return HemCase(0, cloth, plan, vertex, 1.0 / 240.0)


def test_held_corners_reach_their_targets_and_one_pinch_between_them_does_not(flat_case):
    before = flat_case.cloth.x.copy()
    two = replay(flat_case, "two", settle_s=0.2)
    one = replay(flat_case, "one", settle_s=0.2)
    assert max(two.released_errors_m.values()) < 1e-3  # carried exactly, let go on target
    # the hem hangs from the middle pinch: its corners arrive far from their targets
    assert max(one.released_errors_m.values()) > max(two.released_errors_m.values()) + 0.05
    assert two.held_vertices > 0 and one.held_vertices > 0
    assert np.array_equal(flat_case.cloth.x, before)  # replayed on copies: the case untouched
    assert not np.allclose(two.final_positions, before)


def test_case_specs_parse_and_bad_ones_name_the_choices():
    assert parse_case("one") == ("one", None, None)
    assert parse_case("two@bend=0") == ("two", 0.0, None)
    assert parse_case("two@plastic=5") == ("two", None, 5.0)
    assert parse_case("one@bend=1@plastic=5") == ("one", 1.0, 5.0)
    with pytest.raises(ValueError, match="at most once"):
        parse_case("one@bend=1@bend=2")
    with pytest.raises(ValueError, match="not a number"):
        parse_case("one@bend=stiff")
    with pytest.raises(ValueError, match="one of"):
        parse_case("three")
    with pytest.raises(ValueError, match="@plastic=R"):
        parse_case("one@stretch=1")


def test_the_cantilever_droops_less_and_reads_longer_as_the_fabric_stiffens():
    from topofold_sim.fabric import cantilever

    limp, sim, stiff = (cantilever(b, 0.05) for b in (0.0, 0.02, 1.0))
    assert limp.droop_deg > 85 and np.isnan(limp.bending_length_m)  # hangs straight down
    assert sim.droop_deg > stiff.droop_deg
    assert 0 < sim.bending_length_m < stiff.bending_length_m
