"""``topofold bench fold``: the trial over seeded jackets, per mode, in one table.

A trial succeeds when the fold is done with the area at most 0.40 of the flat area after at
most 4 pick-and-places and the garment on the table (:func:`topofold.foldrun.trial_success`).
In process (default) each trial runs the node graph's cores in lockstep order
(:mod:`topofold.system`); with ``--ros`` each runs the launch profile of ``topofold fold``
(one process per node) and is judged from its bag. Per-trial results are written to
``--out`` as they finish, and a rerun with the same ``--out`` reuses them (resumable).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from topofold.measure import Report


def run_trial(seed: int, mode: str, max_folds: int, garment: str, ros: bool,
              domain_id: int, perception_weights: str = "", disturb: str = "none",
              hem_fold: str = "between", render_cues: bool = False,
              dynamics_weights: str = "", jacobian: str = "learned") -> dict[str, Any]:
    """One trial as a JSON-able row."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    t0 = time.monotonic()
    if ros:
        return {**_ros_trial(seed, mode, max_folds, garment, domain_id, render_cues,
                             perception_weights, dynamics_weights),
                **_weights(perception_weights, dynamics_weights)}
    from topofold.foldrun import trial_success
    from topofold.system import run_system
    from topofold_sim.garment import garment_params

    r, src = run_system(seed, mode, max_folds=max_folds, garment=garment_params(garment),
                        perception_weights=perception_weights, disturb=disturb,
                        split_hem_fold=hem_fold == "corners", render_cues=render_cues,
                        dynamics_weights=dynamics_weights, use_jacobian=jacobian == "learned")
    return {"seed": seed, "mode": mode, **_weights(perception_weights, dynamics_weights),
            "success": trial_success(r.done, r.area_ratio, r.folds_used, r.on_table),
            "area_ratio": r.area_ratio, "folds_used": r.folds_used,
            "max_diameter_m": r.max_diameter_m, "done": r.done, "on_table": r.on_table,
            "sim_s": r.sim_time_s, "wall_s": time.monotonic() - t0, "message": r.message,
            "exploded": r.exploded, "disturbance": r.disturbance,
            "extractions": src.counts["extractions"],
            "failed_extractions": src.counts["failed_extractions"],
            "extraction_failures": src.failures,
            "folds": [{"kind": f.kind, "area_before": _finite(f.area_before),
                       "area_after": _finite(f.area_after),
                       "outline_ratio": _finite(f.outline_ratio),
                       "placed_error_m": _finite(f.placed_error_m),
                       "placed_unmeasured": f.placed_unmeasured, "released": f.released,
                       "base_shift_m": _finite(f.base_shift_m),
                       "truth_error_m": _finite(f.truth_error_m),
                       "truth_errors_m": [_finite(e) for e in f.truth_errors_m],
                       "slips": f.slips} for f in r.folds]}


def _weights(perception: str, dynamics: str) -> dict[str, str]:
    """The weights a row was run with ("": the committed ones), so a rerun into the same
    ``--out`` with other weights is refused instead of mixing rows."""
    return {"perception_weights": perception, "dynamics_weights": dynamics}


def _released(fold: dict[str, Any]) -> bool:
    """Whether a fold row let go as planned (rows written before "released" was recorded:
    a placement error was measured)."""
    return bool(fold.get("released", fold.get("placed_error_m") is not None))


def _finite(x: float) -> float | None:
    """JSON has no NaN: a value not measured (a fold abandoned before its place) is null."""
    return float(x) if math.isfinite(x) else None


def _ros_trial(seed: int, mode: str, max_folds: int, garment: str, domain_id: int,
               render_cues: bool = False, perception_weights: str = "",
               dynamics_weights: str = "") -> dict[str, Any]:
    import argparse
    import subprocess
    import tempfile

    from topofold.mainjob import launch_command, write_run_folder

    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix=f"topofold-bench-{seed}-") as tmp:
        args = argparse.Namespace(mode=mode, seed=seed, max_folds=max_folds, garment=garment,
                                  render_cues=render_cues,
                                  perception_weights=perception_weights,
                                  dynamics_weights=dynamics_weights)
        cmd = launch_command(args, Path(tmp) / "bag", domain_id)
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"seed {seed} {mode}: the launch exited {proc.returncode}:\n"
                               + proc.stdout[-2000:])
        rep = write_run_folder(Path(tmp), gif=False)
    return {"seed": seed, "mode": mode, "success": rep["success"],
            "area_ratio": rep["area_ratio"], "folds_used": rep["folds_used"],
            "max_diameter_m": rep["max_diameter_m"], "done": rep["done"],
            "on_table": rep["on_table"], "sim_s": rep["sim_time_s"],
            "wall_s": time.monotonic() - t0, "message": rep["message"],
            "exploded": rep["cloth_exploded_at_s"] is not None}


