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

import topofold.system as system
from topofold.foldrun import read_fold


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("seed", type=int)
    p.add_argument("run", type=Path, help="the run folder of ./run fold")
    p.add_argument("--mode", default="full")
    p.add_argument("--max-folds", type=int, default=4)
    args = p.parse_args()
    log = read_fold(args.run / "bag")
    actions, graphs = {}, {}
    frame, after_tick = system.SystemSource.frame, system.SystemSource.after_tick

    def traced_frame(self, session, obs, ctrl):
        graph, jac = frame(self, session, obs, ctrl)
        if graph is not None:
            graphs[obs.stamp_ns] = graph
        return graph, jac

    def traced_after_tick(self, out) -> None:
        actions[out.action.stamp_ns] = system._wire(out.action)
        after_tick(self, out)

    system.SystemSource.frame, system.SystemSource.after_tick = traced_frame, traced_after_tick
    result, _ = system.run_system(args.seed, args.mode, max_folds=args.max_folds)
    bad_a = [s for s in sorted(actions) if log.actions.get(s) != actions[s]]
    bad_g = [s for s in sorted(graphs)
             if s not in log.graphs or log.graphs[s].nodes != graphs[s].nodes]
    print(f"seed {args.seed} {args.mode}: in process area {result.area_ratio:.4f}, "
          f"{result.folds_used} folds; bag {len(log.actions)} commands, {len(log.graphs)} "
          f"graphs")
    print(f"commands equal: {len(actions) - len(bad_a)} of {len(actions)}; corrected graphs "
          f"equal: {len(graphs) - len(bad_g)} of {len(graphs)}")
    if bad_a or bad_g:
        first = min(bad_a + bad_g)
        print(f"first difference at {first * 1e-9:.3f} s of sim time:\n  in process "
              f"{actions.get(first)}\n  node graph {log.actions.get(first)}")


if __name__ == "__main__":
    main()
