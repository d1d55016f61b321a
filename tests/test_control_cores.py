"""topofold_control cores: kinematics against the sim, IK and its limits, the planner on
graphs whose answer is known, the trajectory equations, the law and the watchdog."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from msgs_json import DeformationJacobian, TopoGraph
from msgs_json.codec import decode
from msgs_json.types import GraphEdge, GraphNode, Region
from topofold_control.arm import POSTURE_Q_RAD, DiffIK
from topofold_control.controller import ControllerConfig, ControllerInput, FoldController
from topofold_control.law import LawConfig, jacobian_velocity
from topofold_control.planner import (
    LONG_SLEEVE_FIRST_HALF,
    Crease,
    PlannerConfig,
    body_plan,
    max_diameter,
    plan_next,
    sleeve_plans,
)
from topofold_control.trajectory import FoldTrajectory
from topofold_sim import panda

DT = 1 / 30
BASE_XY = np.array(panda.BASE_XYZ_M[:2])


@pytest.fixture(scope="module")
def ik() -> DiffIK:
    return DiffIK()


def test_pinocchio_fk_matches_the_sim_to_a_micrometre(ik: DiffIK) -> None:
    from topofold_sim.scene import Bench

    rng = np.random.default_rng(1)
    with Bench() as bench:
        for _ in range(20):
            q = rng.uniform(panda.Q_MIN_RAD, panda.Q_MAX_RAD)
            bench.arm.reset(q)
            assert np.abs(ik.model.grasp_position(q) - bench.arm.grasp_point()).max() < 1e-6


def test_jacobian_matches_finite_differences_of_fk(ik: DiffIK) -> None:
    q = np.array(POSTURE_Q_RAD) + 0.1
    jac = ik.model.jacobian(q)[:3]
    num = np.zeros((3, 7))
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = 1e-6
        num[:, j] = (ik.model.grasp_position(q + dq) - ik.model.grasp_position(q - dq)) / 2e-6
    assert np.abs(jac - num).max() < 1e-6


def test_ik_reaches_random_reachable_points(ik: DiffIK) -> None:
    rng = np.random.default_rng(0)
    q, qd = np.array(POSTURE_Q_RAD), np.zeros(7)
    for _ in range(6):
        goal = rng.uniform([-0.3, -0.25, 0.03], [0.3, 0.2, 0.25])
        for _ in range(120):
            v = 3.0 * (goal - ik.model.grasp_position(q))
            v *= min(1.0, 0.3 / max(np.linalg.norm(v), 1e-9))
            qd = ik.command(q, qd, v, DT).qd
            q = q + qd * DT
        assert np.linalg.norm(ik.model.grasp_position(q) - goal) < 0.003, goal


def test_limits_hold_under_adversarial_targets(ik: DiffIK) -> None:
    """Random huge, reversing and out-of-workspace targets: every command keeps the position,
    velocity and acceleration limits (checked on each one), and the grasp point stays in the
    workspace box."""
    rng = np.random.default_rng(2)
    q, qd = np.array(POSTURE_Q_RAD), np.zeros(7)
    for k in range(600):
        v = rng.normal(scale=5.0, size=3) if k % 50 else np.array([0.0, 0.0, -50.0])
        cmd = ik.command(q, qd, v, DT)
        assert ik.admissible(q, qd, cmd.qd, DT)
        assert np.all(np.abs(cmd.qd) <= panda.QD_MAX_RAD_S)
        assert np.all(np.abs(cmd.qd - qd) <= panda.QDD_MAX_RAD_S2 * DT + 1e-9)
        q = q + cmd.qd * DT
        qd = cmd.qd
        assert np.all(q >= panda.Q_MIN_RAD) and np.all(q <= panda.Q_MAX_RAD)
        assert ik.cfg.workspace.contains(ik.model.grasp_position(q), tol=0.02)
    # Joint-space commands towards a goal beyond the limits stop at them.
    for _ in range(300):
        qd = ik.joint_command(q, qd, np.full(7, 10.0), DT)
        q = q + qd * DT
    assert np.all(q <= panda.Q_MAX_RAD)


def test_a_joint_on_its_limit_is_locked_and_the_others_carry_on(ik: DiffIK) -> None:
    """Seed 31's lift from the arm's inner reach: the elbow (joint 4) on its lower limit and
    the solution pushing it further. Scaling the whole command stopped the arm dead for 10 s;
    locking the elbow, the other six joints raise the grasp on its path, every command within
    the limits."""
    q = np.array([-0.503, 0.044, 0.058, ik.q_lo[3], 0.242, 3.164, 0.776])
    qd = np.zeros(7)
    v = np.array([-0.109, 0.023, 0.224])
    start = ik.model.grasp_position(q)
    first = ik.command(q, qd, v, DT)
    assert 3 in first.limited_joints and first.qd[3] == 0.0 and np.abs(first.qd).max() > 0.1
    for _ in range(30):
        cmd = ik.command(q, qd, v, DT)
        assert ik.admissible(q, qd, cmd.qd, DT)
        q, qd = q + cmd.qd * DT, cmd.qd
        assert np.all(q >= ik.q_lo - 1e-9) and np.all(q <= ik.q_hi + 1e-9)
    moved = ik.model.grasp_position(q) - start
    cosine = float(moved @ v) / (np.linalg.norm(moved) * np.linalg.norm(v))
    assert moved[2] > 0.15 and cosine > 0.97


def test_singularity_scale_follows_moveit_servo_thresholds(ik: DiffIK) -> None:
    assert ik._singularity_scale(5.0) == 1.0
    assert ik._singularity_scale(23.5) == pytest.approx(0.5)
    assert ik._singularity_scale(30.0) == 0.0 and ik._singularity_scale(math.inf) == 0.0


# --- planner --------------------------------------------------------------------------------

def _graph(points: dict[int, tuple[float, float]], regions: list[tuple[str, list[int]]],
           types: dict[int, str] | None = None, stamp_ns: int = 0) -> TopoGraph:
    types = types or {}
    member: dict[int, list[int]] = {i: [] for i in points}
    for rid, (_, nodes) in enumerate(regions):
        for n in nodes:
            member[n].append(rid)
    nodes = tuple(GraphNode(id=i, type=types.get(i, "vertex"), p=(x, y, 0.0),
                            velocity=(0.0, 0.0, 0.0), h=0.0, p_c=(0.0, 0.0, 0.0),
                            regions=tuple(member[i]), pixel=None, visible=True)
                  for i, (x, y) in points.items())
    edges, seen = [], set()
    for kind, ring in regions:
        pairs = list(zip(ring, ring[1:], strict=False))
        if kind == "body":
            pairs.append((ring[-1], ring[0]))
        for a, b in pairs:
            if frozenset((a, b)) in seen:
                continue
            seen.add(frozenset((a, b)))
            d = math.dist(points[a], points[b])
            edges.append(GraphEdge(source=a, target=b, length=d, stretch=1.0, d_ij=d,
                                   p_ij=(0.0, 0.0, 0.0), r_ij=(0.0, 0.0, 0.0)))
    return TopoGraph(stamp_ns=stamp_ns, frame_id="table", seq=0, source="truth", nodes=nodes,
                     edges=tuple(edges),
                     regions=tuple(Region(id=k, kind=kind, layer=0, nodes=tuple(r))
                                   for k, (kind, r) in enumerate(regions)))


def test_planner_folds_a_long_rectangle_across_its_long_axis() -> None:
    """A 0.4 x 0.2 rectangle: folding it in half across the long side gives a 0.2 x 0.2
    square (diameter 0.283); along the long side 0.4 x 0.1 (0.412): the planner must pick the
    first, grasp a far corner and send the folded corners to their mirror images (the corners
    0.2 apart, one fold: ``split_hem_fold`` off; split, see the test below)."""
    pts = {0: (-0.2, -0.1), 1: (0.2, -0.1), 2: (0.2, 0.1), 3: (-0.2, 0.1)}
    plan = body_plan(_graph(pts, [("body", [0, 1, 2, 3])]),
                     PlannerConfig(split_hem_fold=False), BASE_XY)
    assert abs(plan.crease.direction[0]) < 1e-9  # a vertical line
    assert abs(plan.crease.point[0]) < 0.021  # through the middle
    after = np.array([pts[i] + (0.0,) for i in pts])
    after[list(plan.feature_nodes)] = plan.targets
    cuts = np.array([[plan.crease.point[0], y, 0.0] for y in (-0.1, 0.1)])
    assert max_diameter(np.vstack([after, cuts])) == pytest.approx(math.hypot(0.2, 0.2),
                                                                    abs=0.03)
    assert plan.grasp_node in plan.feature_nodes and len(plan.feature_nodes) == 2


def test_a_body_grasp_the_arm_failed_to_reach_gives_way_to_the_next_best_fold() -> None:
    """The rectangle above folded with a grasp the approach timed out on: the planner picks a
    fold whose grasp point lies away from it (the other half, or another line); the controller
    records the unreached point when its approach times out."""
    pts = {0: (-0.2, -0.1), 1: (0.2, -0.1), 2: (0.2, 0.1), 3: (-0.2, 0.1)}
    g = _graph(pts, [("body", [0, 1, 2, 3])])
    cfg = PlannerConfig(split_hem_fold=False)
    first = body_plan(g, cfg, BASE_XY)

    def grasp_xy(plan):
        ids = plan.grasp_between or (plan.grasp_node,)
        return np.mean([pts[i] for i in ids], axis=0)

    again = body_plan(g, cfg, BASE_XY, avoid_xy=(grasp_xy(first),))
    assert np.linalg.norm(grasp_xy(again) - grasp_xy(first)) > cfg.avoid_radius_m
    far = body_plan(g, cfg, BASE_XY, avoid_xy=(np.array([5.0, 5.0]),))
    assert far.grasp_node == first.grasp_node and far.grasp_between == first.grasp_between
    ctrl = FoldController(ControllerConfig(settle_s=0.0, approach_timeout_s=0.0))
    ctrl.plan = first
    ctrl._waypoints = [np.array([0.0, 0.1, 0.05]), np.array([0.1, 0.2, 0.0])]
    ctrl._ticks_in_stage = 1
    ctrl._approach(ControllerInput(0.0, np.array(panda.HOME_Q_RAD), np.zeros(7), False, g),
                   np.zeros(3))
    assert ctrl.stage == "leave" and np.allclose(ctrl.unreached_xy, [[0.1, 0.2]])


def test_the_planners_inner_reach_is_the_iks() -> None:
    """``min_reach_m`` is what the controller's IK reaches at table height from its posture,
    gripper down: points ahead of and beside the base just beyond it are reached to 1 mm; one
    well inside it (0.22 m) is not."""
    ik = DiffIK()
    base = np.array(panda.BASE_XYZ_M)

    def reaches(direction_deg: float, distance_m: float) -> bool:
        th = math.radians(direction_deg)
        goal = base + [distance_m * math.sin(th), distance_m * math.cos(th), 0.0]
        goal[2] = 0.01
        q, qd = np.array(POSTURE_Q_RAD, dtype=float), np.zeros(7)
        for _ in range(240):  # 8 s at 30 Hz, the approach's speed and gain
            v = 6.0 * (goal - ik.model.grasp_position(q))
            v *= min(1.0, 0.3 / max(float(np.linalg.norm(v)), 1e-12))
            qd = ik.command(q, qd, v, 1.0 / 30.0).qd
            q = q + qd / 30.0
        return float(np.linalg.norm(goal - ik.model.grasp_position(q))) < 0.001

    inner = PlannerConfig().min_reach_m
    assert all(reaches(d, inner + 0.01) for d in (-40.0, 0.0, 40.0))
    assert not reaches(0.0, 0.22)


def test_a_body_grasp_inside_the_arms_inner_reach_gives_way() -> None:
    """A square body lying close to the robot: its hem (the near-side grasp the planner
    prefers) lies inside the inner reach (``min_reach_m``), so another fold is chosen whose
    grasp point the arm can take; without the inner reach the hem is grasped."""
    pts = {0: (-0.15, -0.32), 1: (0.15, -0.32), 2: (0.15, 0.02), 3: (-0.15, 0.02)}
    g = _graph(pts, [("body", [0, 1, 2, 3])])

    def grasp_distance(cfg):
        plan = body_plan(g, cfg, BASE_XY)
        ids = plan.grasp_between or (plan.grasp_node,)
        return float(np.linalg.norm(np.mean([pts[i] for i in ids], axis=0) - BASE_XY))

    assert grasp_distance(PlannerConfig(min_reach_m=0.0)) < 0.28
    assert grasp_distance(PlannerConfig()) >= PlannerConfig().min_reach_m


def test_the_grasp_descent_ends_where_it_stalls_a_few_mm_above_its_goal() -> None:
    """A descent stalled 5 mm above the grasp goal (fingers on a stack, or the IK's offset)
    closes after contact_stall_s; 3 cm above it keeps descending."""
    cfg = ControllerConfig(settle_s=0.0)
    q = np.array(panda.HOME_Q_RAD)
    goal = np.array([0.1, -0.1, 0.013])
    for offset, closes in ((np.array([0.002, 0.0, 0.005]), True),
                           (np.array([0.0, 0.0, 0.03]), False)):
        ctrl = FoldController(cfg)
        ctrl.plan = body_plan(_graph({0: (-0.2, -0.1), 1: (0.2, -0.1), 2: (0.2, 0.1),
                                      3: (-0.2, 0.1)}, [("body", [0, 1, 2, 3])]),
                              PlannerConfig(), BASE_XY)
        ctrl._waypoints = [goal.copy()]
        inp = ControllerInput(0.0, q, np.zeros(7), False, None)
        for tick in range(int(cfg.contact_stall_s * cfg.rate_hz) + 3):
            ctrl._ticks_in_stage = tick
            ctrl._approach(inp, goal + offset)
            if ctrl._closed:
                break
        assert ctrl._closed == closes, offset


def test_a_close_on_nothing_regrasps_lower_then_gives_the_fold_up() -> None:
    """The gripper reports nothing held after closing: it opens and goes regrasp_step_m lower
    (not below the table's fabric height), at most max_regrasps times; then the fold is left at
    once (before: it waited the 20 s approach timeout and logged the point unreachable)."""
    cfg = ControllerConfig(settle_s=0.0)
    ctrl = FoldController(cfg)
    ctrl.plan = body_plan(_graph({0: (-0.2, -0.1), 1: (0.2, -0.1), 2: (0.2, 0.1),
                                  3: (-0.2, 0.1)}, [("body", [0, 1, 2, 3])]),
                          PlannerConfig(), BASE_XY)
    ctrl._enter("approach")
    goal = np.array([0.1, -0.1, 0.02])
    ctrl._waypoints = [goal.copy()]
    ctrl._grasp_offset = np.zeros(3)
    inp = ControllerInput(0.0, np.array(panda.HOME_Q_RAD), np.zeros(7), False, None)
    heights = []
    for _ in range(200):
        if ctrl.stage != "approach":
            break
        here = ctrl._waypoints[-1].copy()  # the arm at its goal
        ctrl._approach(inp, here)
        if ctrl._closed:
            heights.append(round(float(here[2]), 4))
        ctrl._ticks_in_stage += 1
    assert sorted(set(heights), reverse=True) == [0.02, 0.012, 0.004]
    assert ctrl.stage == "leave" and "closed on nothing" in ctrl.message
    assert np.isclose(ctrl._grasp_offset[2], -0.016)
    # ... and the next body fold grasps elsewhere.
    assert np.allclose(ctrl.unreached_xy, [goal[:2]])


def _folded_diameter(poly: np.ndarray, point: np.ndarray, direction: np.ndarray) -> float:
    """Oracle: clip the polygon by the line (Sutherland-Hodgman), mirror one side onto the
    other, and measure the diameter of both pieces, for either side folded (the smaller)."""
    normal = np.array([-direction[1], direction[0]])

    def clip(keep_positive: bool) -> list[np.ndarray]:
        out = []
        for k in range(len(poly)):
            a, b = poly[k], poly[(k + 1) % len(poly)]
            sa, sb = (a - point) @ normal, (b - point) @ normal
            if not keep_positive:
                sa, sb = -sa, -sb
            if sa >= 0:
                out.append(a)
            if (sa >= 0) != (sb >= 0):
                out.append(a + sa / (sa - sb) * (b - a))
        return out

    best = math.inf
    for folded_positive in (True, False):
        stay, moved = clip(not folded_positive), clip(folded_positive)
        if not stay or not moved:
            continue
        mirrored = [m - 2 * ((m - point) @ normal) * normal for m in moved]
        pts = np.array(stay + mirrored)
        best = min(best, max_diameter(np.c_[pts, np.zeros(len(pts))]))
    return best


def test_planner_picks_the_diameter_minimising_crease_of_an_l_shape() -> None:
    """An L of two 0.3 x 0.1 arms, against a brute-force oracle over a finer grid of lines
    (the preference for contour-parallel creases off: pure diameter minimisation)."""
    pts = {0: (0.0, 0.0), 1: (0.3, 0.0), 2: (0.3, 0.1), 3: (0.1, 0.1), 4: (0.1, 0.3),
           5: (0.0, 0.3)}
    poly = np.array(list(pts.values()))
    plan = body_plan(_graph(pts, [("body", list(pts))]),
                     PlannerConfig(crease_angles=48, crease_offsets=41, contour_tie_m=0.0),
                     BASE_XY)
    chosen = _folded_diameter(poly, plan.crease.point[:2], plan.crease.direction[:2])
    centre = poly.mean(axis=0)
    oracle = math.inf
    for th in np.linspace(0, math.pi, 180, endpoint=False):
        d = np.array([math.cos(th), math.sin(th)])
        n = np.array([-d[1], d[0]])
        span = (poly - centre) @ n
        for off in np.linspace(span.min(), span.max(), 120)[1:-1]:
            oracle = min(oracle, _folded_diameter(poly, centre + off * n, d))
    before = max_diameter(np.c_[poly, np.zeros(len(poly))])
    assert chosen <= oracle * 1.03 and chosen < 0.8 * before


def test_planner_prefers_a_hem_parallel_crease_and_grasps_between_the_hem_corners() -> None:
    """A body turned by 20 degrees (0.30 wide, 0.34 long, a sleeve node lying across it): the
    crease runs parallel to the hem, the grasp is between the hem's corners (never the sleeve
    node, though it lies farther out), and the corners' targets are their mirror images."""
    th = math.radians(20.0)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    body = {0: (0.15, -0.17), 1: (0.15, 0.17), 2: (-0.15, 0.17), 3: (-0.15, -0.17)}
    pts = {i: tuple(rot @ np.array(p)) for i, p in body.items()}
    pts[4] = tuple(rot @ np.array([0.0, -0.19]))  # a cuff lying just past the hem
    g = _graph(pts, [("body", [0, 1, 2, 3]), ("sleeve", [4])], types={4: "sleeve"})
    plan = body_plan(g, PlannerConfig(split_hem_fold=False), BASE_XY)
    hem = (rot @ np.array([1.0, 0.0]))
    assert abs(abs(float(plan.crease.direction[:2] @ hem)) - 1.0) < 1e-6
    assert plan.grasp_between is not None and set(plan.grasp_between) in ({0, 3}, {1, 2})
    assert plan.grasp_node != 4 and plan.then is None
    folded = np.array([pts[i] + (0.0,) for i in plan.feature_nodes])
    assert np.allclose(plan.targets[:, :2], plan.crease.mirror(folded)[:, :2])


def test_a_wide_hem_is_folded_one_corner_after_the_other_about_one_crease() -> None:
    """The same body with the split on: part 1 grasps one hem corner and sends it alone
    to its mirror image; part 2 grasps the other corner, about the same crease, and is judged
    on both corners, the first held at its target. Corners nearer than split_min_span_m: one
    fold, grasped between them."""
    th = math.radians(20.0)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    body = {0: (0.15, -0.17), 1: (0.15, 0.17), 2: (-0.15, 0.17), 3: (-0.15, -0.17)}
    pts = {i: tuple(rot @ np.array(p)) for i, p in body.items()}
    g = _graph(pts, [("body", [0, 1, 2, 3])])
    first = body_plan(g, PlannerConfig(split_hem_fold=True), BASE_XY)
    second = first.then
    assert second is not None and second.then is None
    corners = {first.grasp_node, second.grasp_node}
    assert corners in ({0, 3}, {1, 2}) and first.grasp_between is None
    assert first.feature_nodes == (first.grasp_node,)
    assert set(second.feature_nodes) == corners and second.held_nodes == first.feature_nodes
    assert np.allclose(second.crease.point, first.crease.point)
    for plan in (first, second):
        p = np.array([pts[i] + (0.0,) for i in plan.feature_nodes])
        assert np.allclose(plan.targets[:, :2], plan.crease.mirror(p)[:, :2])
    narrow = body_plan(g, PlannerConfig(split_hem_fold=True, split_min_span_m=0.31), BASE_XY)
    assert narrow.then is None and narrow.grasp_between is not None


def test_sleeve_plan_mirrors_the_sleeve_about_its_root_line() -> None:
    # Body square with a sleeve leaving its right side at node 2 (between armpit 1, shoulder 3).
    pts = {0: (-0.1, -0.1), 1: (0.1, -0.1), 2: (0.1, 0.0), 3: (0.1, 0.1), 4: (-0.1, 0.1),
           5: (0.15, 0.0), 6: (0.2, 0.0)}
    g = _graph(pts, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6])],
               types={2: "sleeve", 5: "sleeve", 6: "sleeve"})
    plans = sleeve_plans(g, PlannerConfig(), BASE_XY)
    assert len(plans) == 1
    plan = plans[0]
    assert plan.grasp_node == 6 and plan.feature_nodes == (5, 6)
    assert np.allclose(plan.targets[:, :2], [[0.05, 0.0], [0.0, 0.0]])
    given_up = plan_next(g, PlannerConfig(done_diameter_m=0.0), BASE_XY, 0,
                         given_up=frozenset({plans[0].kind}))
    assert given_up is not None and given_up.kind == "body"  # the sleeve was tried enough
    # Folded already (cuff over the body): nothing to do.
    pts[5], pts[6] = (0.05, 0.0), (0.0, 0.0)
    assert sleeve_plans(_graph(pts, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6])]),
                        PlannerConfig(), BASE_XY) == []


