"""What the perception diagnostics here share: the command line (a perception dataset, one or
more weight folders, a split) and the network's output on every frame of the split, one
weight folder at a time, on one torch thread."""
import argparse
from collections.abc import Iterator
from pathlib import Path

import torch

from topofold_perception.data import read_frames
from topofold_perception.infer import Perceiver


def parser(description: str | None = None) -> argparse.ArgumentParser:
    """``DATA WEIGHTS... [--split test]``; the script adds its own options."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("data", type=Path, help="a perception dataset")
    p.add_argument("weights", type=Path, nargs="+", help="folders with perception.pt")
    p.add_argument("--split", default="test")
    return p


def by_weights(data: Path, split: str, weights: list[Path]) -> Iterator[tuple[Path, Iterator]]:
    """(weight folder, an iterator of (frame, PerceptionOutput) over the split) per folder;
    the frames are read once."""
    torch.set_num_threads(1)
    frames = list(read_frames(data, split))
    for w in weights:
        perceiver = Perceiver.load(w)
        yield w, ((f, perceiver.run(f.rgb)) for f in frames)
