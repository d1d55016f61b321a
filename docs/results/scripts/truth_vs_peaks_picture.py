"""Frames with visible crease nodes, zoomed 3x: the truth's visible nodes (rings) and the
network's decoded peaks (crosses); vertex green, crease red, sleeve blue.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/truth_vs_peaks_picture.py DATA OUT.png \
        [--weights DIR] [--split val] [--frames 6]
"""
import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from topofold_perception.infer import Perceiver

COLOURS = {"vertex": (0, 255, 0), "crease": (255, 0, 0), "sleeve": (0, 128, 255)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("data", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--split", default="val")
    parser.add_argument("--frames", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(1)
    perceiver = Perceiver.load(args.weights)
    zoom, cell = 3, 420
    tiles = []
    for ep in sorted((args.data / "episodes").glob("*.json")):
        meta = json.loads(ep.read_text())
        with np.load(ep.with_suffix(".npz")) as z:
            rgb_all, layers_all = z["rgb"], z["layers"]
        for i, f in enumerate(meta["frames"]):
            nodes = [n for n in f["truth"]["nodes"] if n["visible"] and n.get("pixel")]
            if f["split"] != args.split or not any(n["type"] == "crease" for n in nodes):
                continue
            out = perceiver.run(rgb_all[i])
            big = cv2.resize(rgb_all[i], None, fx=zoom, fy=zoom,
                             interpolation=cv2.INTER_NEAREST)
            for n in nodes:
                u, v = n["pixel"]
                cv2.circle(big, (int(u * zoom), int(v * zoom)), 7, COLOURS[n["type"]], 2)
            for k in out.keypoints:
                cv2.drawMarker(big, (int(k.u * zoom), int(k.v * zoom)), COLOURS[k.type],
                               cv2.MARKER_CROSS, 10, 2)
            ys, xs = np.nonzero(layers_all[i] > 0)
            x0, y0 = max(0, xs.min() * zoom - 30), max(0, ys.min() * zoom - 30)
            tile = big[y0:y0 + cell, x0:x0 + cell]
            tile = cv2.copyMakeBorder(tile, 0, cell - tile.shape[0], 0, cell - tile.shape[1],
                                      cv2.BORDER_CONSTANT)
            cv2.putText(tile, f"seed {meta['seed']} {f['kind']}", (6, 16),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
            if len(tiles) >= args.frames:
                break
        if len(tiles) >= args.frames:
            break
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 3)
    sheet = np.concatenate([np.concatenate(tiles[k:k + 3], 1) for k in range(0, len(tiles), 3)])
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


if __name__ == "__main__":
    main()
