"""The fold planner (pure): which node to grasp, about which crease, which feature nodes go
where, from a topological graph alone (DESIGN.md section 1, step 5).

- **Sleeves first.** A sleeve region's nodes run root (shared with the body) to cuff. Its fold
  line passes through the root, along the body contour there (the root's two body neighbours:
  armpit and shoulder), turned about the root where that lays the sleeve more on the body (a
  sleeve flung down along the body's side). Grasp the cuff; the feature nodes are the sleeve's
  other nodes; their targets are their mirror images about the line. A sleeve whose cuff would
  land beyond the body (too long for one fold) is folded twice: first at a new crease halfway
  along the sleeve, then at the root, when the fold budget allows it (every sleeve's folds and
  one body fold within ``max_folds``; the sleeves whose cuffs land farthest past the body are
  split first); otherwise once, at the root. A sleeve whose cuff already lies on the body's
  side of its line, or shorter than ``min_sleeve_length_m`` (a folded sleeve's edge), is done.
- **Then the body**: the crease, among lines through the body (a grid of directions plus those
  of the body's contour edges), that minimises the garment's
  maximum diameter after folding (nodes on the folded side mirrored); among lines close to
  that diameter (contour-parallel ones first), the one leaving the smallest folded outline,
  near-ties to the side nearer the robot, and whose grasp lies far enough from the line to
  carry the flap (``min_grasp_lever_frac``); grasp the visible node farthest from it on that
  side (the middle of the edge between two adjacent ones that are equally far, such as a hem's
  corners; an occluded node lies under other fabric, and a flap that shows none is left to the
  next line); feature nodes are that side's vertex nodes, targets their mirrors.
- **Done** when the maximum diameter is below ``done_diameter_m``; a trial succeeds when the area
  ratio is at most ``success_area_ratio`` after at most ``max_folds`` folds.

Targets outside the arm's reach are reported (``FoldPlan.reachable``), not silently clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

# At import, not in the first plan: importing scipy.spatial takes ~0.3 s, which stalled the
# controller node's 30 Hz servo for 0.17-0.22 s at its first plan (bench control --ros).
from scipy.spatial import ConvexHull, QhullError

from msgs_json import TopoGraph
from msgs_json.types import FoldKind

LONG_SLEEVE_FIRST_HALF = "long sleeve: first half"  # FoldPlan.note of a long sleeve's first fold


@dataclass(frozen=True)
class PlannerConfig:
    # The graph's nodes sit at the outline's corners and under-read a folded stack's extent
    # (its bulged edges, a sleeve tucked past them): at 0.30, seeds 7, 8, 9 and 19 stopped as
    # small enough with folds left, at silhouette diameters of 0.34-0.38 m and areas of
    # 0.40-0.46. At 0.26 they fold on: `bench fold --seeds 0..19 --mode truth` 15 -> 17 of 20.
    done_diameter_m: float = 0.26
    success_area_ratio: float = 0.40
    max_folds: int = 4
    place_height_m: float = 0.012  # targets: the folded fabric lies this high
    crease_angles: int = 24  # body crease directions tried over 180 degrees
    crease_offsets: int = 21  # positions tried across the body per direction
    crease_tie_m: float = 0.008  # creases this close to the best diameter count as ties
    contour_creases: bool = True  # also try creases parallel to the body's contour edges
    contour_edge_min_m: float = 0.08
    # A contour-parallel crease this close to the best diameter is preferred (see body_plan).
    contour_tie_m: float = 0.03
    # Among those close lines, the one leaving the smallest folded outline (convex hull area of
    # the folded nodes) wins, and lines within this fraction of it count as ties, which go to
    # the side nearer the robot. (Nearness first picked a 4 cm strip at the hem over the half
    # fold whenever a sleeve left out set the diameter: seed 3, two body folds, area 0.72 ->
    # 0.63.)
    area_tie_frac: float = 0.05
    # A body grasp must lie at least this fraction of the flap's extent (its node farthest
    # from the crease) from the crease, or the fold cannot carry the flap over: seed 9's second
    # body fold grasped 2-4 cm from its crease for a flap of sleeve nodes reaching 12 cm, moved
    # one node 3 cm and left the area as it was (second body folds: area x0.94 on average).
    min_grasp_lever_frac: float = 0.6
    grasp_tie_m: float = 0.04  # two farthest nodes this close: grasp between them
    # Two tied corners at least this far apart (a hem) are folded one after the other, each
    # grasped itself, about the same crease (see body_plan); False (default): one grasp
    # between them. Over seeds 0..9 the split put more body nodes within 5 cm but no fold
    # within 2 cm either way, and it lowered trial success from 4 of 10 to 0 of 10 (README).
    split_hem_fold: bool = False
    split_min_span_m: float = 0.15
    long_sleeve_margin_m: float = 0.02  # a cuff landing this far past the body: two folds
    # A sleeve run shorter than this (root to cuff along its nodes) is not folded: jackets'
    # sleeves are 0.22-0.34 m, half that after a long sleeve's first fold.
    min_sleeve_length_m: float = 0.08
    # A sleeve's fold line may turn about its root from the seam line by up to this much to lay
    # the sleeve on the body (see _sleeve_crease); 0: always the seam line.
    sleeve_crease_max_deg: float = 45.0
    sleeve_crease_step_deg: float = 5.0
    sleeve_crease_tie_m: float = 0.01
    reach_m: float = 0.80  # grasp-point reach from the base axis (horizontal)
    # The inner reach: with the gripper pointing down the grasp point stays this far from the
    # base at table height (the controller's IK from its posture, 10 cm x 2.5 cm grid: nothing
    # within 0.26 m of the base reached, everything from 0.27 m; from home: 0.39 m; pinned by
    # tests/test_control_cores.py::test_the_planners_inner_reach_is_the_iks).
    min_reach_m: float = 0.28
    # A body grasp this close to one the arm failed to reach, or closed on nothing at, is not
    # planned again (seed 1: the same hem corner by the robot's base, twice unreached, two
    # folds spent; seed 5: a node perceived off the fabric, four empty closes).
    avoid_radius_m: float = 0.06


@dataclass(frozen=True)
class Crease:
    """A fold line on the table: ``point`` [3] and unit horizontal ``direction`` [3]."""

    point: np.ndarray
    direction: np.ndarray

    def normal(self) -> np.ndarray:
        d = self.direction
        return np.array([-d[1], d[0], 0.0])

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(p) - self.point)[:, :2] @ self.normal()[:2]

    def towards(self, p: np.ndarray) -> np.ndarray:
        """[3] the unit horizontal normal from the crease towards point ``p``'s side."""
        return self.normal() * np.sign(self.signed_distance(p)[0])

    def mirror(self, p: np.ndarray) -> np.ndarray:
        """Mirror images (xy) of points [K, 3]; z is kept."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        out = p.copy()
        out[:, :2] -= 2.0 * self.signed_distance(p)[:, None] * self.normal()[:2]
        return out


@dataclass(frozen=True)
class FoldPlan:
    """One pick-and-place: grasp ``grasp_node``, fold about ``crease``, bring ``feature_nodes``
    to ``targets`` [K, 3]."""

    kind: FoldKind
    grasp_node: int
    crease: Crease
    feature_nodes: tuple[int, ...]
    targets: np.ndarray
    reachable: bool
    note: str = ""
    # When two adjacent contour nodes are (nearly) equally farthest from the crease (a hem's
    # two corners), the grasp takes the middle of the edge between them instead of one corner:
    # a corner alone folds the flap into a triangle (seen: body folds 0 of 22 within 2 cm).
    grasp_between: tuple[int, int] | None = None
    # A body fold in two pick-and-places (a hem's corners one after the other): the second,
    # started from the graph after the first, whatever that graph's own best crease would be.
    then: FoldPlan | None = None
    # Feature nodes an earlier part of the same fold already placed: held at their targets.
    held_nodes: tuple[int, ...] = ()
    # A body fold's folded outline (the convex hull of the nodes, the folded side mirrored,
    # and the crease's ends on the contour) over the outline before: what the planner expects
    # of the area. NaN for sleeve folds.
    outline_ratio: float = float("nan")


def positions(graph: TopoGraph) -> dict[int, np.ndarray]:
    return {n.id: np.asarray(n.p, dtype=float) for n in graph.nodes}


def max_diameter(points: np.ndarray) -> float:
    """Largest horizontal distance between two points [K, 3]."""
    xy = np.atleast_2d(points)[:, :2]
    if len(xy) < 2:
        return 0.0
    d = xy[:, None, :] - xy[None, :, :]
    return float(np.sqrt((d ** 2).sum(axis=2)).max())


def _body(graph: TopoGraph):
    bodies = [r for r in graph.regions if r.kind == "body"]
    if not bodies:
        raise ValueError("the graph has no body region")
    return bodies


def sleeve_plans(graph: TopoGraph, cfg: PlannerConfig, base_xy: np.ndarray,
                 folds_left: int | None = None) -> list[FoldPlan]:
    """Fold plans of the sleeves still lying outside the body (see the module doc).

    ``folds_left`` (None: no limit) is the pick-and-places still allowed: a long sleeve gets its
    extra first-half fold only while every sleeve's folds and one body fold fit in it (seed 1's
    long sleeves: two folds each used all four, the body was never folded, area 0.74)."""
    pos = positions(graph)
    body_nodes: list[int] = []
    for r in _body(graph):
        body_nodes += list(r.nodes)
    body_set = set(body_nodes)
    body_pts = np.array([pos[n] for n in body_set])
    hull = _hull_equations(body_pts)
    centre = body_pts.mean(axis=0)
    per_sleeve: list[tuple[float, FoldPlan | None, FoldPlan]] = []  # (past, first half, root)
    sleeves = sorted((r for r in graph.regions if r.kind == "sleeve"), key=lambda r: r.id)
    for region in sleeves:
        nodes = list(region.nodes)
        if nodes[-1] in body_set and nodes[0] not in body_set:
            nodes.reverse()
        root = nodes[0]
        if root not in body_set or len(nodes) < 2:
            continue  # a sleeve run that is not attached to the body: already folded over
        ring = _ring_of(graph, root)
        if ring is None:
            continue
        run = np.array([pos[n] for n in nodes])
        if float(np.linalg.norm(np.diff(run[:, :2], axis=0), axis=1).sum()) < \
                cfg.min_sleeve_length_m:
            continue  # a stub: a folded sleeve's edge read as a sleeve (seed 4), not worth a fold
        i = ring.index(root)
        a, b = pos[ring[i - 1]], pos[ring[(i + 1) % len(ring)]]
        direction = _unit(b - a)
        crease = Crease(point=pos[root].copy(), direction=direction)
        cuff = nodes[-1]
        side_cuff = crease.signed_distance(pos[cuff])[0]
        side_body = crease.signed_distance(centre)[0]
        if side_cuff * side_body > 0:
            continue  # the cuff already lies on the body's side: folded
        kind: FoldKind = _sleeve_kind(region.id, pos[root], centre, base_xy)
        feature = tuple(n for n in nodes[1:])
        crease = _sleeve_crease(crease, np.array([pos[n] for n in feature]), hull, cfg)
        targets = _targets(crease, np.array([pos[n] for n in feature]), cfg)
        past = float(_outside(hull, targets[-1:])[0])  # the cuff's landing
        first = None
        if past > cfg.long_sleeve_margin_m and len(nodes) >= 3:
            # Too long for one fold: first fold the outer half about a crease halfway along.
            mid = len(nodes) // 2
            pm = pos[nodes[mid]]
            axis = _unit(pos[cuff] - pos[root])
            half = Crease(point=pm.copy(), direction=np.array([-axis[1], axis[0], 0.0]))
            f1 = tuple(nodes[mid + 1:])
            t1 = _targets(half, np.array([pos[n] for n in f1]), cfg)
            first = FoldPlan(kind, cuff, half, f1, t1, _reachable(t1, base_xy, cfg),
                             note=LONG_SLEEVE_FIRST_HALF)
        per_sleeve.append((past, first, FoldPlan(kind, cuff, crease, feature, targets,
                                                 _reachable(targets, base_xy, cfg))))
    long_ones = sorted((k for k, s in enumerate(per_sleeve) if s[1] is not None),
                       key=lambda k: -per_sleeve[k][0])  # farthest overhang first
    spare = len(long_ones) if folds_left is None else folds_left - len(per_sleeve) - 1  # body
    split = set(long_ones[:max(0, spare)])
    plans = []
    for k, (_, first, root_plan) in enumerate(per_sleeve):
        if k in split:
            plans.append(first)
        plans.append(root_plan)
    return plans


def _sleeve_crease(seam: Crease, sleeve: np.ndarray, hull: np.ndarray,
                   cfg: PlannerConfig) -> Crease:
    """The sleeve's fold line through its root: the seam line (along the body contour there)
    unless a line turned by up to ``sleeve_crease_max_deg`` lays the sleeve ``sleeve`` [K, 3]
    (root excluded) more on the body (``hull``: its convex hull, :func:`_hull_equations`).
    Folding a strip about a line through its root lays it turned by twice the line's angle: a
    sleeve flung down along the body's side, folded about the seam, lands along that side and
    past the hem (seen: seed 1, the left sleeve's targets off the body, the fold undone).
    Score: the summed distance of the mirrored sleeve nodes outside the body's hull; the whole
    sleeve must stay on the line's far side from the body; scores within
    ``sleeve_crease_tie_m`` of the best go to the smallest turn."""
    def outside(c: Crease) -> float:
        return float(_outside(hull, c.mirror(sleeve)).sum())

    if cfg.sleeve_crease_max_deg <= 0 or outside(seam) <= cfg.sleeve_crease_tie_m:
        return seam
    side = np.sign(seam.signed_distance(sleeve))
    steps = max(1, int(cfg.sleeve_crease_max_deg // cfg.sleeve_crease_step_deg))
    found = []  # (score, turn, line); k = 0 is the seam itself
    for k in range(-steps, steps + 1):
        th = math.radians(k * cfg.sleeve_crease_step_deg)
        c, s = math.cos(th), math.sin(th)
        d = seam.direction
        line = Crease(point=seam.point,
                      direction=np.array([d[0] * c - d[1] * s, d[0] * s + d[1] * c, 0.0]))
        if np.all(np.sign(line.signed_distance(sleeve)) == side):  # else it cuts the sleeve
            found.append((outside(line), abs(th), line))
    lowest = min(f[0] for f in found)
    return min((f for f in found if f[0] <= lowest + cfg.sleeve_crease_tie_m),
               key=lambda f: f[1])[2]


def body_plan(graph: TopoGraph, cfg: PlannerConfig, base_xy: np.ndarray,
              avoid_xy: tuple[np.ndarray, ...] = ()) -> FoldPlan:
    """The diameter-minimising body fold (see the module doc). A fold whose grasp point lies
    within ``avoid_radius_m`` of a point of ``avoid_xy`` (grasps the arm failed to reach or
    found no fabric at) gives way to the next best one that does not."""
    pos = positions(graph)
    ids = np.array(sorted(pos))
    pts = np.array([pos[i] for i in ids])
    body_ids: set[int] = set()
    for r in _body(graph):
        body_ids |= set(r.nodes)
    body_pts = np.array([pos[i] for i in sorted(body_ids)])
    centre = body_pts.mean(axis=0)
    rings = [np.array([pos[i] for i in r.nodes]) for r in _body(graph)]
    candidates: list[tuple[float, float, Crease, np.ndarray, bool]] = []
    for direction, along_contour in _crease_directions(graph, pos, cfg):
        normal = np.array([-direction[1], direction[0], 0.0])
        span = (body_pts - centre)[:, :2] @ normal[:2]
        for off in np.linspace(span.min(), span.max(), cfg.crease_offsets)[1:-1]:
            crease = Crease(point=centre + off * normal, direction=direction)
            side = crease.signed_distance(pts)
            for sign in (1.0, -1.0):
                folded = sign * side > 0
                body_folded = sign * crease.signed_distance(body_pts) > 0
                if not folded.any() or body_folded.all() or not body_folded.any():
                    continue
                after = pts.copy()
                after[folded] = crease.mirror(pts[folded])
                # The fold line's ends on the body contour bound the folded garment too.
                outline = np.vstack([after, _cuts(crease, rings)])
                d = max_diameter(outline)
                # Near-ties (a jacket is nearly symmetric) go to the side nearer
                # the robot, folded away from it: the flap is laid over the far half, which
                # then holds still under it (folded towards the robot, the pull at the end of
                # the place line slid the whole garment towards the arm: seen in seed 5).
                near = float(np.linalg.norm(pts[folded][:, :2].mean(axis=0) - base_xy))
                candidates.append((d, near, crease, folded, along_contour, outline))
    if not candidates:
        raise ValueError("no line through the body folds it: is the body region empty?")
    d_min = min(c[0] for c in candidates)
    # A crease parallel to a contour edge (the hem) within contour_tie_m of the best diameter
    # wins over an oblique one: it folds the flap with its edge parallel to the crease, and
    # the grasp between the edge's two corners lifts it evenly. Oblique lines a little better
    # on paper folded badly (seed 0: a line 20 degrees off the hem, grasped at one corner, let
    # the flap fall back open; area unchanged).
    close = [c for c in candidates if c[4] and c[0] <= d_min + cfg.contour_tie_m] or \
        [c for c in candidates if c[0] <= d_min + cfg.crease_tie_m]
    # Then the smallest folded outline (measured on the close lines only); its near-ties go to
    # the side nearer the robot.
    area = {id(c): _hull_area(c[5]) for c in close}
    area_cap = min(area.values()) * (1 + cfg.area_tie_frac)

    def close_rank(c):
        tied = area[id(c)] <= area_cap
        return (not tied, c[1] if tied else area[id(c)], c[0])

    def ranked():  # the rest is sorted only if no close line will do
        yield from sorted(close, key=close_rank)
        in_close = {id(c) for c in close}
        yield from sorted((c for c in candidates if id(c) not in in_close),
                          key=lambda c: (c[0], c[1]))

    # The first of these in rank order whose grasp the arm can take (within its reach, not
    # near a grasp it failed to reach) and whose targets it can reach; else the first with a
    # graspable point; else the best.
    vertex_ids = {n.id for n in graph.nodes if n.type == "vertex"}
    seen = {n.id for n in graph.nodes if n.visible}
    visible = np.array([int(i) in seen for i in ids])
    choice: dict[int, tuple] = {}
    for _, _, crease, folded, _, outline in ranked():
        grasp, between = _body_grasp(graph, crease, folded, ids, pts, visible, body_ids, cfg)
        at = (pos[between[0]] + pos[between[1]]) / 2 if between else pos[grasp]
        feature = tuple(int(i) for i in ids[folded] if int(i) in vertex_ids) or (grasp,)
        targets = _targets(crease, np.array([pos[i] for i in feature]), cfg)
        lever = abs(float(crease.signed_distance(at)[0]))
        flap = float(np.abs(crease.signed_distance(pts[folded])).max())
        takeable = _reachable(at[None, :], base_xy, cfg) and all(
            float(np.linalg.norm(at[:2] - np.asarray(a)[:2])) > cfg.avoid_radius_m
            for a in avoid_xy) and lever >= cfg.min_grasp_lever_frac * flap and \
            all(int(i) in seen for i in (between or (grasp,)))
        reachable = _reachable(targets, base_xy, cfg)
        rank = 0 if takeable and reachable else 1 if takeable else 2
        choice.setdefault(rank, (crease, grasp, between, feature, targets, reachable, outline))
        if rank == 0:
            break
    crease, grasp, between, feature, targets, reachable, outline = choice[min(choice)]
    ratio = _hull_area(outline) / max(_hull_area(pts), 1e-12)
    if between is not None and cfg.split_hem_fold and float(np.linalg.norm(
            (pos[between[0]] - pos[between[1]])[:2])) >= cfg.split_min_span_m:
        return split_corner_plans(crease, between, feature, targets, pos, reachable)
    return FoldPlan("body", grasp, crease, feature, targets, reachable, grasp_between=between,
                    outline_ratio=ratio)


def _body_grasp(graph: TopoGraph, crease: Crease, folded: np.ndarray, ids: np.ndarray,
                pts: np.ndarray, visible: np.ndarray, body_ids: set[int], cfg: PlannerConfig
                ) -> tuple[int, tuple[int, int] | None]:
    """The grasp of a body fold: the folded side's visible body node farthest from the
    crease, or between it and an adjacent visible node nearly as far (``grasp_tie_m``)."""
    dist = np.abs(crease.signed_distance(pts))
    # Grasp the body: a sleeve node lying across the body lifts the sleeve alone (seed 9).
    # And a node the camera sees: an occluded one lies under other fabric, and where it is
    # comes from the corrective model's memory: seed 19's fourth fold (truth mode) grasped
    # between two nodes under the stack that the graph still put where they were before the
    # third fold moved them 22 cm, and closed on bare table.
    body = folded & np.isin(ids, sorted(body_ids))
    # A fold whose flap shows no such node is left to the next crease (body_plan: not takeable).
    graspable = next((m for m in (body & visible, folded & visible, body) if m.any()), folded)
    folded_ids = ids[graspable]
    order = np.argsort(-dist[graspable])
    grasp = int(folded_ids[order[0]])
    between = None
    if len(order) > 1:
        second = int(folded_ids[order[1]])
        if dist[graspable][order[0]] - dist[graspable][order[1]] <= cfg.grasp_tie_m and \
                _adjacent(graph, grasp, second):
            between = (grasp, second)
    return grasp, between


def split_corner_plans(crease: Crease, corners: tuple[int, int], feature: tuple[int, ...],
                       targets: np.ndarray, pos: dict[int, np.ndarray], reachable: bool
                       ) -> FoldPlan:
    """A body fold about ``crease`` as two pick-and-places, one per corner of ``corners``.

    One pinch between a hem's corners lets the hem hang from it and both corners fall together
    under the gripper (measured: corners 12-24 cm from their targets at release); a pinch on a
    corner carries that corner exactly (0.1-0.2 cm at release). So the first part grasps the
    first corner and brings the feature nodes on its half (along the crease, split halfway
    between the corners) to their targets; the second grasps the other corner and brings the
    rest, holding the first half's nodes at their targets (they are its feature nodes too, so
    the fold is judged on all of them once both parts are over)."""
    a, b = corners
    along = {i: float((pos[i] - crease.point)[:2] @ crease.direction[:2]) for i in feature}
    along_a = float((pos[a] - crease.point)[:2] @ crease.direction[:2])
    along_b = float((pos[b] - crease.point)[:2] @ crease.direction[:2])
    mid = (along_a + along_b) / 2
    first_half = tuple(i for i in feature
                       if i == a or (i != b and (along[i] - mid) * (along_a - mid) > 0))
    if a not in first_half:
        first_half = (a, *first_half)
    first_targets = np.array([crease.mirror(pos[i])[0] if i not in feature else
                              targets[feature.index(i)] for i in first_half])
    first_targets[:, 2] = targets[:, 2].max()
    second = FoldPlan("body", b, crease, feature, targets, reachable,
                      note="hem corner 2 of 2", held_nodes=tuple(i for i in first_half
                                                                 if i in feature))
    return FoldPlan("body", a, crease, first_half, first_targets, reachable,
                    note="hem corner 1 of 2", then=second)


def _crease_directions(graph: TopoGraph, pos: dict[int, np.ndarray], cfg: PlannerConfig
                       ) -> list[tuple[np.ndarray, bool]]:
    """Unit horizontal directions [3] tried for the body crease: ``crease_angles`` over 180
    degrees, plus (``contour_creases``) the direction of every body contour edge longer than
    ``contour_edge_min_m``: a crease parallel to the hem lays the hem's corners on their mirror
    images together, which a grid of angles misses when the garment lies turned (seed 0's body
    fold: the chosen line 20 degrees off the hem left one corner 20 cm short). The flag says
    which are contour-parallel."""
    out = [(np.array([math.cos(th), math.sin(th), 0.0]), False)
           for th in (math.pi * k / cfg.crease_angles for k in range(cfg.crease_angles))]
    if cfg.contour_creases:
        for r in _body(graph):
            ring = list(r.nodes)
            for a, b in zip(ring, ring[1:] + ring[:1], strict=True):
                edge = pos[b] - pos[a]
                if float(np.linalg.norm(edge[:2])) >= cfg.contour_edge_min_m:
                    out.append((_unit(edge), True))
    return out


def _adjacent(graph: TopoGraph, a: int, b: int) -> bool:
    return any({e.source, e.target} == {a, b} for e in graph.edges)


def plan_next(graph: TopoGraph, cfg: PlannerConfig, base_xy: np.ndarray,
              folds_done: int, body_folded: bool = False,
              given_up: frozenset[str] = frozenset(),
              avoid_xy: tuple[np.ndarray, ...] = ()) -> FoldPlan | None:
    """The next fold, or None when the garment is done (small enough, or out of folds).
    Once the body has been folded the sleeves went over with it: no sleeve folds after.
    Sleeve folds whose kind is in ``given_up`` (tried too often) are not planned again; a body
    fold avoids grasp points near ``avoid_xy`` (see body_plan)."""
    if folds_done >= cfg.max_folds:
        return None
    sleeves = [] if body_folded else [
        s for s in sleeve_plans(graph, cfg, base_xy, cfg.max_folds - folds_done)
        if s.kind not in given_up]
    if sleeves:
        return sleeves[0]
    pts = np.array([n.p for n in graph.nodes])
    if max_diameter(pts) <= cfg.done_diameter_m:
        return None
    if cfg.split_hem_fold and cfg.max_folds - folds_done < 2:  # both parts must fit
        cfg = replace(cfg, split_hem_fold=False)
    return body_plan(graph, cfg, base_xy, avoid_xy)


def _cuts(crease: Crease, rings: list[np.ndarray]) -> np.ndarray:
    """Points [M, 3] where the line crosses the closed contours ``rings``."""
    out = []
    for ring in rings:
        side = crease.signed_distance(ring)
        nxt = np.roll(np.arange(len(ring)), -1)
        cross = np.nonzero((side > 0) != (side[nxt] > 0))[0]
        for k in cross:
            t = side[k] / (side[k] - side[nxt[k]])
            out.append(ring[k] + t * (ring[nxt[k]] - ring[k]))
    return np.array(out).reshape(-1, 3)


def _targets(crease: Crease, pts: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
    t = crease.mirror(pts)
    t[:, 2] = cfg.place_height_m
    return t


def _reachable(targets: np.ndarray, base_xy: np.ndarray, cfg: PlannerConfig) -> bool:
    """Every point [K, 3] between the arm's inner and outer reach (horizontal, from the base)."""
    d = np.linalg.norm(np.atleast_2d(targets)[:, :2] - base_xy, axis=1)
    return bool(((d >= cfg.min_reach_m) & (d <= cfg.reach_m)).all())