def test_a_sleeve_flung_down_the_body_side_is_folded_about_a_turned_line_onto_the_body() -> None:
    """A sleeve leaving the right side 20 degrees off it, down towards the hem: mirrored about
    the seam its cuff lands 6 cm below the hem; the planner turns the line about the root so
    the whole sleeve lands on the body (a sleeve that fits about the seam keeps the seam:
    test_sleeve_plan_mirrors_the_sleeve_about_its_root_line)."""
    from topofold_control.planner import _hull_equations, _outside

    ax = np.array([math.sin(math.radians(20)), -math.cos(math.radians(20))])
    pts = {0: (-0.15, -0.17), 1: (0.15, -0.17), 2: (0.15, 0.05), 3: (0.15, 0.17),
           4: (-0.15, 0.17)}
    for k, node in enumerate((5, 6, 7), start=1):
        pts[node] = tuple(np.array(pts[2]) + 0.1 * k * ax)
    g = _graph(pts, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6, 7])],
               types={i: "sleeve" for i in (2, 5, 6, 7)})
    hull = _hull_equations(np.array([pts[i] + (0.0,) for i in range(5)]))
    seam = sleeve_plans(g, PlannerConfig(sleeve_crease_max_deg=0.0), BASE_XY, 2)
    assert len(seam) == 1 and _outside(hull, seam[0].targets[-1])[0] > 0.05
    (plan,) = sleeve_plans(g, PlannerConfig(), BASE_XY, 2)
    assert np.allclose(plan.crease.point[:2], pts[2])
    assert abs(plan.crease.direction[0]) > 0.05  # turned off the vertical seam
    assert _outside(hull, plan.targets).max() <= 0.01


