"""Which node type's count keeps an extracted graph from the truth's structure, on a perception
dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/count_errors.py DATA WEIGHTS... \
        [--split test]

Per type, the share of frames whose assembled graph has that type's visible node count equal
to the truth's, and the signed count error's distribution; then how many frames have every
type right (the eval's counts_equal) and how many miss on one type only (which one).
"""
import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from msgs_json import NODE_TYPES
from topofold_perception.data import read_frames
from topofold_perception.evaluate_graph import METHODS, visible_counts
from topofold_perception.infer import Perceiver


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("data", type=Path)
    parser.add_argument("weights", type=Path, nargs="+")
    parser.add_argument("--split", default="test")
    args = parser.parse_args()
    torch.set_num_threads(1)
    frames = list(read_frames(args.data, args.split))
    extract = METHODS["assembly (ours)"]
    for w in args.weights:
        perceiver = Perceiver.load(w)
        err: dict[str, list[int]] = {t: [] for t in NODE_TYPES}
        only = Counter()
        failed = 0
        for f in frames:
            ex = extract(perceiver.run(f.rgb), f)
            if ex.graph is None:
                failed += 1
                continue
            counts = Counter(n.type for n in ex.graph.nodes if n.visible)
            truth = visible_counts(f.truth)
            wrong = []
            for t in NODE_TYPES:
                err[t].append(counts.get(t, 0) - truth[t])
                if counts.get(t, 0) != truth[t]:
                    wrong.append(t)
            only["+".join(wrong) or "none"] += 1
        print(f"{w}: {len(frames)} frames, {failed} failed extractions")
        for t in NODE_TYPES:
            e = np.asarray(err[t])
            print(f"  {t:6s} count equal {np.mean(e == 0):.3f}  under {np.mean(e < 0):.3f}  "
                  f"over {np.mean(e > 0):.3f}  mean |error| {np.abs(e).mean():.2f}")
        print("  types wrong per frame: " + ", ".join(f"{k} {v}" for k, v in only.most_common()))


if __name__ == "__main__":
    main()
