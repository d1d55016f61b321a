"""What a body fold's placement owes to the single pinch (``topofold control hem-study``).

The controller's first body fold of a hem on a seed (or, ``--fold sleeve``, its first sleeve
fold; ground-truth graph, the sim's J_f) is stopped as its approach begins; from a copy of
the cloth at that instant the same fold is replayed kinematically, without the arm: the held
fabric patches move rigidly along the controller's own fold trajectory (``FoldTrajectory``:
every held point on its circle about the crease, at the controller's fold speed), are let
go, and the cloth settles. What differs between the cases is only what is held:

- ``one``: one patch between the hem corners, 1.5 cm inside the edge (the controller's grasp
  of a hem), dragged 3 cm on before the release as the controller does;
- ``two``: a patch at each hem corner (two grippers);
- ``hem``: five patches along the hem edge;
- ``all``: a patch at every feature node (for a sleeve fold: the whole sleeve axis; ``one`` is
  then the controller's pinch at the cuff);
- ``CASE@bend=B``: with the cloth's bending stiffness B per sweep (the sim's: 0.02);
- ``CASE@plastic=R``: with bending plasticity at R per second (``ClothConfig``; the sim's:
  0, elastic), from the moment the fold starts; both may be given (``one@bend=1@plastic=5``).

A patch is what the sim's gripper takes there (``scene.Grasp.select``: the top of the stack
within 3 cm). Every feature node of the fold (its vertex nodes) is measured against the
controller's target once settled: the same 2 cm criterion as ``topofold control fold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from topofold_control.controller import ControllerConfig, place_drag_m
from topofold_control.planner import FoldPlan
from topofold_control.trajectory import FoldTrajectory
from topofold_sim.cloth import PBDCloth
from topofold_sim.scene import Grasp, GraspConfig

STRATEGIES = ("one", "two", "hem", "all")
FOLDS = ("hem", "sleeve")
HEM_PATCHES = 5


@dataclass
class HemCase:
    """A body fold about to start: the cloth, the plan and the feature nodes' vertices."""

    seed: int
    cloth: PBDCloth
    plan: FoldPlan
    node_vertex: dict[int, int]
    dt_s: float


@dataclass
class HemResult:
    seed: int
    case: str
    held_vertices: int
    node_errors_m: dict[int, float]
    released_errors_m: dict[int, float]  # as the patches let go
    past_target_m: dict[int, float]  # settled, along the crease's normal (< 0: short of it)
    final_positions: np.ndarray

    @property
    def worst_m(self) -> float:
        return max(self.node_errors_m.values())


class _CapturedError(Exception):
    pass


def capture(seed: int, fold: str = "hem", max_sim_s: float = 150.0) -> HemCase | None:
    """Run the controller on ``seed`` until its first ``fold`` starts: "hem", a body fold with
    a hem grasp (between two corners), or "sleeve"; None if none does within ``max_sim_s``."""
    if fold not in FOLDS:
        raise ValueError(f"fold {fold!r}: use one of {FOLDS}")
    from topofold.inprocess import run_fold

    got: dict[str, HemCase] = {}

    def on_tick(session, ctrl) -> None:
        plan = ctrl.plan
        if ctrl.stage == "approach" and plan is not None and (
                (fold == "hem" and plan.kind == "body" and plan.grasp_between)
                or (fold == "sleeve" and plan.kind.startswith("sleeve"))):
            truth = session.truth
            got["case"] = HemCase(
                seed, session.bench.cloth.solver.fork(), plan,
                truth.node_vertices(),
                session.bench.cfg.physics_dt_s)
            raise _CapturedError

    try:
        run_fold(seed, max_sim_s=max_sim_s, on_tick=on_tick)
    except _CapturedError:
        pass
    return got.get("case")