def test_a_sleeve_stub_is_not_folded() -> None:
    """A 4 cm sleeve run (a folded sleeve's edge read as a sleeve) plans no fold; 10 cm does."""
    pts = {0: (-0.1, -0.1), 1: (0.1, -0.1), 2: (0.1, 0.0), 3: (0.1, 0.1), 4: (-0.1, 0.1),
           5: (0.12, 0.0), 6: (0.14, 0.0)}
    regions = [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6])]
    types = {2: "sleeve", 5: "sleeve", 6: "sleeve"}
    assert sleeve_plans(_graph(pts, regions, types=types), PlannerConfig(), BASE_XY) == []
    pts[5], pts[6] = (0.15, 0.0), (0.2, 0.0)
    assert len(sleeve_plans(_graph(pts, regions, types=types), PlannerConfig(), BASE_XY)) == 1


def test_long_sleeves_are_split_only_while_the_fold_budget_leaves_the_body_its_fold() -> None:
    """Two long sleeves (cuffs landing 10 and 5 cm past the body when folded at the root): a
    first-half fold each when the budget holds 2 + 2 + 1 folds, for the farther one only with
    4, for neither with 3 (each sleeve once, then the body)."""
    pts = {0: (-0.1, -0.1), 1: (0.1, -0.1), 2: (0.1, 0.0), 3: (0.1, 0.1), 4: (-0.1, 0.1),
           8: (-0.1, 0.0), 5: (0.2, 0.0), 6: (0.3, 0.0), 7: (0.4, 0.0),
           9: (-0.18, 0.0), 10: (-0.27, 0.0), 11: (-0.35, 0.0)}
    g = _graph(pts, [("body", [0, 1, 2, 3, 4, 8]), ("sleeve", [2, 5, 6, 7]),
                     ("sleeve", [8, 9, 10, 11])],
               types={i: "sleeve" for i in (2, 5, 6, 7, 8, 9, 10, 11)})

    def firsts(folds_left):
        plans = sleeve_plans(g, PlannerConfig(), BASE_XY, folds_left)
        return [p.grasp_node for p in plans if p.note == LONG_SLEEVE_FIRST_HALF], len(plans)

    assert firsts(None) == ([7, 11], 4) and firsts(5) == ([7, 11], 4)
    assert firsts(4) == ([7], 3)
    assert firsts(3) == ([], 2) and firsts(1) == ([], 2)


