"""Where the keypoint network misses: recall at 8 px of the visible truth nodes by where they
lie in the true layer image, on a perception dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/recall_by_place.py DATA WEIGHTS... \
        [--split test] [--edge-px 2.5]

- **outline**: within ``--edge-px`` of the garment's silhouette (garment against background);
- **layer edge**: not on the outline, within ``--edge-px`` of a boundary between two layer
  classes inside the garment (a sleeve over the body, a flap's edge): the image shows an
  edge there only where the render shades it;
- **interior**: neither: a node in the middle of one layer class, where a same-coloured
  fabric shows nothing to find it by (a fold's corner lying on the fabric under it).

Also the share of truth nodes in each place. One-to-one matching, closest pairs first, as
the eval's F1 (topofold_perception.evaluate.matched_pairs). One line per (weights, type, place).
"""
import sys
from pathlib import Path

import cv2
import numpy as np

from topofold_perception.evaluate import matched_pairs
from topofold_perception.types import KEYPOINT_TYPES

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402

PLACES = ("outline", "layer_edge", "interior")


def edge_distance(labels: np.ndarray) -> np.ndarray:
    """Pixels' distance to the nearest place where ``labels`` changes between neighbours."""
    k = np.ones((3, 3), np.uint8)
    lab = labels.astype(np.uint8)
    edge = cv2.dilate(lab, k) != cv2.erode(lab, k)
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)


def place_of(u: float, v: float, outline: np.ndarray, layer: np.ndarray, px: float) -> str:
    r = int(np.clip(v, 0, outline.shape[0] - 1))
    c = int(np.clip(u, 0, outline.shape[1] - 1))
    if outline[r, c] <= px:
        return "outline"
    return "layer_edge" if layer[r, c] <= px else "interior"


def main() -> None:
    parser = network_outputs.parser()
    parser.add_argument("--edge-px", type=float, default=2.5)
    parser.add_argument("--radius", type=float, default=8.0)
    args = parser.parse_args()
    for w, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        hits = {(t, p): [0, 0] for t in KEYPOINT_TYPES for p in PLACES}
        for f, out in outputs:
            outline = edge_distance(f.layers > 0)
            layer = edge_distance(f.layers)
            for t in KEYPOINT_TYPES:
                truth = np.array([(k.u, k.v) for k in f.truth_keypoints() if k.type == t]
                                 ).reshape(-1, 2)
                pred = np.array([(k.u, k.v) for k in out.keypoints if k.type == t]
                                ).reshape(-1, 2)
                got = {j for _, j in matched_pairs(pred, truth, args.radius)}
                for j, (u, v) in enumerate(truth):
                    h = hits[(t, place_of(u, v, outline, layer, args.edge_px))]
                    h[0] += j in got
                    h[1] += 1
        for t in KEYPOINT_TYPES:
            total = sum(hits[(t, p)][1] for p in PLACES)
            for p in PLACES:
                found, n = hits[(t, p)]
                print(f"{w}  {t:6s}  {p:10s}  truth {n:5d} ({n / max(total, 1):5.1%})  "
                      f"recall@{args.radius:g}px {found / max(n, 1):.3f}")


if __name__ == "__main__":
    main()