def _patch_points(case: HemCase, strategy: str, inset_m: float) -> np.ndarray:
    x = case.cloth.x
    if strategy == "all":
        return np.stack([x[case.node_vertex[i]] for i in case.plan.feature_nodes])
    if not case.plan.grasp_between:
        if strategy == "one":
            return x[case.node_vertex[case.plan.grasp_node]][None]
        raise ValueError(f"strategy {strategy!r} needs a hem (two corners): use one or all")
    a, b = (x[case.node_vertex[i]] for i in case.plan.grasp_between)
    if strategy == "one":  # as the controller's _start: inside the edge
        g = (a + b) / 2
        g[:2] -= inset_m * case.plan.crease.towards(g)[:2]
        return g[None]
    if strategy == "two":
        return np.stack([a, b])
    if strategy == "hem":
        return np.stack([a + (b - a) * k / (HEM_PATCHES - 1) for k in range(HEM_PATCHES)])
    raise ValueError(f"strategy {strategy!r}: use one of {STRATEGIES}")


def node_errors(case: HemCase, x: np.ndarray) -> dict[int, float]:
    """The distance (m) of each of the fold's feature nodes from its target, cloth at ``x``."""
    return {i: float(np.linalg.norm(x[case.node_vertex[i]] - t))
            for i, t in zip(case.plan.feature_nodes, np.asarray(case.plan.targets), strict=True)}


def replay(case: HemCase, strategy: str, bend_stiffness: float | None = None,
           plasticity_per_s: float | None = None, cfg: ControllerConfig | None = None,
           settle_s: float = 2.0) -> HemResult:
    """The fold replayed with ``strategy``'s patches held (module docstring)."""
    cfg = cfg or ControllerConfig()
    cloth = case.cloth.fork()
    if plasticity_per_s is not None:  # from the flat rest of the capture: creases form now
        cloth.set_fabric(bend_plasticity_per_s=plasticity_per_s)
    if bend_stiffness is not None:
        cloth.set_fabric(bend_stiffness=bend_stiffness)
        for _ in range(round(0.5 / case.dt_s)):  # settle into the stiffer cloth's rest
            cloth.step(case.dt_s)
    plan = case.plan
    points = _patch_points(case, strategy, cfg.grasp_inset_m)
    grasp = Grasp(GraspConfig())
    patches = [grasp.select(cloth.x, p) for p in points]
    patches = [p if len(p) else np.array([int(np.argmin(np.linalg.norm(cloth.x - q, axis=1)))])
               for p, q in zip(patches, points, strict=True)]
    # the feature nodes ride their circles as in the controller; the held points are rows too
    feature = np.array([cloth.x[case.node_vertex[i]] for i in plan.feature_nodes])
    targets = np.asarray(plan.targets, dtype=float)
    held_targets = plan.crease.mirror(points) * [1, 1, 0] + [0, 0, cfg.planner.place_height_m]
    traj = FoldTrajectory(plan.crease, np.vstack([feature, points]),
                          np.vstack([targets, held_targets]),
                          theta_top=math.radians(cfg.lift_top_deg), place_path=cfg.place_path)
    rows = len(feature) + np.arange(len(points))
    vertices = np.concatenate(patches)
    offsets = np.concatenate([cloth.x[p] - q for p, q in zip(patches, points, strict=True)])
    owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(patches)])
    lift_len, place_len = traj.path_length_m()
    for stage, length in (("lift", lift_len), ("place", place_len)):
        ticks = max(1.0, length / cfg.fold_speed_m_s) / case.dt_s
        for k in range(1, int(math.ceil(ticks)) + 1):
            at = getattr(traj, stage)(min(1.0, k / ticks))[rows]
            cloth.pin(vertices, at[owner] + offsets)
            cloth.step(case.dt_s)
    # the controller's drag on after the place path (_drag_vector): its pinch only
    drag = place_drag_m(cfg, plan)
    if strategy == "one" and drag != 0:
        end = traj.place(1.0)[rows]
        away = plan.crease.towards(end[0])
        ticks = int(math.ceil(abs(drag) / cfg.fold_speed_m_s / case.dt_s))
        for k in range(1, ticks + 1):
            cloth.pin(vertices, (end + away * drag * k / ticks)[owner] + offsets)
            cloth.step(case.dt_s)
    released = node_errors(case, cloth.x)
    cloth.unpin()
    for _ in range(round(settle_s / case.dt_s)):
        cloth.step(case.dt_s)
    errors = node_errors(case, cloth.x)
    name = strategy if bend_stiffness is None else f"{strategy}_bend_{bend_stiffness:g}"
    if plasticity_per_s is not None:
        name += f"_plastic_{plasticity_per_s:g}"
    away = plan.crease.towards(targets[0])
    past = {i: float((cloth.x[case.node_vertex[i]] - t)[:2] @ away[:2])
            for i, t in zip(plan.feature_nodes, targets, strict=True)}
    return HemResult(case.seed, name, len(vertices), errors, released, past, cloth.x.copy())