# --- trajectory ------------------------------------------------------------------------------

def _trajectory(place_path: str = "line") -> tuple[FoldTrajectory, np.ndarray]:
    crease = Crease(point=np.array([0.0, 0.0, 0.0]), direction=np.array([0.0, 1.0, 0.0]))
    start = np.array([[0.1, 0.0, 0.0], [0.2, 0.05, 0.0]])
    return FoldTrajectory(crease, start, crease.mirror(start), place_path=place_path), start


def test_place_arc_keeps_the_nodes_on_their_circles_to_the_targets() -> None:
    traj, start = _trajectory("arc")
    assert np.allclose(traj.place(0.0), traj.lift(1.0)) and np.allclose(traj.place(1.0),
                                                                          traj.targets)
    for tau in np.linspace(0, 1, 9):
        p = traj.place(tau)
        assert np.allclose(np.hypot(p[:, 0], p[:, 2]), [0.1, 0.2])  # radius kept
        assert np.all(p[:, 2] >= -1e-12)  # never below the table
    # Path length: a quarter circle of the outer node (the line would be its chord).
    assert traj.path_length_m()[1] == pytest.approx(0.2 * math.pi / 2, rel=0.01)
    line, _ = _trajectory("line")
    assert line.path_length_m()[1] == pytest.approx(0.2 * math.sqrt(2), rel=1e-6)
    with pytest.raises(ValueError, match="place_path"):
        _trajectory("spline")


def test_lift_is_a_quarter_circle_about_the_crease_and_place_ends_on_the_targets() -> None:
    traj, start = _trajectory()
    assert np.allclose(traj.lift(0.0), start)
    top = traj.lift(1.0)
    assert np.allclose(top[:, 0], 0.0, atol=1e-12) and np.allclose(top[:, 2], [0.1, 0.2])
    for tau in np.linspace(0, 1, 7):  # on the circle all the way
        assert np.allclose(np.hypot(traj.lift(tau)[:, 0], traj.lift(tau)[:, 2]), [0.1, 0.2])
    assert np.allclose(traj.place(0.0), top) and np.allclose(traj.place(1.0), traj.targets)


@pytest.mark.parametrize("place_path", ["line", "arc"])
def test_held_nodes_stay_during_the_lift_and_go_straight_to_their_targets(place_path: str
                                                                         ) -> None:
    """A node an earlier part of the fold placed (on the far side, 1 cm off its target) holds
    still while the others lift, and takes the straight line to its target in the place;
    the path lengths, which set the stage durations, are those of the moving nodes."""
    crease = Crease(point=np.array([0.0, 0.0, 0.0]), direction=np.array([0.0, 1.0, 0.0]))
    start = np.array([[0.2, 0.0, 0.0], [-0.19, 0.3, 0.0]])
    targets = np.array([[-0.2, 0.0, 0.0], [-0.2, 0.3, 0.0]])
    held = np.array([False, True])
    traj = FoldTrajectory(crease, start, targets, place_path=place_path, held=held)
    free = FoldTrajectory(crease, start[:1], targets[:1], place_path=place_path)
    for tau in np.linspace(0, 1, 5):
        assert np.allclose(traj.lift(tau)[1], start[1])
        assert np.allclose(traj.lift(tau)[0], free.lift(tau)[0])
        assert np.allclose(traj.place(tau)[1], start[1] + tau * (targets[1] - start[1]))
        assert np.allclose(traj.place(tau)[0], free.place(tau)[0])
    assert np.allclose(traj.path_length_m(), free.path_length_m())
    with pytest.raises(ValueError, match="held"):
        FoldTrajectory(crease, start, targets, held=np.array([True, True]))


@pytest.mark.parametrize("place_path", ["line", "arc"])
def test_refinement_without_slip_equals_the_initial_trajectory(place_path: str) -> None:
    traj, _ = _trajectory(place_path)
    ref, _ = _trajectory(place_path)
    ref.refine_lift(0.4, traj.lift(0.4))
    for tau in np.linspace(0.4, 1.0, 7):
        assert np.allclose(ref.lift(tau), traj.lift(tau))
    ref.refine_place(0.3, traj.place(0.3))
    for tau in np.linspace(0.3, 1.0, 7):
        assert np.allclose(ref.place(tau), traj.place(tau))


