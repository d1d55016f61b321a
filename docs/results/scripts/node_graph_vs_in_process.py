"""Whether a run of the node graph (``./run fold``) is the in-process run of the same seed: the
commands (RobotAction) and corrected graphs in the run's bag against ``topofold.system``'s,
frame for frame, compared as decoded messages:

    ./run fold --seed 13 --runs-dir runs/check
    PYTHONPATH=. .venv/bin/python docs/results/scripts/node_graph_vs_in_process.py 13 \
        runs/check/latest [--mode full] [--max-folds 4]

Prints how many are equal and the first that is not.
"""
import argparse
from pathlib import Path

from topofold.foldrun import read_fold
from topofold.system import run_system


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("seed", type=int)
    p.add_argument("run", type=Path, help="the run folder of ./run fold")
    p.add_argument("--mode", default="full")
    p.add_argument("--max-folds", type=int, default=4)
    args = p.parse_args()
    log = read_fold(args.run / "bag")
    result, source = run_system(args.seed, args.mode, max_folds=args.max_folds, trace=True)
    actions, graphs = source.trace_actions, source.trace_graphs
    bad_a = [s for s in sorted(actions) if log.actions.get(s) != actions[s]]
    # the bag can lack the first graphs (sent before the recorder's subscription matched)
    missing = [s for s in sorted(graphs) if s not in log.graphs]
    bad_g = [s for s in sorted(graphs)
             if s in log.graphs and log.graphs[s].nodes != graphs[s].nodes]
    print(f"seed {args.seed} {args.mode}: in process area {result.area_ratio:.4f}, "
          f"{result.folds_used} folds; bag {len(log.actions)} commands, {len(log.graphs)} "
          f"graphs")
    print(f"commands equal: {len(actions) - len(bad_a)} of {len(actions)}; corrected graphs "
          f"equal: {len(graphs) - len(missing) - len(bad_g)} of {len(graphs) - len(missing)} "
          f"in the bag ({len(missing)} not recorded)")
    if bad_a or bad_g:
        first = min(bad_a + bad_g)
        print(f"first difference at {first * 1e-9:.3f} s of sim time:\n  in process "
              f"{actions.get(first)}\n  node graph {log.actions.get(first)}")


if __name__ == "__main__":
    main()
