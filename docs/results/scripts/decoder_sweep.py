"""One node type's peak decoder beyond the tuner's grid, the other types as committed:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/decoder_sweep.py DATA WEIGHTS \
        [--split val] [--type vertex] [--thresholds 0.5,0.6,0.7,0.8] [--k-h 0.3,0.5,0.8,1.2,2]

Per (threshold, k_h): the frames whose assembled graph has the truth's structure (the eval's
extraction success), the frames whose count of that type is right, and that type's F1@8px.
The committed setting is starred. The network runs once per frame (one torch thread).
"""
import itertools
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from topofold_perception.assembly import assemble
from topofold_perception.evaluate_graph import compare
from topofold_perception.infer import Perceiver, decode_keypoints
from topofold_perception.train import KEYPOINT_TYPES, _type_f1, truth_by_type

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402


def main() -> None:
    parser = network_outputs.parser()
    parser.add_argument("--type", dest="kind", default="vertex", choices=KEYPOINT_TYPES)
    parser.add_argument("--thresholds", default="0.5,0.6,0.7,0.8")
    parser.add_argument("--k-h", default="0.3,0.5,0.8,1.2,2.0")
    args = parser.parse_args()
    for w, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        pairs = list(outputs)
        base = Perceiver.load(w).peaks_by_type
        truths = [truth_by_type(np.array([(k.u, k.v, KEYPOINT_TYPES.index(k.type))
                                          for k in f.truth_keypoints()]).reshape(-1, 3))
                  for f, _ in pairs]
        print(f"{w} ({args.split}, {len(pairs)} frames), {args.kind}; committed "
              f"{base[args.kind]}")
        print(f"{'thr':>5} {'k_h':>5} {'exact':>6} {'count_eq':>8} {'f1_8px':>7}")
        for t, k in itertools.product(map(float, args.thresholds.split(",")),
                                      map(float, args.k_h.split(","))):
            cfg = replace(base[args.kind], threshold=t, k_h=k)
            exact = count = 0
            points = []
            for (f, out), truth in zip(pairs, truths, strict=True):
                kps = decode_keypoints(out.heatmaps, out.heatmap_placement,
                                       {**base, args.kind: cfg})
                points.append([(p.u, p.v) for p in kps if p.type == args.kind])
                ex = assemble(list(kps), out.segmentation, f.camera)
                exact += compare(ex, f.truth).success
                if ex.graph is not None:
                    count += sum(n.visible and n.type == args.kind
                                 for n in ex.graph.nodes) == len(truth[args.kind])
            star = " *" if cfg == base[args.kind] else ""
            print(f"{t:5.2f} {k:5.2f} {exact:6d} {count:8d} "
                  f"{_type_f1(args.kind, points, truths):7.4f}{star}", flush=True)


if __name__ == "__main__":
    main()