@pytest.mark.parametrize("place_path", ["line", "arc"])
def test_refinement_after_a_slip_is_continuous_and_reaches_the_goal(place_path: str) -> None:
    traj, _ = _trajectory(place_path)
    slipped = traj.lift(0.5) + [0.0, 0.0, -0.02]
    traj.refine_lift(0.5, slipped)
    assert np.allclose(traj.lift(0.5), slipped)  # continuous at tau_0
    assert np.allclose(traj.lift(1.0)[:, 0], 0.0, atol=1e-9)  # still ends at the top
    slipped = traj.place(0.6) + [0.01, 0.0, 0.0]
    traj.refine_place(0.6, slipped)
    assert np.allclose(traj.place(0.6), slipped) and np.allclose(traj.place(1.0), traj.targets)


@pytest.mark.parametrize("place_path", ["line", "arc"])
def test_refinement_limits_of_tau(place_path: str) -> None:
    traj, start = _trajectory(place_path)
    slipped = start + [0.0, 0.0, 0.01]
    traj.refine_lift(0.0, slipped)  # tau_0 = 0: the whole arc again, from the slipped start
    assert np.allclose(traj.lift(0.0), slipped)
    assert np.allclose(traj.lift(1.0)[:, 0], 0.0, atol=1e-9)
    traj.refine_lift(1.0, slipped)  # tau_0 = 1: no time left: hold where observed
    assert np.allclose(traj.lift(1.0), slipped)
    traj.refine_place(1.0, slipped)
    assert np.allclose(traj.place(1.0), slipped)


# --- law and watchdog ----------------------------------------------------------------------

def test_law_inverts_a_known_jacobian_and_falls_back_when_it_cannot() -> None:
    jac = np.vstack([np.eye(3), 0.5 * np.eye(3)])
    v = np.array([0.01, -0.02, 0.005])
    ds = (jac @ v) * DT
    out = jacobian_velocity(jac, ds, np.zeros(3), DT, LawConfig(feature_weight=1.0))
    assert out.mode == "jacobian" and np.allclose(out.v_grasp, v)
    singular = np.zeros((6, 3))
    out = jacobian_velocity(singular, ds, np.array([0.003, 0, 0]), DT, LawConfig())
    assert out.mode == "fallback" and np.allclose(out.v_grasp, [0.09, 0, 0])
    out = jacobian_velocity(None, ds, np.full(3, np.nan), DT, LawConfig())
    assert out.mode == "hold" and np.all(out.v_grasp == 0)


def _sleeve_graph(stamp_ns: int) -> TopoGraph:
    pts = {0: (-0.1, -0.1), 1: (0.1, -0.1), 2: (0.1, 0.0), 3: (0.1, 0.1), 4: (-0.1, 0.1),
           5: (0.15, 0.0), 6: (0.2, 0.0)}
    return _graph(pts, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6])],
                  types={2: "sleeve", 5: "sleeve", 6: "sleeve"}, stamp_ns=stamp_ns)


def test_each_sleeve_is_folded_once_and_a_long_sleeves_first_half_does_not_count() -> None:
    """The next plan from a graph that still shows the sleeve out after its fold: the body by
    default (a re-extraction can misread a folded sleeve), the sleeve again when two attempts
    are allowed; a long sleeve's first half is followed by its second however many."""
    q = np.array(panda.HOME_Q_RAD)
    long_pts = {0: (-0.1, -0.1), 1: (0.1, -0.1), 2: (0.1, 0.0), 3: (0.1, 0.1), 4: (-0.1, 0.1),
                5: (0.2, 0.0), 6: (0.3, 0.0), 7: (0.4, 0.0)}
    long_sleeve = _graph(long_pts, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6, 7])],
                         types={2: "sleeve", 5: "sleeve", 6: "sleeve", 7: "sleeve"},
                         stamp_ns=int(1e9))
    for attempts, graph, first_note, second_kind in (
            (1, _sleeve_graph(int(1e9)), "", "body"),
            (2, _sleeve_graph(int(1e9)), "", "sleeve"),
            (1, long_sleeve, LONG_SLEEVE_FIRST_HALF, "sleeve")):
        ctrl = FoldController(ControllerConfig(settle_s=0.0, max_sleeve_attempts=attempts,
                                               planner=PlannerConfig(done_diameter_m=0.0)))
        inp = ControllerInput(1.0, q, np.zeros(7), False, graph)
        assert ctrl._extract(inp, q) is None and ctrl.plan.kind.startswith("sleeve")
        assert ctrl.plan.note == first_note
        ctrl.folds_done = 1  # the fold ended; the next graph still shows the sleeve out
        assert ctrl._extract(inp, q) is None
        assert ctrl.plan.kind.startswith(second_kind), (attempts, ctrl.plan)


def test_a_sleeve_that_lay_on_the_body_at_first_is_not_folded_later() -> None:
    """First graph: one sleeve out; after its fold the next graph shows the other sleeve out
    (full perception misreads folded jackets so: seeds 4 and 8). The next plan is the body;
    with ``sleeves_from_first_graph`` off, that sleeve."""
    q = np.array(panda.HOME_Q_RAD)
    first = _sleeve_graph(int(1e9))
    mirrored = {i: (-x, y) for i, (x, y) in ((n.id, n.p[:2]) for n in first.nodes)}
    other = _graph(mirrored, [("body", [0, 1, 2, 3, 4]), ("sleeve", [2, 5, 6])],
                   types={2: "sleeve", 5: "sleeve", 6: "sleeve"}, stamp_ns=int(2e9))
    for from_first, second_kind in ((True, "body"), (False, "sleeve")):
        ctrl = FoldController(ControllerConfig(settle_s=0.0,
                                               sleeves_from_first_graph=from_first,
                                               planner=PlannerConfig(done_diameter_m=0.0)))
        assert ctrl._extract(ControllerInput(1.0, q, np.zeros(7), False, first), q) is None
        first_kind = ctrl.plan.kind
        assert first_kind.startswith("sleeve")
        assert ctrl.sleeves_out == ({first_kind} if from_first else None)  # kept only when used
        ctrl.folds_done = 1
        assert ctrl._extract(ControllerInput(2.0, q, np.zeros(7), False, other), q) is None
        assert ctrl.plan.kind.startswith(second_kind) and ctrl.plan.kind != first_kind


def test_watchdog_brakes_within_one_tick_of_stale_input() -> None:
    ctrl = FoldController(ControllerConfig(settle_s=0.0))
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0
    moving_seen = False
    for _ in range(400):  # plan, then approach the cuff with fresh graphs
        out = ctrl.tick(ControllerInput(t, q, qd, False, _sleeve_graph(int(t * 1e9))))
        q, qd, t = q + out.qd * DT, out.qd, t + DT
        if ctrl.stage == "approach" and np.abs(qd).max() > 0.05:
            moving_seen = True
            break
    assert moving_seen
    stale = _sleeve_graph(int((t - 0.5) * 1e9))  # half a second old
    out = ctrl.tick(ControllerInput(t, q, qd, False, stale))
    assert out.status.control_mode == "hold" and "watchdog" in out.status.message
    assert np.all(np.abs(out.qd) <= np.maximum(np.abs(qd) - panda.QDD_MAX_RAD_S2 * DT * 0.9,
                                                0.0) + 1e-9)
    q, qd, t = q + out.qd * DT, out.qd, t + DT
    for _ in range(10):
        out = ctrl.tick(ControllerInput(t, q, qd, False, None))
        q, qd, t = q + out.qd * DT, out.qd, t + DT
    assert np.abs(qd).max() == 0.0  # stopped while the input stays stale
    out = ctrl.tick(ControllerInput(t, q, qd, False, _sleeve_graph(int(t * 1e9))))
    assert out.status.control_mode != "hold"  # fresh data: moving again
    # and the status says so: the watchdog's message goes with it
    assert "watchdog" not in out.status.message and out.status.message.startswith("fold 1")


