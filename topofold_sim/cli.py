"""``topofold sim ...``: the simulated bench from the command line.

    topofold sim fling --seed 3 --out runs/fling3.png      # the seeded initial state
    topofold sim fold-demo --seed 3                         # scripted sleeves + body fold
    topofold sim fold-demo --seeds 0..19 --json             # a table over seeds
    topofold sim cantilever --bend 0.02,0.2,1               # the fabric's bending length
    topofold sim fingerprint                                # does this machine draw our data?

Every seed runs in a fresh process: Bullet's soft-body code keeps process-global random state
that advances with every cloth loaded, so only a fresh process reproduces a seed exactly.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from topofold.measure import Report, add_json_flag, seed_range
from topofold_sim.errors import SimError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    p = verbs.add_parser("fling", help="make the seeded initial state and save its image")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/fling.png"))
    p = verbs.add_parser("fold-demo", help="scripted fold from ground-truth keypoints")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=seed_range, help="A..B: one process per seed")
    p.add_argument("--workers", type=int, default=2, help="seeds run at once (default 2)")
    p.add_argument("--out", type=Path, default=Path("runs/fold_demo"),
                   help="folder for the PNG strips (default %(default)s)")
    p.add_argument("--only", nargs="+", choices=["sleeve_left", "sleeve_right", "body"],
                   help="run only these folds")
    add_json_flag(p)
    p = verbs.add_parser("cantilever", help="Peirce's cantilever test of the sim's fabric: "
                                            "droop and bending length per stiffness")
    p.add_argument("--bend", default="0.02,0.05,0.2,1",
                   help="bending stiffnesses per sweep, comma-separated (the sim's: 0.02)")
    p.add_argument("--overhangs-cm", default="5,7.5,10")
    add_json_flag(p)
    p = verbs.add_parser("fingerprint", help="where a seeded quick fling leaves the cloth, "
                                             "against the recorded draw; exit 1 if it differs")
    p.add_argument("--seed", type=int, default=None, help="another seed (nothing recorded)")
    p.add_argument("--ticks", type=int, default=None, help="other control periods after it")
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    if args.verb == "fling":
        return _fling(args)
    if args.verb == "cantilever":
        return _cantilever(args)
    if args.verb == "fingerprint":
        return _fingerprint(args)
    if args.seeds:
        return _many(args)
    return _one(args)


def _cantilever(args: argparse.Namespace) -> int:
    from topofold_sim.fabric import cantilever, jacket_areal_density

    report = Report(command=f"topofold sim cantilever --bend {args.bend} --overhangs-cm "
                            f"{args.overhangs_cm}")
    table = report.table("Peirce's cantilever (chord angle below the horizontal; bending "
                         "length c, read at 41.5 deg by the standard)",
                         ["bend_stiffness", "overhang_cm", "droop_deg", "bending_length_cm"])
    for bend in (float(b) for b in args.bend.split(",")):
        for cm in (float(c) for c in args.overhangs_cm.split(",")):
            r = cantilever(bend, cm / 100)
            table.add(bend_stiffness=bend, overhang_cm=cm, droop_deg=round(r.droop_deg, 1),
                      bending_length_cm=round(r.bending_length_m * 100, 2))
    report.figure("areal_density_kg_m2", round(jacket_areal_density(), 4))
    report.emit(args.json)
    return 0


def _fingerprint(args: argparse.Namespace) -> int:
    from topofold.repro import PINNED_OPENBLAS_CORE, blas_report
    from topofold_sim import fingerprint

    seed = fingerprint.SEED if args.seed is None else args.seed
    ticks = fingerprint.TICKS if args.ticks is None else args.ticks
    recorded = fingerprint.RECORDED if (seed, ticks) == (fingerprint.SEED,
                                                         fingerprint.TICKS) else None
    digest = fingerprint.positions_sha256(seed, ticks)
    blas = blas_report()
    report = Report(command=f"topofold sim fingerprint --seed {seed} --ticks {ticks}")
    report.figure("positions_sha256", digest)
    report.figure("recorded_sha256", recorded or "none for this seed and ticks")
    report.figure("matches_recorded", None if recorded is None else int(digest == recorded))
    report.figure("openblas_core", blas["openblas_core"])
    report.figure("recorded_openblas_core", PINNED_OPENBLAS_CORE)
    report.emit(args.json)
    if recorded is not None and digest != recorded:
        core = blas["openblas_core"] or "unknown"
        if blas["warning"]:
            why = blas["warning"]
        elif core.lower() != PINNED_OPENBLAS_CORE.lower():
            why = (f"This process runs OpenBLAS's {core} kernels (OPENBLAS_CORETYPE="
                   f"{os.environ.get('OPENBLAS_CORETYPE', 'unset')}), the recorded draw "
                   f"{PINNED_OPENBLAS_CORE}'s.")
        else:
            why = (f"The OpenBLAS kernels are the recorded draw's ({core}), so numpy, scipy or "
                   "the CPU's own dispatch differ.")
        print("this machine moves the cloth elsewhere than the recorded draw: its datasets "
              f"will differ from TopoFold's. {why} See topofold/repro.py and the README's "
              "\"The same numbers on every machine\".", file=sys.stderr)
        return 1
    return 0


def _fling(args: argparse.Namespace) -> int:
    import cv2

    from topofold_sim.session import SimSession

    session = SimSession()
    try:
        scenario = session.reset(args.seed)
        obs = session.observe()
    finally:
        session.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(obs.frame.rgb, cv2.COLOR_RGB2BGR))
    print(f"seed {args.seed}: flipped={scenario.flipped} sleeves across="
          f"{list(scenario.sleeves_across)} drags={scenario.drags} attempt={scenario.attempt} "
          f"area ratio {obs.truth.area_ratio:.3f} -> {args.out}")
    return 0


def _one(args: argparse.Namespace) -> int:
    import cv2

    from topofold_sim.scripted import fold_demo

    t0 = time.monotonic()
    result = fold_demo(args.seed, only=tuple(args.only) if args.only else None,
                       log=lambda m: print(f"[sim] {m}", file=sys.stderr, flush=True))
    wall = time.monotonic() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    strip = args.out / f"seed{args.seed:03d}.png"
    cv2.imwrite(str(strip), cv2.cvtColor(np.hstack(result.snapshots), cv2.COLOR_RGB2BGR))
    report = Report(command=f"topofold sim fold-demo --seed {args.seed}")
    report.figure("seed", args.seed)
    report.figure("area_ratio_start", result.area_ratios[0])
    report.figure("area_ratio_end", result.area_ratios[-1])
    report.figure("folds_done", len(result.area_ratios) - 1)
    report.figure("max_diameter_m", result.max_diameter_m)
    report.figure("max_vertex_speed_m_s", result.max_vertex_speed_m_s)
    report.figure("exploded", int(result.exploded))
    report.figure("on_table", int(result.on_table))
    report.figure("unreachable", ",".join(result.unreachable) or "")
    report.figure("sim_time_s", result.sim_time_s)
    report.figure("wall_s", wall)
    report.figure("rtf", result.sim_time_s / wall if wall > 0 else float("nan"))
    report.figure("strip_png", str(strip))
    report.emit(args.json)
    return 0


def _many(args: argparse.Namespace) -> int:
    from concurrent.futures import ThreadPoolExecutor

    report = Report(command=f"topofold sim fold-demo --seeds {args.seeds[0]}..{args.seeds[-1]}")
    table = report.table("scripted fold per seed", [
        "seed", "area_ratio_start", "area_ratio_end", "folds_done", "max_diameter_m",
        "max_vertex_speed_m_s", "exploded", "on_table", "unreachable", "passed", "wall_s"])

    def one(seed: int) -> dict:
        cmd = [sys.executable, "-m", "topofold.cli", "sim", "fold-demo", "--seed", str(seed),
               "--out", str(args.out), "--json"]
        if args.only:
            cmd += ["--only", *args.only]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            raise SimError(f"seed {seed} failed: {out.stderr.strip().splitlines()[-1:]}")
        f = json.loads(out.stdout.strip().splitlines()[-1])["figures"]
        print(f"[sim] seed {seed}: area {f['area_ratio_end']:.3f} "
              f"exploded={bool(f['exploded'])} ({f['wall_s']:.0f} s)", file=sys.stderr,
              flush=True)
        return f

    with ThreadPoolExecutor(max_workers=max(1, args.workers)) as pool:
        results = list(pool.map(one, args.seeds))
    passed = 0
    for seed, f in zip(args.seeds, results, strict=True):
        ok = bool(not f["exploded"] and f["on_table"] and f["area_ratio_end"] <= 0.55)
        passed += ok
        table.add(seed=seed, area_ratio_start=f["area_ratio_start"],
                  area_ratio_end=f["area_ratio_end"], folds_done=f["folds_done"],
                  max_diameter_m=f["max_diameter_m"],
                  max_vertex_speed_m_s=f["max_vertex_speed_m_s"], exploded=bool(f["exploded"]),
                  on_table=bool(f["on_table"]), unreachable=f["unreachable"] or "-",
                  passed=ok, wall_s=f["wall_s"])
    report.figure("seeds", len(args.seeds))
    report.figure("passed", passed)
    report.figure("pass_rate", passed / len(args.seeds))
    report.emit(args.json)
    return 0