def bench_fold(seeds: list[int], modes: list[str], max_folds: int = 4, garment: str = "",
               ros: bool = False, workers: int = 1, out: Path | None = None,
               domain_id: int = 120, perception_weights: str = "",
               disturb: str = "none", hem_fold: str = "between",
               render_cues: bool = False, dynamics_weights: str = "",
               jacobian: str = "learned") -> Report:
    from topofold.inprocess import DISTURBANCES
    from topofold.system import MODES

    for m in modes:
        if m not in MODES:
            raise SystemExit(f"topofold bench fold: unknown mode {m!r}; use {sorted(MODES)}")
    if disturb not in DISTURBANCES:
        raise SystemExit(f"topofold bench fold: unknown disturbance {disturb!r}; use "
                         f"{DISTURBANCES}")
    if disturb != "none" and ros:
        raise SystemExit("topofold bench fold: --disturb runs in process only; drop --ros")
    flags = f"--seeds {seeds[0]}..{seeds[-1]} --mode {','.join(modes)}" + \
        (f" --garment '{garment}'" if garment else "") + (" --ros" if ros else "") + \
        (f" --disturb {disturb}" if disturb != "none" else "") + \
        (f" --hem-fold {hem_fold}" if hem_fold != "between" else "") + \
        (f" --jacobian {jacobian}" if jacobian != "learned" else "") + \
        (" --render-cues" if render_cues else "") + \
        (f" --perception-weights {perception_weights}" if perception_weights else "") + \
        (f" --dynamics-weights {dynamics_weights}" if dynamics_weights else "")
    if dynamics_weights:
        from topofold_dynamics.cli import weights_folder

        try:
            weights_folder(dynamics_weights)
        except FileNotFoundError as err:
            raise SystemExit(f"topofold bench fold: --dynamics-weights: {err}") from err
    if hem_fold not in ("between", "corners"):
        raise SystemExit(f"topofold bench fold: --hem-fold {hem_fold!r}: use between or corners")
    if hem_fold != "between" and ros:
        raise SystemExit("topofold bench fold: --hem-fold runs in process only; drop --ros")
    if jacobian not in ("learned", "none"):
        raise SystemExit(f"topofold bench fold: --jacobian {jacobian!r}: use learned or none")
    if jacobian != "learned" and ros:
        raise SystemExit("topofold bench fold: --jacobian none runs in process only; drop --ros")
    variant = "+".join([*([disturb] if disturb != "none" else []),
                        *([hem_fold] if hem_fold != "between" else []),
                        *(["no_jacobian"] if jacobian != "learned" else []),
                        *(["cues"] if render_cues else [])])
    report = Report(command=f"topofold bench fold {flags}")
    jobs = [(s, m) for m in modes for s in seeds]
    rows: dict[tuple[int, str], dict[str, Any]] = {}
    if out is not None:
        for s, m in jobs:
            f = _row_file(out, s, m, ros, variant)
            if f.exists():
                rows[(s, m)] = row = json.loads(f.read_text())
                # rows from before the weights were recorded ran the committed ones
                had = {k: row.get(k, "") for k in ("perception_weights", "dynamics_weights")}
                if had != _weights(perception_weights, dynamics_weights):
                    raise SystemExit(f"topofold bench fold: {f} was run with {had}, not the "
                                     "weights asked for: give another --out")
    todo = [j for j in jobs if j not in rows]
    print(f"[bench fold] {len(jobs)} trials ({len(jobs) - len(todo)} already in {out}), "
          f"{workers} worker(s), {'through ROS' if ros else 'in process'}", flush=True)
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = {pool.submit(run_trial, s, m, max_folds, garment, ros,
                               domain_id + k % max(1, workers), perception_weights,
                               disturb, hem_fold, render_cues, dynamics_weights,
                               jacobian): (s, m)
                   for k, (s, m) in enumerate(todo)}
        for k, fut in enumerate(as_completed(futures), 1):
            s, m = futures[fut]
            row = fut.result()
            rows[(s, m)] = row
            if out is not None:
                f = _row_file(out, s, m, ros, variant)
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_text(json.dumps(row, indent=1) + "\n")
            print(f"[bench fold] {k}/{len(todo)} seed {s} {m}: "
                  f"{'success' if row['success'] else 'fail'}, area {row['area_ratio']:.3f}, "
                  f"{row['folds_used']} folds, {row['wall_s']:.0f} s wall "
                  f"({time.monotonic() - t0:.0f} s elapsed)", flush=True)
    summary = report.table("per mode", ["mode", "trials", "success_rate", "success_ci95",
                                        "area_ratio_mean", "folds_mean",
                                        "max_diameter_cm_mean", "wall_s_mean", "cloth_exploded"])
    for m in modes:
        rs = [rows[(s, m)] for s in seeds]
        lo, hi = wilson_interval(sum(bool(r["success"]) for r in rs), len(rs))
        summary.add(mode=m, trials=len(rs), success_rate=float(np.mean([r["success"]
                                                                         for r in rs])),
                    success_ci95=f"{lo:.2f}-{hi:.2f}",
                    area_ratio_mean=float(np.mean([r["area_ratio"] for r in rs])),
                    folds_mean=float(np.mean([r["folds_used"] for r in rs])),
                    max_diameter_cm_mean=float(np.mean([r["max_diameter_m"] for r in rs])) * 100,
                    wall_s_mean=float(np.mean([r["wall_s"] for r in rs])),
                    cloth_exploded=sum(bool(r.get("exploded")) for r in rs))
        report.figure(f"{m}_success_rate", float(np.mean([r["success"] for r in rs])))
    _paired(report, rows, seeds, modes)
    _fold_effects(report, [rows[(s, m)] for m in modes for s in seeds], modes)
    _truth_errors(report, [rows[(s, m)] for m in modes for s in seeds], modes)
    per = report.table("per trial", ["seed", "mode", "success", "area_ratio", "folds_used",
                                     "max_diameter_m", "sim_s", "wall_s", "message"])
    for m in modes:
        for s in seeds:
            r = rows[(s, m)]
            per.add(seed=s, mode=m, success=r["success"], area_ratio=r["area_ratio"],
                    folds_used=r["folds_used"], max_diameter_m=r["max_diameter_m"],
                    sim_s=r["sim_s"], wall_s=r["wall_s"], message=r["message"])
    return report


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % at z = 1.96): on 20 trials, 20 of 20
    reads 0.84-1.00 and 17 of 20 0.64-0.95."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    d = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / d
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def _paired(report: Report, rows: dict[tuple[int, str], dict[str, Any]], seeds: list[int],
            modes: list[str]) -> None:
    """Each pair of modes on the same seeds (the same jacket, fling and nudge): the seeds only
    one of them folds, an exact sign test on those (two-sided), and the paired area: how often
    the first mode leaves less, the mean difference and a Wilcoxon signed-rank test. A rate
    of 20 trials moves by about two jackets with float-level changes (README), so this says
    whether a difference between modes is more than that."""
    from scipy.stats import binomtest, wilcoxon

    if len(modes) < 2:
        return
    table = report.table("paired modes (same seeds): success only in one, and the area left",
                         ["modes", "seeds", "both", "only_first", "only_second",
                          "sign_test_p", "first_less_area", "area_diff_mean", "wilcoxon_p"])
    for i, a in enumerate(modes):
        for b in modes[i + 1:]:
            sa = np.array([bool(rows[(s, a)]["success"]) for s in seeds])
            sb = np.array([bool(rows[(s, b)]["success"]) for s in seeds])
            area_a = np.array([rows[(s, a)]["area_ratio"] for s in seeds], dtype=float)
            area_b = np.array([rows[(s, b)]["area_ratio"] for s in seeds], dtype=float)
            only_a, only_b = int((sa & ~sb).sum()), int((sb & ~sa).sum())
            diff = area_a - area_b
            table.add(modes=f"{a} vs {b}", seeds=len(seeds), both=int((sa & sb).sum()),
                      only_first=only_a, only_second=only_b,
                      sign_test_p=float(binomtest(only_a, only_a + only_b).pvalue)
                      if only_a + only_b else 1.0,
                      first_less_area=int((diff < 0).sum()), area_diff_mean=float(diff.mean()),
                      wilcoxon_p=float(wilcoxon(area_a, area_b).pvalue)
                      if np.any(diff != 0) else 1.0)