def _hull_area(pts: np.ndarray) -> float:
    """Area (m^2) of the convex hull of points [K, 3] in xy (0 when they are collinear)."""
    try:
        return float(ConvexHull(np.asarray(pts)[:, :2]).volume)
    except (QhullError, ValueError):
        return 0.0


def _hull_equations(body_pts: np.ndarray) -> np.ndarray:
    """[F, 3] half-planes a x + b y + c <= 0 (inside, (a, b) unit) of the body nodes' convex
    hull in xy."""
    return ConvexHull(body_pts[:, :2]).equations


def _outside(hull: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """[K] how far each point [K, 3] lies outside ``hull`` (:func:`_hull_equations`), 0 inside."""
    d = np.atleast_2d(pts)[:, :2] @ hull[:, :2].T + hull[:, 2]
    return np.maximum(d.max(axis=1), 0.0)


def _ring_of(graph: TopoGraph, node: int) -> list[int] | None:
    for r in graph.regions:
        if r.kind == "body" and node in r.nodes:
            return list(r.nodes)
    return None


def _sleeve_kind(region_id: int, root: np.ndarray, centre: np.ndarray,
                 base_xy: np.ndarray) -> FoldKind:
    """Left or right as the robot sees it, from the side of the body the sleeve leaves."""
    forward = _unit(np.array([*(centre[:2] - base_xy), 0.0]))
    left = np.array([-forward[1], forward[0]])
    return "sleeve_left" if (root - centre)[:2] @ left > 0 else "sleeve_right"


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float).copy()
    v[2] = 0.0
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError("degenerate direction in the graph (coincident nodes)")
    return v / n
