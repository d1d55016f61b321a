"""``topofold eval perception-geometry``: the geometric half of perception measured on frames
made in-process by the simulator, with ground-truth keypoints and segmentation (optionally
corrupted), so it runs before any network is trained.

    topofold eval perception-geometry --seeds 0..9
    topofold eval perception-geometry --seeds 0..9 --keypoint-noise-px 1.5 --dropout 0.05
    topofold eval perception-geometry --seeds 0..4 --no-tracking --json

Hooked into ``topofold eval`` by ``add_eval_arguments_geometry(verbs)`` (called from
``topofold_perception.cli.add_eval_arguments``).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from topofold.measure import Report, add_json_flag, seed_range


def add_eval_arguments_geometry(verbs) -> None:
    p = verbs.add_parser("perception-geometry",
                         help="graph extraction (assembly vs template) and tracking on sim "
                              "frames with ground-truth keypoints/segmentation")
    p.add_argument("--seeds", type=seed_range, default=list(range(10)),
                   help="fling seeds, A..B (default 0..9)")
    p.add_argument("--keypoint-noise-px", type=float, default=0.0,
                   help="std of Gaussian pixel noise added to the truth keypoints")
    p.add_argument("--dropout", type=float, default=0.0,
                   help="probability of dropping each truth keypoint")
    p.add_argument("--border-flip", type=float, default=0.0,
                   help="probability of a label pixel on a class border taking a neighbour's")
    p.add_argument("--no-tracking", action="store_true",
                   help="skip the tracking table (it renders every control tick)")
    p.add_argument("--overlay", metavar="PNG",
                   help="also write a picture: per frame kind, the image with the assembled "
                        "graph (top) and the template's (bottom)")
    add_json_flag(p)
    p.set_defaults(func=run)


def overlay_sheet(frames, make_output, path: str, per_kind: int = 1, crop_px: int = 150,
                  margin_px: int = 8, scale: int = 3, cell_px: int = 420,
                  per_row: int = 3) -> None:
    """A PNG of up to ``per_kind`` frames of each kind, cropped to the garment: the assembled
    graph over the segmentation it was assembled from (``make_output(frame)``'s) above, the
    template's graph over the image below (hollow: not visible)."""
    import cv2

    from topofold_perception.assembly import assemble_output, draw_graph
    from topofold_perception.evaluate_graph import compare
    from topofold_perception.template import fit_template

    chosen: list = []
    for kind in dict.fromkeys(f.kind for f in frames):
        chosen += [f for f in frames if f.kind == kind][:per_kind]
    columns = []
    for f in chosen:
        out = make_output(f)
        ours = assemble_output(out, f.camera)
        tpl = fit_template(out.keypoints, f.camera)
        # crop both to the garment and every drawn node, at least crop_px square
        pts = [np.argwhere(f.layers > 0)[:, ::-1] + 0.5]
        pts += [np.array([n.pixel for n in ex.graph.nodes]).reshape(-1, 2) for ex in (ours, tpl)
                if ex.graph is not None]
        lo = np.clip(np.floor(np.concatenate(pts).min(axis=0)) - margin_px, 0, None)
        hi = np.ceil(np.concatenate(pts).max(axis=0)) + margin_px
        centre, half = (lo + hi) / 2, max(crop_px, *(hi - lo)) / 2
        h, w = f.layers.shape
        x0 = int(np.clip(centre[0] - half, 0, max(0, w - 2 * half)))
        y0 = int(np.clip(centre[1] - half, 0, max(0, h - 2 * half)))
        size = int(min(2 * half, w, h))
        cells = []
        for name, ex in (("assembly", ours), ("template", tpl)):
            m = compare(ex, f.truth)
            verdict = "ok" if m.success else (ex.failure.reason if ex.failure else "wrong")
            img = draw_graph(f.rgb, ex.graph, out.segmentation if name == "assembly" else None,
                             scale=scale)
            img = np.ascontiguousarray(img[y0 * scale:(y0 + size) * scale,
                                           x0 * scale:(x0 + size) * scale])
            img = cv2.resize(img, (cell_px, cell_px), interpolation=cv2.INTER_AREA)
            for k, line in enumerate((f"seed {f.seed} {f.kind}",
                                      f"{name}: {verdict}, edge F1 {m.edge_f1:.2f}")):
                cv2.putText(img, line, (6, 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                            (255, 255, 255), 1, cv2.LINE_AA)
            cells.append(img)
        columns.append(np.concatenate(cells, axis=0))
    blank = np.zeros_like(columns[0])
    columns += [blank] * (-len(columns) % per_row)
    sheet = np.concatenate([np.concatenate(columns[k:k + per_row], axis=1)
                            for k in range(0, len(columns), per_row)], axis=0)
    cv2.imwrite(path, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


def run(args: argparse.Namespace) -> int:
    from topofold_perception.evaluate_graph import (
        TruthNoise,
        extraction_table,
        sim_frames,
        tracking_table,
        truth_output,
    )
    from topofold_perception.types import CameraModel
    from topofold_sim.session import SimSession

    try:
        noise = TruthNoise(args.keypoint_noise_px, args.dropout, args.border_flip)
    except ValueError as err:
        print(f"topofold eval perception-geometry: {err}", file=sys.stderr)
        return 2
    seeds = args.seeds
    session = SimSession()
    camera = CameraModel.from_sim(session.cfg.sim.camera)
    frames: list = []
    report = Report(command="topofold eval perception-geometry --seeds "
                            f"{seeds[0]}..{seeds[-1]} --keypoint-noise-px "
                            f"{args.keypoint_noise_px} --dropout {args.dropout} "
                            f"--border-flip {args.border_flip}"
                            + (" --no-tracking" if args.no_tracking else ""))

    def episodes():
        """One seed at a time (a fold's ticks are ~200 MB of images): frames kept, ticks
        handed to the tracking table and dropped."""
        for seed in seeds:
            ticks: list = []
            made = sim_frames(seed, session,
                              on_tick=None if args.no_tracking else ticks.append)
            frames.extend(made)
            print(f"seed {seed}: {len(made)} frames, {len(ticks)} tracked ticks",
                  file=sys.stderr)
            if ticks:
                yield f"seed {seed}", ticks, camera

    try:
        if args.no_tracking:
            for _ in episodes():
                pass
        else:
            tracking_table(report, episodes())
    finally:
        session.close()
    rng = np.random.default_rng(seeds[0])
    extraction_table(report, frames, lambda f: truth_output(f, noise, rng),
                     title="graph extraction on truth keypoints/segmentation")
    report.tables = report.tables[-1:] + report.tables[:-1]  # extraction first
    if args.overlay:
        overlay_sheet(frames, lambda f: truth_output(f, noise, np.random.default_rng(f.seed)),
                      args.overlay)
    report.figure("frames", len(frames))
    report.emit(args.json)
    return 0