def parse_case(spec: str) -> tuple[str, float | None, float | None]:
    """``one``, ``two``, ``hem`` or ``all``, optionally with ``@bend=B`` (the bending stiffness
    per sweep) and/or ``@plastic=R`` (bending plasticity per second, ClothConfig), e.g.
    ``one@bend=1@plastic=5`` -> (strategy, bend, plasticity)."""
    name, *mods = spec.split("@")
    if name not in STRATEGIES:
        raise ValueError(f"hem-study case {spec!r}: the held part must be one of {STRATEGIES}")
    found: dict[str, float] = {}
    for mod in mods:
        key, _, value = mod.partition("=")
        if key not in ("bend", "plastic") or key in found:
            raise ValueError(f"hem-study case {spec!r}: '@bend=B' and '@plastic=R' (each at "
                             "most once) modify a case")
        try:
            found[key] = float(value)
        except ValueError:
            raise ValueError(f"hem-study case {spec!r}: {key}={value!r} is not a number") \
                from None
    return name, found.get("bend"), found.get("plastic")


def study_seed(seed: int, cases: tuple[str, ...], fold: str = "hem"
               ) -> tuple[list[HemResult], HemCase | None]:
    """Every case replayed on ``seed``'s first ``fold`` ([] if the seed has none)."""
    case = capture(seed, fold)
    if case is None:
        return [], None
    return [replay(case, *parse_case(spec)) for spec in cases], case


def draw(case: HemCase, results: list[HemResult], path) -> None:
    """Top views: the cloth before the fold, then as each case left it; feature nodes green,
    their targets red, the crease dashed."""
    what = "body fold of the hem" if case.plan.grasp_between else case.plan.kind + " fold"
    draw_panels(case, [("before the fold", case.cloth.x)] + [
        (f"{r.case}: worst {r.worst_m * 100:.1f} cm", r.final_positions) for r in results],
        f"seed {case.seed}: the first {what} replayed with what is held "
        "(colour: height, 0-4 cm)", path)


def draw_panels(case: HemCase, panels: list[tuple[str, np.ndarray]], title: str, path,
                same_limits: bool = False) -> None:
    """One top view per (title, cloth positions) panel: the cloth coloured by height, the
    fold's feature nodes green, their targets red, the crease dashed; ``same_limits``: every
    panel over the same area (to show the garment moving)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.8), squeeze=False)
    targets = np.asarray(case.plan.targets)
    c, d = case.plan.crease.point, case.plan.crease.direction
    every = np.vstack([x for _, x in panels] + [targets])[:, :2]
    for ax, (name, x) in zip(axes[0], panels, strict=True):
        ax.scatter(x[:, 0], x[:, 1], s=2, c=x[:, 2], cmap="viridis", vmin=0.0, vmax=0.04)
        f = np.array([x[case.node_vertex[i]] for i in case.plan.feature_nodes])
        ax.scatter(f[:, 0], f[:, 1], s=30, c="tab:green", label="feature node")
        ax.scatter(targets[:, 0], targets[:, 1], s=40, c="tab:red", marker="x", label="target")
        ax.plot([c[0] - 0.3 * d[0], c[0] + 0.3 * d[0]], [c[1] - 0.3 * d[1], c[1] + 0.3 * d[1]],
                "k--", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        lo, hi = (every.min(axis=0), every.max(axis=0)) if same_limits else \
            (x[:, :2].min(axis=0), x[:, :2].max(axis=0))
        ax.set_xlim(lo[0] - 0.05, hi[0] + 0.05)
        ax.set_ylim(lo[1] - 0.05, hi[1] + 0.05)
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
