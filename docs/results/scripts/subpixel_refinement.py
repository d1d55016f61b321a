"""How each sub-pixel refinement of the decoded peaks scores, on a perception dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/subpixel_refinement.py DATA WEIGHTS... \
        [--split val]

Per weight folder, the network runs once per frame; its heatmaps are decoded with the stored
decoder's thresholds and k_h per type (the same peaks every time: the refinement moves a peak,
never finds or drops one) and each refinement: the grid cell, the 3x3 centroid, DARK with a
blur of 0, 0.5, 1, 1.5 and 2 heatmap pixels. Printed per type: F1 at 4 and 8 px (the eval's
greedy matching against the visible truth nodes) and the mean distance of the peaks matched
within 8 px; then the assembly's exact graphs (node counts per type and connected), failed
extractions and edge F1 with the same refinement for every type.
"""
import dataclasses
import sys
from pathlib import Path

import numpy as np

from topofold_perception.assembly import assemble_output
from topofold_perception.evaluate import KeypointScore, frame_truth_by_type, matched_pairs
from topofold_perception.evaluate_graph import compare
from topofold_perception.infer import Perceiver, decode_keypoints
from topofold_perception.peaks import PeakConfig
from topofold_perception.types import KEYPOINT_TYPES

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402

VARIANTS = {"grid cell": {"refine": False}, "centroid": {"subpixel": "centroid"},
            **{f"dark, blur {b:g}": {"subpixel": "dark", "blur_px": b}
               for b in (0.0, 0.5, 1.0, 1.5, 2.0)}}


def main() -> None:
    args = network_outputs.parser(__doc__).parse_args()
    for weights, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        pairs = list(outputs)
        stored = Perceiver.load(weights).peaks_by_type
        print(f"{weights} on {args.split} ({len(pairs)} frames), the stored thresholds: "
              + ", ".join(f"{k} {c.threshold:g}/{c.k_h:g}" for k, c in stored.items()))
        print(f"{'refinement':16s} " + " ".join(f"{t + ' F1@4/8, px':>22s}"
                                               for t in KEYPOINT_TYPES)
              + "  exact  failed  edge F1")
        for name, change in VARIANTS.items():
            cfgs = {k: dataclasses.replace(c, **change) for k, c in stored.items()}
            print(f"{name:16s} " + row(pairs, cfgs))


def row(pairs: list, cfgs: dict[str, PeakConfig]) -> str:
    ks = KeypointScore()
    errors: dict[str, list[float]] = {t: [] for t in KEYPOINT_TYPES}
    exact = failed = 0
    edge_f1 = []
    for frame, out in pairs:
        kps = decode_keypoints(out.heatmaps, out.heatmap_placement, cfgs)
        pred = {t: np.array([(q.u, q.v) for q in kps if q.type == t]).reshape(-1, 2)
                for t in KEYPOINT_TYPES}
        truth = frame_truth_by_type(frame)
        ks.add(pred, truth)
        for t in KEYPOINT_TYPES:
            errors[t] += [float(np.linalg.norm(pred[t][a] - truth[t][b]))
                          for a, b in matched_pairs(pred[t], truth[t], 8.0)]
        ex = assemble_output(dataclasses.replace(out, keypoints=kps), frame.camera)
        match = compare(ex, frame.truth)
        exact += match.success
        failed += ex.graph is None
        edge_f1.append(match.edge_f1 if ex.graph is not None else 0.0)
    cells = [f"{ks.prf(t, 4.0)[2]:.3f}/{ks.prf(t, 8.0)[2]:.3f}, "
             f"{np.mean(errors[t]) if errors[t] else float('nan'):.2f}" for t in KEYPOINT_TYPES]
    return (" ".join(f"{c:>22s}" for c in cells)
            + f"  {exact:5d}  {failed:6d}  {np.mean(edge_f1):.3f}")


if __name__ == "__main__":
    main()
