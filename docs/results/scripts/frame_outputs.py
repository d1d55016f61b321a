"""The dynamics pipeline's outputs on seeded frames, to compare two versions of the code:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/frame_outputs.py dump OUT.npz
    PYTHONPATH=. .venv/bin/python docs/results/scripts/frame_outputs.py compare A.npz B.npz

``dump`` runs ``DynamicsPipeline.frame`` with the committed weights on the bench's synthetic
graphs of 16, 32, 64 and 128 nodes, 30 frames each (seeded tracks with 20 % of the nodes
hidden; the gripper holds a node from frame 5 on), and saves per frame the corrected and
predicted positions, the corrected d_ij and the Jacobian. ``compare`` prints, per quantity,
how many arrays differ at all and the largest absolute and relative difference. Run ``dump``
in a worktree of the old commit (``git worktree add /tmp/old COMMIT``, then ``cd /tmp/old &&
PYTHONPATH=/tmp/old /path/to/.venv/bin/python ...``) and at HEAD. A few seconds.
"""

# topofold before numpy: importing it pins the BLAS kernels (topofold/repro.py)
import argparse  # noqa: I001
from collections import defaultdict
from pathlib import Path

import topofold  # noqa: F401
import numpy as np
import torch

QUANTITIES = {"c": "corrected positions", "p": "predicted positions", "d": "corrected d_ij",
              "j": "Jacobian"}


def dump(out: Path) -> None:
    from msgs_json import NodeTrack, NodeTracks, RobotAction
    from topofold_dynamics.bench import _models, synthetic_graph
    from topofold_dynamics.cli import WEIGHTS_DIR
    from topofold_dynamics.pipeline import DynamicsPipeline

    torch.set_num_threads(1)
    forward, feedback, which = _models(WEIGHTS_DIR)
    arrays = {}
    for n in (16, 32, 64, 128):
        graph = synthetic_graph(n, seed=n)
        pipe = DynamicsPipeline(forward, feedback)
        pipe.on_observed(graph)
        grasp = n - 3
        base = np.array([nd.p for nd in graph.nodes])
        rng = np.random.default_rng(n)
        for f in range(30):
            if f >= 5:
                pipe.on_action(RobotAction(
                    stamp_ns=f, frame_id="table", seq=f, gripper=1, grasped_node=grasp,
                    p_robot=tuple(base[grasp] + [-0.001 * f, 0.0, 0.002 * f])))
            vis = rng.random(n) > 0.2
            tracks = NodeTracks(stamp_ns=f, frame_id="table", seq=f, graph_seq=0, tracks=tuple(
                NodeTrack(node_id=i, pixel=(0.0, 0.0), visible=bool(vis[i]), confidence=1.0,
                          p=tuple(base[i] + rng.normal(0, 0.001, 3) * [1, 1, 0]))
                for i in range(n)))
            r = pipe.frame(tracks, stamp_ns=f)
            arrays[f"{n}_{f}_c"] = np.array([nd.p for nd in r.corrected.nodes])
            arrays[f"{n}_{f}_p"] = np.array([nd.p for nd in r.predicted.nodes])
            arrays[f"{n}_{f}_d"] = np.array([e.d_ij for e in r.corrected.edges])
            if r.jacobian is not None:
                arrays[f"{n}_{f}_j"] = np.array(r.jacobian.jacobian)
    np.savez(out, **arrays)
    print(f"{len(arrays)} arrays ({which}) -> {out}")


def compare(a_path: Path, b_path: Path) -> None:
    a, b = np.load(a_path), np.load(b_path)
    if set(a.files) != set(b.files):
        raise SystemExit(f"the dumps hold different frames ({len(a.files)} against "
                         f"{len(b.files)} arrays): dump both with this script's same version")
    count, differ = defaultdict(int), defaultdict(int)
    abs_max, rel_max = defaultdict(float), defaultdict(float)
    for k in a.files:
        q = k.rsplit("_", 1)[1]
        diff = float(np.abs(a[k] - b[k]).max())
        count[q] += 1
        differ[q] += int(not np.array_equal(a[k], b[k]))
        abs_max[q] = max(abs_max[q], diff)
        rel_max[q] = max(rel_max[q], diff / max(float(np.abs(a[k]).max()), 1e-12))
    print(f"{'quantity':22s} {'arrays':>6s} {'differ':>6s} {'max_abs':>10s} {'max_rel':>10s}")
    for q, name in QUANTITIES.items():
        print(f"{name:22s} {count[q]:6d} {differ[q]:6d} {abs_max[q]:10.3g} {rel_max[q]:10.3g}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("dump").add_argument("out", type=Path)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args()
    if args.command == "dump":
        dump(args.out)
    else:
        compare(args.a, args.b)


if __name__ == "__main__":
    main()
