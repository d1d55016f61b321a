"""The tracker over whole scripted folds (the eval's tracking folds, default render), seeded
from the truth and from our assembly of the committed network's output, for tracker configs:

    PYTHONPATH=. .venv/bin/python docs/results/scripts/tracker_reacquire.py SEEDS \
        [--cache DIR] [--weights DIR] [SPEC ...]

SEEDS: comma-separated fling seeds (e.g. 90000,90001). SPEC: TrackerConfig fields as Python
keywords, e.g. "max_reacquire_px=10"; none: the current defaults. ``--cache DIR`` keeps each
seed's rendered ticks in DIR/ticks_SEED.pkl (~215 MB a seed) and reads them on the next run.
Per seeding and config: mean / p50 / p95 pixel error of truth-visible nodes the tracker calls
visible, the share of such node-frames within 3 px of all truth-visible ones (good), the share
of visible tracks 3 px or more off or on a hidden node (bad), kept visible and covered, as
``eval perception``'s tracking table counts them. About a minute of sim per seed uncached."""
import argparse
import pickle
from pathlib import Path

import numpy as np

from topofold_perception.assembly import assemble_output
from topofold_perception.evaluate_graph import TrackingStats, sim_frames, track_episode
from topofold_perception.infer import Perceiver
from topofold_perception.tracker import TrackerConfig
from topofold_perception.types import CameraModel
from topofold_sim.scenarios import FlingConfig
from topofold_sim.session import SessionConfig, SimSession


def ticks_of(seed: int, cache: Path | None, session_box: list) -> list:
    path = cache / f"ticks_{seed}.pkl" if cache else None
    if path and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    if not session_box:
        session_box.append(SimSession(SessionConfig(fling=FlingConfig(render_cues=False))))
    ticks: list = []
    sim_frames(seed, session_box[0], on_tick=ticks.append)
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            pickle.dump(ticks, fh)
    return ticks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seeds")
    ap.add_argument("specs", nargs="*")
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--weights", type=Path)
    args = ap.parse_intermixed_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    configs = {spec or "defaults": TrackerConfig(**eval(f"dict({spec})"))
               for spec in (args.specs or [""])}
    camera = CameraModel.from_sim(SessionConfig().sim.camera)
    perceiver = Perceiver.load(args.weights, threads=1)
    stats = {(m, c): TrackingStats(errors_px=[]) for m in ("truth", "ours") for c in configs}
    bad = {k: [0, 0] for k in stats}  # visible tracks 3 px+ off or on a hidden node, visible
    session_box: list = []
    for seed in seeds:
        ticks = ticks_of(seed, args.cache, session_box)
        outputs = {}

        def extract(f, outputs=outputs):  # one extraction per seeding frame
            if id(f) not in outputs:
                outputs[id(f)] = assemble_output(perceiver.run(f.rgb), camera,
                                                 stamp_ns=f.truth.stamp_ns)
            return outputs[id(f)]

        for name, cfg in configs.items():
            for method in ("truth", "ours"):
                s = track_episode(ticks, camera, cfg,
                                  extract=extract if method == "ours" else None)
                e = np.asarray(s.errors_px)
                print(f"seed {seed} {method:5s} {name}: mean {e.mean():.2f} p95 "
                      f"{np.percentile(e, 95):.1f} px, kept visible "
                      f"{s.kept_visible / max(1, s.truth_visible):.3f}", flush=True)
                bad[(method, name)][0] += int((e >= 3).sum()) + s.tracked_on_hidden
                bad[(method, name)][1] += len(e) + s.tracked_on_hidden
                stats[(method, name)].merge(s)
    for s in session_box:
        s.close()
    print(f"\n{len(seeds)} folds ({args.seeds}):")
    print("| seeds | config | mean / p50 / p95 px | good | bad | kept visible | covered |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (method, name), s in stats.items():
        e = np.asarray(s.errors_px)
        good = (e < 3).sum() / max(1, s.truth_visible)
        b, v = bad[(method, name)]
        print(f"| {method} | {name} | {e.mean():.2f} / {np.median(e):.2f} / "
              f"{np.percentile(e, 95):.1f} | {good:.3f} | {b / max(1, v):.3f} | "
              f"{s.kept_visible / max(1, s.truth_visible):.3f} | "
              f"{s.covered / max(1, s.truth_nodes_visible):.3f} |")


if __name__ == "__main__":
    main()
