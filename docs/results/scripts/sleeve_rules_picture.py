"""Session 28's two sleeve rules on test frames, before (left of each pair) and after (right),
on the first look of each state whose sleeve count they change:
a sleeve leaving the image holds one node fewer (its cuff is out of view), and a lone sleeve
peak beside another run's armhole is a second peak on it.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/sleeve_rules_picture.py DATA OUT.png \
        [--weights DIR] [--frames KIND:SEED ...]

Each tile: the image with the network's layer image, our graph (white edges; red vertex,
cyan crease, yellow sleeve), the truth's visible sleeve nodes as blue rings and its hidden
ones as white rings (a cuff out of view has none), the count of sleeve nodes ours / truth.
"""
import argparse
from pathlib import Path

import cv2
import numpy as np

from topofold_perception.assembly import AssemblyConfig, assemble_output, draw_graph
from topofold_perception.data import read_frames
from topofold_perception.evaluate_graph import visible_counts
from topofold_perception.infer import Perceiver

SCALE = 2


def sleeve_count(ex) -> int:
    return sum(n.type == "sleeve" and n.visible for n in ex.graph.nodes) if ex.ok else -1


def tile(frame, out, cfg: AssemblyConfig, label: str) -> np.ndarray:
    ex = assemble_output(out, frame.camera, cfg)
    ours = sleeve_count(ex)
    truth = visible_counts(frame.truth)["sleeve"]
    text = f"{label}: sleeve {ours} / {truth}" if ex.ok else f"{label}: {ex.failure.reason}"
    img = draw_graph(frame.rgb, ex.graph, out.segmentation, scale=SCALE, label=text).copy()
    for n in frame.truth.nodes:
        if n.type == "sleeve" and n.pixel is not None:
            c = (int(n.pixel[0] * SCALE), int(n.pixel[1] * SCALE))
            cv2.circle(img, c, 7, (0, 0, 255) if n.visible else (255, 255, 255), 2)
    return img


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--weights", type=Path, default=None)
    p.add_argument("--frames", nargs="*", default=["fling:49", "fling:99", "fling:109",
                                                    "sleeve_across:119"])
    args = p.parse_args()
    want = [(k, int(s)) for k, s in (f.split(":") for f in args.frames)]
    perceiver = Perceiver.load(args.weights) if args.weights else Perceiver.load()
    before = AssemblyConfig(out_of_view_px=0.0, duplicate_root_px=0.0)
    after = AssemblyConfig()
    picked: dict[tuple[str, int], tuple] = {}
    for f in read_frames(args.data, "test"):
        key = (f.kind, f.seed)
        if key not in want or (key in picked and picked[key][2]):
            continue
        out = perceiver.run(f.rgb)
        counts = [sleeve_count(assemble_output(out, f.camera, c)) for c in (before, after)]
        if key not in picked or counts[0] != counts[1]:  # of a state's looks, one that changes
            picked[key] = (f, out, counts[0] != counts[1])
    write_sheet([(f, out) for f, out, _ in (picked[k] for k in want if k in picked)],
                before, after, args.out, f"none of {args.frames} in {args.data}'s test split")


def write_sheet(frames: list[tuple], before: AssemblyConfig, after: AssemblyConfig, out_png: Path,
                none_message: str) -> None:
    """A PNG of (frame, network output) pairs, before | after, two pairs to a row."""
    rows = [np.hstack([tile(f, out, before, f"{f.kind} {f.seed} before"),
                       tile(f, out, after, "after")]) for f, out in frames]
    if not rows:
        raise SystemExit(none_message)
    pairs = [np.hstack(rows[i:i + 2]) if i + 1 < len(rows)
             else np.hstack([rows[i], np.zeros_like(rows[i])]) for i in range(0, len(rows), 2)]
    cv2.imwrite(str(out_png), cv2.cvtColor(np.vstack(pairs), cv2.COLOR_RGB2BGR))
    print(f"{len(rows)} frames -> {out_png}")


if __name__ == "__main__":
    main()