def test_braking_to_rest_takes_the_ticks_the_acceleration_limits_need() -> None:
    """What the controller node sends on Ctrl-C: from 1 rad/s on every joint, several ticks
    of deceleration within the limits, then zeros."""
    ik = DiffIK()
    q, qd = np.array(panda.HOME_Q_RAD), np.full(7, 1.0)
    commands = ik.brake_to_rest(q, qd, DT, 60)
    assert len(commands) > 3 and np.abs(commands[-1]).max() == 0.0
    steps = np.abs(np.diff(np.array([qd, *commands]), axis=0))
    assert np.all(steps <= panda.QDD_MAX_RAD_S2 * DT + 1e-9)
    assert np.all(np.abs(np.array(commands)) <= np.abs(qd) + 1e-12)  # slowing only
    assert len(ik.brake_to_rest(q, qd, DT, 2)) == 3  # bounded, then zeros
    assert len(ik.brake_to_rest(q, np.zeros(7), DT, 60)) == 1  # at rest: zeros only


def test_stale_joint_states_hold_the_arm_in_every_stage() -> None:
    """The arm's driver went quiet: a q older than max_input_age_s brakes, even at home
    (extract) where the graph's watchdog does not look; a fresh one moves on."""
    ctrl = FoldController(ControllerConfig(settle_s=0.0))
    q = np.array(panda.HOME_Q_RAD) + 0.2  # away from home: extract drives it back
    qd = np.zeros(7)
    out = ctrl.tick(ControllerInput(0.0, q, qd, False, _sleeve_graph(0)))
    assert ctrl.stage == "extract" and np.abs(out.qd).max() > 0
    qd = out.qd
    out = ctrl.tick(ControllerInput(DT, q, qd, False, _sleeve_graph(int(DT * 1e9)),
                                    q_age_s=0.5))
    assert out.status.control_mode == "hold"
    assert out.status.message.startswith("watchdog: joint states 0.50 s old")
    assert np.all(np.abs(out.qd) <= np.abs(qd) + 1e-12)  # braking, within the limits
    out = ctrl.tick(ControllerInput(2 * DT, q, out.qd, False, _sleeve_graph(int(2 * DT * 1e9))))
    assert out.status.control_mode != "hold" and "watchdog" not in out.status.message


def test_the_operator_pauses_resumes_and_stops_a_fold() -> None:
    """Paused, the arm brakes to a standstill with fresh graphs coming and the stage clock
    stops; resumed, the fold goes on where it was; stopped, the run is done and no success."""
    ctrl = FoldController(ControllerConfig(settle_s=0.0))
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0

    def step(n: int):
        nonlocal q, qd, t
        out = None
        for _ in range(n):
            out = ctrl.tick(ControllerInput(t, q, qd, False, _sleeve_graph(int(t * 1e9))))
            q, qd, t = q + out.qd * DT, out.qd, t + DT
        return out

    for _ in range(400):
        step(1)
        if ctrl.stage == "approach" and np.abs(qd).max() > 0.05:
            break
    assert ctrl.stage == "approach"
    assert ctrl.resume().startswith("not paused")
    assert ctrl.pause("a person at the table") == "paused at stage approach, fold 1 " \
        f"{ctrl.plan.kind}"
    ticks, standing = ctrl._ticks_in_stage, ctrl.message
    out = step(1)
    assert out.status.control_mode == "hold" and out.status.stage == "approach"
    assert out.status.message == "paused by the operator: a person at the table"
    assert np.all(np.abs(out.qd) <= np.abs(qd) + 1e-9)  # braking within the limits
    out = step(30)
    assert np.abs(qd).max() == 0.0 and ctrl._ticks_in_stage == ticks  # still; clock stopped
    assert ctrl.resume() == f"resumed at stage approach, fold 1 {ctrl.plan.kind}"
    out = step(1)
    assert out.status.control_mode != "hold" and out.status.message == standing
    step(5)
    assert np.abs(qd).max() > 0.0 and ctrl._ticks_in_stage > ticks  # moving on
    assert ctrl.stop("done for today").startswith("stopped at stage approach")
    out = step(30)
    assert np.abs(qd).max() == 0.0 and out.status.stage == "done"
    assert out.status.done and out.status.success is False
    assert out.status.message.startswith("stopped by the operator at stage approach")
    assert out.status.message.endswith("done for today")
    assert ctrl.resume().startswith("stopped") and ctrl.pause().startswith("stopped already")
    assert ctrl.stop().startswith("stopped already")


def test_stale_jacobian_holds_and_a_wrong_one_falls_back() -> None:
    ctrl = FoldController()
    ctrl.plan = sleeve_plans(_sleeve_graph(0), PlannerConfig(), BASE_XY)[0]
    jac = DeformationJacobian(stamp_ns=0, frame_id="table", seq=0, graph_seq=0,
                              grasp_node=6, feature_nodes=(5, 6),
                              jacobian=tuple((1.0, 0.0, 0.0) for _ in range(6)),
                              condition_number=1.0)
    inp = ControllerInput(1.0, np.zeros(7), np.zeros(7), True, None, jac)
    assert ctrl._usable_jacobian(inp) is False  # 1 s old
    other = DeformationJacobian(**{**jac.__dict__, "stamp_ns": int(1e9), "grasp_node": 5})
    assert ctrl._usable_jacobian(ControllerInput(1.0, np.zeros(7), np.zeros(7), True, None,
                                                 other)) is None


def test_the_second_part_of_a_split_fold_follows_the_first_without_replanning() -> None:
    """A kinematic world (the grasped corner moves with the gripper, the rest lies still):
    part 1 carries its corner to its target, part 2 (the plan's ``then``, not a new plan from
    the changed graph) carries the other corner about the same crease, and each part counts
    as a pick-and-place; with one left, the fold is not split."""
    pts = {0: (0.15, -0.12), 1: (0.15, 0.22), 2: (-0.15, 0.22), 3: (-0.15, -0.12)}
    world = {i: np.array(p + (0.002,)) for i, p in pts.items()}
    one_left = plan_next(_graph(pts, [("body", [0, 1, 2, 3])]),
                         PlannerConfig(max_folds=2, split_hem_fold=True), BASE_XY, 1)
    assert one_left is not None and one_left.then is None and one_left.grasp_between
    ctrl = FoldController(ControllerConfig(settle_s=0.0, planner=PlannerConfig(
        max_folds=2, split_hem_fold=True)))
    q, qd, t, closed = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0, False
    held: int | None = None
    parts: list = []
    for _ in range(6000):
        graph = _graph({i: tuple(p[:2]) for i, p in world.items()}, [("body", [0, 1, 2, 3])],
                       stamp_ns=int(t * 1e9))
        graph = TopoGraph(**{**graph.__dict__, "nodes": tuple(
            GraphNode(**{**n.__dict__, "p": tuple(world[n.id])}) for n in graph.nodes)})
        out = ctrl.tick(ControllerInput(t, q, qd, closed, graph))
        if out.plan is not None and (not parts or parts[-1] is not out.plan):
            parts.append(out.plan)
        grasp = ctrl.ik.model.grasp_position(q)
        if out.close_gripper and not closed:
            held = min(world, key=lambda i: np.linalg.norm(world[i] - grasp))
        closed = out.close_gripper
        if closed and held is not None:
            world[held] = grasp + [0.0, 0.0, ctrl.cfg.grasp_depth_m]
        q, qd, t = q + out.qd * DT, out.qd, t + DT
        if ctrl.done:
            break
    assert ctrl.done and ctrl.folds_done == 2 and len(parts) == 2
    first, second = parts
    assert first.then is second and second.held_nodes == first.feature_nodes
    for plan in parts:  # each corner was carried to its target
        for node, target in zip(plan.feature_nodes, plan.targets, strict=True):
            assert np.linalg.norm(world[node][:2] - target[:2]) < 0.01, (node, world[node])


