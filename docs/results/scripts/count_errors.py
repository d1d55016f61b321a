"""Which node type's count keeps an extracted graph from the truth's structure, on a perception
dataset's split:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/count_errors.py DATA WEIGHTS... \
        [--split test] [--set FIELD=VALUE ...]

(``--set``: AssemblyConfig fields, e.g. ``--set even_sleeve_runs=false``.)

Per type, the share of frames whose assembled graph has that type's visible node count equal
to the truth's, and the signed count error's distribution; then how many frames have every
type right (the eval's counts_equal), how many of those are exact graphs (counts and
connectivity, the eval's extraction success), and how many miss on one type only (which one).
"""
import dataclasses
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from msgs_json import NODE_TYPES
from topofold_perception.assembly import AssemblyConfig, assemble_output
from topofold_perception.evaluate_graph import compare, visible_counts

sys.path.insert(0, str(Path(__file__).resolve().parent))
import network_outputs  # noqa: E402


def main() -> None:
    parser = network_outputs.parser()
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE")
    args = parser.parse_args()
    fields = {f.name: f.type for f in dataclasses.fields(AssemblyConfig)}
    overrides = {}
    for item in args.set:
        name, _, value = item.partition("=")
        kind = fields[name]
        overrides[name] = (value.lower() in ("1", "true", "yes") if kind in (bool, "bool")
                           else float(value) if kind in (float, "float") else int(value))
    cfg = AssemblyConfig(**overrides)
    for w, outputs in network_outputs.by_weights(args.data, args.split, args.weights):
        err: dict[str, list[int]] = {t: [] for t in NODE_TYPES}
        only = Counter()
        failed = counts_all = exact = n_frames = 0
        for f, out in outputs:
            n_frames += 1
            ex = assemble_output(out, f.camera, cfg)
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
            counts_all += not wrong
            exact += compare(ex, f.truth).success
        print(f"{w} ({overrides or 'default assembly'}): {n_frames} frames, {failed} failed "
              f"extractions, {counts_all} with every count right, {exact} exact graphs")
        for t in NODE_TYPES:
            e = np.asarray(err[t])
            print(f"  {t:6s} count equal {np.mean(e == 0):.3f}  under {np.mean(e < 0):.3f}  "
                  f"over {np.mean(e > 0):.3f}  mean |error| {np.abs(e).mean():.2f}")
        print("  types wrong per frame: " + ", ".join(f"{k} {v}" for k, v in only.most_common()))


if __name__ == "__main__":
    main()
