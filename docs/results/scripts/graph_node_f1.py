"""Keypoint F1 of the assembled graph's nodes (not the network's peaks) against the truth's
visible nodes, per type, at 4 and 8 px, with the sleeve runs' nodes evened out along the run
and without (``AssemblyConfig.even_sleeve_runs``), on the same network outputs:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/graph_node_f1.py DATA WEIGHTS... \
        [--split test]

One-to-one matching, closest pairs first, as the eval's F1
(topofold_perception.evaluate.matched_pairs). Frames whose extraction fails count their truth
nodes as missed.
"""
import sys
from pathlib import Path

import numpy as np

from msgs_json import NODE_TYPES
from topofold_perception.assembly import AssemblyConfig, assemble_output
from topofold_perception.evaluate import matched_pairs

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402


def main() -> None:
    args = network_outputs.parser().parse_args()
    variants = {"peaks' pixels": AssemblyConfig(even_sleeve_runs=False),
                "sleeve runs evened": AssemblyConfig(even_sleeve_runs=True)}
    radii = (4.0, 8.0)
    for w, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        report(w, args, variants, radii, outputs)


def report(w: Path, args, variants: dict[str, AssemblyConfig], radii: tuple[float, ...],
           outputs) -> None:
    tally = {(v, t, r): [0, 0, 0] for v in variants for t in NODE_TYPES for r in radii}
    for f, out in outputs:
        truth = {t: np.array([n.pixel for n in f.truth.nodes if n.type == t and n.visible
                              and n.pixel is not None]).reshape(-1, 2) for t in NODE_TYPES}
        for name, cfg in variants.items():
            ex = assemble_output(out, f.camera, cfg)
            nodes = ex.graph.nodes if ex.graph is not None else []
            for t in NODE_TYPES:
                ours = np.array([n.pixel for n in nodes if n.type == t and n.visible
                                 and n.pixel is not None]).reshape(-1, 2)
                for r in radii:
                    cell = tally[(name, t, r)]
                    cell[0] += len(matched_pairs(ours, truth[t], r))
                    cell[1] += len(ours)
                    cell[2] += len(truth[t])
    print(f"{w} on {args.data} {args.split}: graph nodes against visible truth nodes")
    print("variant              type    f1_4px  f1_8px")
    for name in variants:
        for t in NODE_TYPES:
            f1 = []
            for r in radii:
                tp, n_ours, n_truth = tally[(name, t, r)]
                f1.append(2 * tp / max(n_ours + n_truth, 1))
            print(f"{name:20s} {t:6s}  {f1[0]:6.3f}  {f1[1]:6.3f}")


if __name__ == "__main__":
    main()
