"""Which type of peak the keypoint network puts on each visible truth node, on a perception
dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/type_confusion.py DATA WEIGHTS... \
        [--split test] [--radius 8]

Per truth type, the share of its nodes whose nearest peak of each type lies within
``--radius`` px (a node can have peaks of several types near it), and the share with none
near: a crease found as a vertex is a type error, a crease with no peak near is a miss.
"""
import sys
from pathlib import Path

import numpy as np

from topofold_perception.types import KEYPOINT_TYPES

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402


def main() -> None:
    parser = network_outputs.parser()
    parser.add_argument("--radius", type=float, default=8.0)
    args = parser.parse_args()
    for w, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        near = {t: {p: 0 for p in (*KEYPOINT_TYPES, "none")} for t in KEYPOINT_TYPES}
        count = {t: 0 for t in KEYPOINT_TYPES}
        for f, out in outputs:
            peaks = {p: np.array([(k.u, k.v) for k in out.keypoints if k.type == p]
                                 ).reshape(-1, 2) for p in KEYPOINT_TYPES}
            for k in f.truth_keypoints():
                count[k.type] += 1
                hit = False
                for p, xy in peaks.items():
                    if len(xy) and np.hypot(*(xy - (k.u, k.v)).T).min() <= args.radius:
                        near[k.type][p] += 1
                        hit = True
                near[k.type]["none"] += not hit
        print(f"{w}: truth type -> share with a peak of each type within {args.radius:g} px")
        for t in KEYPOINT_TYPES:
            n = max(count[t], 1)
            cells = "  ".join(f"{p} {near[t][p] / n:5.3f}" for p in (*KEYPOINT_TYPES, "none"))
            print(f"  {t:6s} ({count[t]:5d})  {cells}")


if __name__ == "__main__":
    main()
