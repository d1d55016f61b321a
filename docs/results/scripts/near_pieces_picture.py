"""Session 29's near-pieces rule on test frames, before (left of each pair) and after (right),
on the first look of each state that failed to assemble before and assembles after: body
pieces parted by the arm (background in the segmentation) or by a sleeve over pieces of two
layer classes are one region.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/near_pieces_picture.py DATA OUT.png \
        [--weights DIR] [--frames KIND:SEED ...]

Each tile as in ``sleeve_rules_picture.py``: the image with the network's layer image, our
graph (white edges; red vertex, cyan crease, yellow sleeve) or the failure's reason, the
truth's visible sleeve nodes as blue rings, the count of sleeve nodes ours / truth.
"""
import argparse
import sys
from pathlib import Path

from topofold_perception.assembly import AssemblyConfig, assemble_output
from topofold_perception.data import read_frames
from topofold_perception.infer import Perceiver

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sleeve_rules_picture import write_sheet  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--weights", type=Path, default=None)
    p.add_argument("--frames", nargs="*", default=["arm_in_view:9", "arm_in_view:29",
                                                    "arm_in_view:109", "sleeve_folded:129"])
    args = p.parse_args()
    want = [(k, int(s)) for k, s in (f.split(":") for f in args.frames)]
    perceiver = Perceiver.load(args.weights) if args.weights else Perceiver.load()
    before, after = AssemblyConfig(near_pieces_px=0.0), AssemblyConfig()
    picked: dict[tuple[str, int], tuple] = {}
    for f in read_frames(args.data, "test"):
        key = (f.kind, f.seed)
        if key not in want or key in picked:
            continue
        out = perceiver.run(f.rgb)
        if not assemble_output(out, f.camera, before).ok and \
                assemble_output(out, f.camera, after).ok:
            picked[key] = (f, out)
    write_sheet([picked[k] for k in want if k in picked], before, after, args.out,
                f"no frame of {args.frames} in {args.data}'s test split changes")

if __name__ == "__main__":
    main()
