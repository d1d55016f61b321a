"""How far the truth's visible keypoints lie from an edge of the true layer image (any change
of layer class between neighbouring pixels, the garment's outline included), per node type:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/truth_edge_distance.py DATA [--split test]

A node further than the F1 radius from every edge has nothing in the label image to be found by
(the rendered image may still shade it). Needs no network: labels only.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recall_by_place import edge_distance  # noqa: E402

from topofold_perception.data import read_frames  # noqa: E402
from topofold_perception.types import KEYPOINT_TYPES  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("data", type=Path)
    parser.add_argument("--split", default="test")
    args = parser.parse_args()
    dist: dict[str, list[float]] = {t: [] for t in KEYPOINT_TYPES}
    n_frames = 0
    for f in read_frames(args.data, args.split):
        n_frames += 1
        edge = edge_distance(f.layers)
        h, w = edge.shape
        for k in f.truth_keypoints():
            r = int(np.clip(k.v, 0, h - 1))
            c = int(np.clip(k.u, 0, w - 1))
            dist[k.type].append(float(edge[r, c]))
    print(f"{args.data} {args.split}: {n_frames} frames, distance of visible truth nodes to the "
          f"nearest layer-image edge (px at {w})")
    print("type    nodes  p50   p75   p90   within_2.5px  within_4px  within_8px")
    for t in KEYPOINT_TYPES:
        d = np.asarray(dist[t])
        if d.size == 0:
            print(f"{t:6s}  {0:5d}  n/a")
            continue
        p50, p75, p90 = np.percentile(d, [50, 75, 90])
        print(f"{t:6s}  {d.size:5d}  {p50:4.1f}  {p75:4.1f}  {p90:4.1f}  "
              f"{(d <= 2.5).mean():12.3f}  {(d <= 4).mean():10.3f}  {(d <= 8).mean():10.3f}")


if __name__ == "__main__":
    main()