def test_open_loop_plans_from_the_first_graph_and_believes_the_plan() -> None:
    """Open loop: every tick sees the first graph it planned from (restamped), whatever the
    camera says, and never a Jacobian; a placed fold updates the belief as planned."""
    ctrl = FoldController(ControllerConfig(settle_s=0.0, open_loop=True))
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0
    first = _sleeve_graph(0)
    for _ in range(200):
        moved = _sleeve_graph(int(t * 1e9))  # a camera that saw the sleeve jump 10 cm
        moved = moved if t == 0.0 else type(moved)(**{**moved.__dict__, "nodes": tuple(
            type(n)(**{**n.__dict__, "p": (n.p[0] + 0.1, n.p[1], n.p[2])})
            for n in moved.nodes)})
        jac = DeformationJacobian(stamp_ns=int(t * 1e9), frame_id="table", seq=0, graph_seq=0,
                                  grasp_node=6, feature_nodes=(5, 6),
                                  jacobian=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)) * 2,
                                  condition_number=1.0)
        out = ctrl.tick(ControllerInput(t, q, qd, False, moved, jac))
        q, qd, t = q + out.qd * DT, out.qd, t + DT
        if ctrl.stage == "approach":
            break
    assert ctrl.plan is not None and ctrl.plan.grasp_node == 6
    assert ctrl.belief is not None and ctrl.belief.nodes == first.nodes
    assert out.status.control_mode != "jacobian"
    ctrl._believe_placed()  # the release, as _finish_place calls it
    pos = {n.id: np.array(n.p) for n in ctrl.belief.nodes}
    for i, target in zip(ctrl.plan.feature_nodes, ctrl.plan.targets, strict=True):
        assert np.allclose(pos[i], target)
    assert np.allclose(pos[0], [-0.1, -0.1, 0.0])  # the body's far side did not move
    assert pos[6][0] < 0.1  # the cuff went over onto the body


def test_a_stalled_fold_is_released_after_the_stall_timeout() -> None:
    """An arm that stops following (frozen joints) during the lift: the fold is released
    ``stall_timeout_s`` after its planned duration, not held for ever (open loop, so that no
    slip refinement restarts the path where the frozen arm is)."""
    cfg = ControllerConfig(settle_s=0.0, stall_timeout_s=2.0, open_loop=True)
    ctrl = FoldController(cfg)
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0
    for _ in range(3000):  # fold with perfect kinematics until the lift has begun
        closed = ctrl._closed
        out = ctrl.tick(ControllerInput(t, q, qd, closed, _sleeve_graph(int(t * 1e9))))
        q, qd, t = q + out.qd * DT, out.qd, t + DT
        if ctrl.stage == "lift" and ctrl.tau > 0.05:
            break
    assert ctrl.stage == "lift"
    lift_len, place_len = ctrl.traj.path_length_m()
    limit_s = sum(max(1.0, n / cfg.fold_speed_m_s) + cfg.stall_timeout_s
                  for n in (lift_len, place_len))
    ticks = 0
    while ctrl.stage in ("lift", "place") and ticks < (limit_s + 2) * 30:  # the arm stops
        ctrl.tick(ControllerInput(t, q, np.zeros(7), True, _sleeve_graph(int(t * 1e9))))
        t += DT
        ticks += 1
    assert ctrl.stage == "leave" and "stalled" in ctrl.message
    assert ticks <= limit_s * 30 + 5


def _on_path(ctrl: FoldController, stamp_ns: int, bump: np.ndarray | None = None,
             visible: bool = True) -> TopoGraph:
    """The sleeve graph with the fold's feature nodes where the path wants them now, node 5
    moved by ``bump`` and seen or not."""
    from dataclasses import replace

    want = ctrl.traj.lift(ctrl.tau) if ctrl.stage == "lift" else ctrl.traj.place(ctrl.tau)
    on_path = {i: want[k] for k, i in enumerate(ctrl._rows)}
    nodes = []
    for n in _sleeve_graph(stamp_ns).nodes:
        p, seen = np.asarray(on_path.get(n.id, n.p), float), n.visible
        if n.id == 5 and bump is not None:
            p, seen = p + bump, visible
        nodes.append(replace(n, p=tuple(float(x) for x in p), visible=seen))
    return replace(_sleeve_graph(stamp_ns), nodes=tuple(nodes))


def test_a_slip_is_a_seen_node_off_its_path_for_several_ticks_not_one_noisy_reading() -> None:
    """Slip refinement (the paper's s_f(τ) restarted at τ_0) is for fabric that slipped, not
    for perception noise: a node read 4 cm off its path on every other tick, or off it on
    every tick while the camera does not see it (its position is the corrective model's
    memory), restarts nothing; seen off it ``slip_confirm_ticks`` ticks in a row, it does."""
    cfg = ControllerConfig(settle_s=0.0)
    ctrl = FoldController(cfg)
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0

    def tick(graph: TopoGraph) -> None:
        nonlocal q, qd, t
        out = ctrl.tick(ControllerInput(t, q, qd, ctrl._closed, graph))
        q, qd, t = q + out.qd * DT, out.qd, t + DT

    for _ in range(3000):
        tick(_sleeve_graph(int(t * 1e9)) if ctrl.stage != "lift" else
             _on_path(ctrl, int(t * 1e9)))
        if ctrl.stage == "lift" and ctrl.tau > 0.05:
            break
    assert ctrl.stage == "lift" and 5 in ctrl.plan.feature_nodes
    bump = np.array([0.0, 0.0, 0.04])
    slips = ctrl.slips
    for k in range(10):  # noise: off on every other tick
        tick(_on_path(ctrl, int(t * 1e9), bump if k % 2 else None))
    assert ctrl.slips == slips
    for _ in range(8):  # off on every tick, unseen
        tick(_on_path(ctrl, int(t * 1e9), bump, visible=False))
    assert ctrl.slips == slips
    for _ in range(cfg.slip_confirm_ticks + 2):  # off and seen: a slip
        tick(_on_path(ctrl, int(t * 1e9), bump))
    assert ctrl.stage == "lift" and ctrl.slips == slips + 1


def _golden_graph(name: str) -> TopoGraph:
    return decode((Path(__file__).parent / "golden" / f"{name}.TopoGraph.json").read_text(),
                  TopoGraph)