def _fold_effects(report: Report, rows: list[dict[str, Any]], modes: list[str]) -> None:
    """What each kind of pick-and-place did to the area (in-process rows, the sim's truth):
    the mean of area_after / area_before over the folds that were placed (a fold given up
    before its place is counted apart), and beside it what the planner expected of the body
    folds (FoldPlan.outline_ratio, the folded outline of the graph's nodes over the outline
    before), and the median of how far the folds dragged the fabric they should have left
    lying (FoldRecord.base_shift_m, cm). Rows from ``--ros`` carry no folds."""
    table = report.table("fold effect: area after / area before, per pick-and-place",
                         ["mode", "fold", "placed", "area_ratio_mean", "planned_mean",
                          "halved_or_better", "given_up", "base_shift_cm"])
    for m in modes:
        groups: dict[str, list[float]] = {k: [] for k in FOLD_GROUPS}
        planned: dict[str, list[float]] = {k: [] for k in FOLD_GROUPS}
        shifts: dict[str, list[float]] = {k: [] for k in FOLD_GROUPS}
        given_up = dict.fromkeys(FOLD_GROUPS, 0)
        for key, f in _grouped_folds(rows, m):
            if not _released(f) or not f["area_after"] or not f["area_before"]:
                given_up[key] += 1
            else:
                groups[key].append(f["area_after"] / f["area_before"])
                if f.get("outline_ratio") is not None:
                    planned[key].append(f["outline_ratio"])
                if f.get("base_shift_m") is not None:
                    shifts[key].append(100 * f["base_shift_m"])
        for key, q in groups.items():
            if q or given_up[key]:
                table.add(mode=m, fold=key, placed=len(q),
                          area_ratio_mean=float(np.mean(q)) if q else None,
                          planned_mean=float(np.mean(planned[key])) if planned[key] else None,
                          halved_or_better=int(sum(x <= 0.55 for x in q)),
                          given_up=given_up[key],
                          base_shift_cm=float(np.median(shifts[key])) if shifts[key] else None)


