# Usage: .venv/bin/python docs/results/scripts/render_cue_edges.py DATASET_DIR [DATASET_DIR ...]
"""Layer edges in the image: per pair of occlusion-layer classes, the share of the pixels on
an internal boundary between them (both sides cloth) where the colour gradient (Sobel on each
channel, the largest, max over 3x3) is at least 40 (a step of ~10 grey levels), against the
same share inside layers (>= 4 px from any label boundary)."""
import glob
import sys

import cv2
import numpy as np

NAMES = ["bg", "sleeve", "body_0", "body_1", "body_2+"]
T = 40.0


def grad(rgb):
    g = np.zeros(rgb.shape[:2], np.float32)
    for c in range(3):
        ch = rgb[..., c].astype(np.float32)
        g = np.maximum(g, np.hypot(cv2.Sobel(ch, cv2.CV_32F, 1, 0),
                                   cv2.Sobel(ch, cv2.CV_32F, 0, 1)))
    return g


for folder in sys.argv[1:]:
    pair, inner = {}, []
    for f in sorted(glob.glob(f"{folder}/episodes/*.npz")):
        z = np.load(f)
        for rgb, lay in zip(z["rgb"], z["layers"], strict=True):
            g0 = grad(rgb)
            g = cv2.dilate(g0, np.ones((3, 3), np.uint8))
            for a, b, gv in ((lay[:, 1:], lay[:, :-1], g[:, 1:]), (lay[1:], lay[:-1], g[1:])):
                m = (a != b) & (a > 0) & (b > 0)
                for x, y, v in zip(a[m], b[m], gv[m], strict=True):
                    pair.setdefault(tuple(sorted((int(x), int(y)))), []).append(v)
            anyb = np.zeros(lay.shape, bool)
            anyb[:, 1:] |= lay[:, 1:] != lay[:, :-1]
            anyb[1:] |= lay[1:] != lay[:-1]
            far = cv2.distanceTransform((~anyb).astype(np.uint8), cv2.DIST_L2, 3) >= 4
            inner.append(g[(lay > 0) & far])
    inner = np.concatenate(inner)
    allb = np.concatenate([np.array(v) for v in pair.values()])
    print(f"{folder}: internal boundaries {np.mean(allb >= T):.2f} of {len(allb)} px show an "
          f"edge; inside layers {np.mean(inner >= T):.2f}")
    for k, v in sorted(pair.items()):
        share = np.mean(np.array(v) >= T)
        print(f"  {NAMES[k[0]]:>7}|{NAMES[k[1]]:<8} {len(v):6d} px  {share:.2f}")