def _fold_as_planned(g: TopoGraph, plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The graph's node positions [N, 3] (id order), which of them the plan folds (the grasp's
    side of the crease) and the grasp point [3]."""
    pos = {n.id: np.asarray(n.p) for n in g.nodes}
    at = np.mean([pos[i] for i in (plan.grasp_between or (plan.grasp_node,))], axis=0)
    pts = np.array([pos[i] for i in sorted(pos)])
    folded = np.sign(plan.crease.signed_distance(pts)) == \
        np.sign(plan.crease.signed_distance(at)[0])
    return pts, folded, at


def test_among_close_diameters_the_body_fold_halves_the_outline() -> None:
    """Seed 3 after its right sleeve's fold (the sim's truth graph the body fold was planned
    from, tests/golden): the left sleeve, left out, sets the diameter, so hem-parallel lines at
    any height come within contour_tie_m of the best. The planner must take the one that halves
    the folded outline, not the 4 cm strip at the hem nearest the robot (chosen before: hull
    area 0.090 -> 0.067 m^2, and two body folds took the area ratio only from 0.72 to 0.63)."""
    from scipy.spatial import ConvexHull

    g = _golden_graph("seed3_after_sleeve_fold")
    plan = body_plan(g, PlannerConfig(), BASE_XY)
    pts, folded, _ = _fold_as_planned(g, plan)
    after = pts.copy()
    after[folded] = plan.crease.mirror(pts[folded])
    ratio = ConvexHull(after[:, :2]).volume / ConvexHull(pts[:, :2]).volume
    assert ratio < 0.6, f"the body fold leaves {ratio:.2f} of the outline"
    assert plan.grasp_between is not None  # the hem's two corners, lifted together


def test_a_body_grasp_lies_far_enough_from_its_crease_to_carry_the_flap() -> None:
    """Seed 9 after its first body fold (the sim's truth graph, tests/golden): the best line by
    diameter folds the sleeve lying beyond the body, but the body nodes on that side lie 1-4 cm
    from it, and the grasp must be on the body; grasped there, the fold moved one node 3 cm and
    left the area as it was. The planner must take a fold whose grasp lies at least
    min_grasp_lever_frac of the flap's extent from its crease."""
    g = _golden_graph("seed9_after_body_fold")
    cfg = PlannerConfig()
    plan = body_plan(g, cfg, BASE_XY)
    pts, folded, at = _fold_as_planned(g, plan)
    lever = abs(plan.crease.signed_distance(at)[0])
    assert lever >= cfg.min_grasp_lever_frac * np.abs(
        plan.crease.signed_distance(pts[folded])).max()
    assert lever > 0.08  # it was 0.024


def test_a_body_fold_grasps_a_node_the_camera_sees() -> None:
    """Seed 19 before its fourth fold (ground-truth mode; the graph the controller planned
    from, tests/golden): the flap of the best crease shows no node, its hem corners lie under
    the stack, where the corrective model still put them where they had been before the third
    fold moved them 22 cm; grasped there, the gripper closed on bare table. The grasp must be
    on visible nodes, the fold taken about another crease."""
    g = _golden_graph("seed19_before_fourth_fold")
    seen = {n.id for n in g.nodes if n.visible}
    assert not {2, 3} & seen  # the pair grasped before
    plan = body_plan(g, PlannerConfig(), BASE_XY)
    assert set(plan.grasp_between or (plan.grasp_node,)) <= seen
    assert plan.reachable


def test_a_node_unseen_as_the_fold_lets_go_is_unmeasured_not_placed() -> None:
    """The placement measured at release counts only what the graph sees then: a feature node
    hidden (here node 5, the sleeve's middle, under the folded fabric) is NaN, not the distance
    of its path's end from its target (which read 0.2 cm where the sim's truth put a sleeve's
    worst node 7 cm off); the cuff, held by the gripper, is measured."""
    ctrl = FoldController(ControllerConfig(settle_s=0.0))
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0
    for _ in range(6000):
        if ctrl.stage in ("lift", "place"):
            hide = ctrl.stage == "place"
            graph = _on_path(ctrl, int(t * 1e9), np.zeros(3) if hide else None, visible=False)
        else:
            graph = _sleeve_graph(int(t * 1e9))
        out = ctrl.tick(ControllerInput(t, q, qd, ctrl._closed, graph))
        q, qd, t = q + out.qd * DT, out.qd, t + DT
        if ctrl.stage == "leave":
            break
    assert ctrl.stage == "leave" and ctrl.plan.feature_nodes == (5, 6)
    errors = ctrl.place_errors_m[-1]
    assert np.isnan(errors[0]) and np.isfinite(errors[1]) and errors[1] < 0.02


def test_the_preview_is_the_rest_of_the_stage_path_and_follows_a_refinement() -> None:
    """ControllerOutput.preview (the markers' path): the stage's path from the clock on, for
    every feature node, ending at the stage's end; after a slip it is the refined path."""
    from topofold_control.controller import PREVIEW_TAUS

    cfg = ControllerConfig(settle_s=0.0)
    ctrl = FoldController(cfg)
    q, qd, t = np.array(panda.HOME_Q_RAD), np.zeros(7), 0.0
    out = None

    def tick(graph: TopoGraph):
        nonlocal q, qd, t
        o = ctrl.tick(ControllerInput(t, q, qd, ctrl._closed, graph))
        q, qd, t = q + o.qd * DT, o.qd, t + DT
        return o

    for _ in range(3000):
        out = tick(_sleeve_graph(int(t * 1e9)) if ctrl.stage != "lift" else
                   _on_path(ctrl, int(t * 1e9)))
        if ctrl.stage == "lift" and ctrl.tau > 0.3:
            break
    assert ctrl.stage == "lift"
    k = len(ctrl.plan.feature_nodes)
    ahead = [tau for tau in PREVIEW_TAUS if tau >= ctrl.tau]
    expected = np.concatenate([ctrl.traj.lift(tau)[:k] for tau in ahead])
    assert np.allclose(out.preview, expected)
    assert np.allclose(out.preview[-k:], ctrl.traj.lift(1.0)[:k])
    slips = ctrl.slips
    for _ in range(cfg.slip_confirm_ticks + 1):  # seen 4 cm off: refined
        out = tick(_on_path(ctrl, int(t * 1e9), np.array([0.0, 0.0, 0.04])))
    assert ctrl.slips == slips + 1 and ctrl.stage == "lift"
    out = tick(_on_path(ctrl, int(t * 1e9)))
    ahead = [tau for tau in PREVIEW_TAUS if tau >= ctrl.tau] or [1.0]
    assert np.allclose(out.preview[-k:], ctrl.traj.lift(1.0)[:k])
    assert np.allclose(out.preview[:k], ctrl.traj.lift(ahead[0])[:k])


def test_a_plan_in_the_background_holds_the_ticks_at_home_and_plans_the_same(monkeypatch
                                                                             ) -> None:
    """plan_in_background (a free-running servo): the tick that starts the plan returns at
    once, holding the arm at home, and so does every tick while the plan runs; the plan is the
    one the tick itself would have made."""
    import dataclasses
    import threading

    import topofold_control.controller as controller_module

    g = _golden_graph("seed19_before_fourth_fold")
    g = dataclasses.replace(g, stamp_ns=int(2e9))
    q = np.array(panda.HOME_Q_RAD)
    cfg = ControllerConfig(settle_s=0.0)
    inline = FoldController(cfg)
    assert inline._extract(ControllerInput(2.0, q, np.zeros(7), False, g), q) is None
    release = threading.Event()
    real = controller_module.plan_next

    def slow_plan_next(*args, **kwargs):
        assert release.wait(30), "the test never let the plan finish"
        return real(*args, **kwargs)

    monkeypatch.setattr(controller_module, "plan_next", slow_plan_next)
    ctrl = FoldController(dataclasses.replace(cfg, plan_in_background=True))
    for k in range(3):  # the plan is running: each tick holds at home, at rest
        out = ctrl.tick(ControllerInput(2.0 + k / 30, q, np.zeros(7), False, g))
        assert ctrl.stage == "extract" and ctrl.plan is None
        assert ctrl.message.startswith("planning the next fold from graph seq")
        assert np.all(out.qd == 0)
    release.set()
    ctrl._planning[1].join(30)
    ctrl.tick(ControllerInput(2.2, q, np.zeros(7), False, g))
    assert ctrl.stage == "approach" and ctrl.plan is not None
    assert (ctrl.plan.kind, ctrl.plan.grasp_node, ctrl.plan.feature_nodes) == \
        (inline.plan.kind, inline.plan.grasp_node, inline.plan.feature_nodes)
    assert np.array_equal(ctrl.plan.targets, inline.plan.targets)
    assert len(ctrl.plan_s) == 1 and len(inline.plan_s) == 1