FOLD_GROUPS = ("sleeve", "first body", "later body")


def _grouped_folds(rows: list[dict[str, Any]], mode: str):
    """(group, fold) for every fold of ``mode``'s rows: sleeve / first body / later body."""
    for r in (r for r in rows if r["mode"] == mode):
        bodies = 0
        for f in r.get("folds", []):
            yield ("sleeve" if f["kind"] != "body" else
                   "first body" if bodies == 0 else "later body"), f
            bodies += f["kind"] == "body"


def _truth_errors(report: Report, rows: list[dict[str, Any]], modes: list[str]) -> None:
    """Where the folds left their feature nodes, in the sim's truth and alike in every mode
    (FoldRecord.truth_errors_m: the cloth point under each feature node at the fold's start,
    as the fold let go, against its target), over every pick-and-place that got that far."""
    table = report.table("feature nodes on their targets as the folds let go (the sim's truth)",
                         ["mode", "fold", "folds", "nodes", "node_error_cm_median",
                          "fold_max_cm_median", "nodes_within_2cm", "nodes_within_5cm"])
    for m in modes:
        nodes: dict[str, list[float]] = {k: [] for k in FOLD_GROUPS}
        worst: dict[str, list[float]] = {k: [] for k in FOLD_GROUPS}
        for key, f in _grouped_folds(rows, m):
            err = [e for e in f.get("truth_errors_m") or [] if e is not None]
            if err:
                nodes[key] += [100 * e for e in err]
                worst[key].append(100 * max(err))
        for key, e in nodes.items():
            if e:
                a = np.asarray(e)
                table.add(mode=m, fold=key, folds=len(worst[key]), nodes=len(a),
                          node_error_cm_median=float(np.median(a)),
                          fold_max_cm_median=float(np.median(worst[key])),
                          nodes_within_2cm=float(np.mean(a <= 2.0)),
                          nodes_within_5cm=float(np.mean(a <= 5.0)))


def _row_file(out: Path, seed: int, mode: str, ros: bool, variant: str = "") -> Path:
    """Where a trial's row goes; ``variant`` (e.g. "nudge") keeps other conditions apart."""
    folder = f"{mode}+{variant}" if variant else mode
    return out / ("ros" if ros else "inprocess") / folder / f"seed{seed}.json"
