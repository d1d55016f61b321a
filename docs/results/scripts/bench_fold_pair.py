"""Two `bench fold` runs compared seed by seed (the rows each run left under its --out):

    PYTHONPATH=. .venv/bin/python docs/results/scripts/bench_fold_pair.py BASE_OUT OTHER_OUT \
        [--mode full] [--other-mode MODE] [--via inprocess]

(``--other-mode``: OTHER's rows folder when it differs, e.g. ``full+no_jacobian`` for a
``--jacobian none`` run.)

Over the seeds both runs have: folded jackets in each, the mean area ratio, on how many seeds
OTHER leaves less area than BASE, and the two-sided Wilcoxon signed-rank p of the area
differences (scipy). Each run's weights, as its rows recorded them, head the table."""
import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import wilcoxon


def rows(out: Path, via: str, mode: str) -> dict[int, dict]:
    folder = out / via / mode
    found = {int(p.stem.removeprefix("seed")): json.loads(p.read_text())
             for p in folder.glob("seed*.json")}
    if not found:
        raise SystemExit(f"no rows in {folder}: give the --out of a `bench fold` run "
                         f"(and its --mode / in process or --ros)")
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("other", type=Path)
    ap.add_argument("--mode", default="full")
    ap.add_argument("--other-mode", default="", help="OTHER's mode folder (default --mode)")
    ap.add_argument("--via", default="inprocess", choices=["inprocess", "ros"])
    args = ap.parse_args()
    a = rows(args.base, args.via, args.mode)
    b = rows(args.other, args.via, args.other_mode or args.mode)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise SystemExit("the two runs share no seed")
    area_a = np.array([a[s]["area_ratio"] for s in seeds])
    area_b = np.array([b[s]["area_ratio"] for s in seeds])
    for name, r in (("base", a), ("other", b)):
        first = r[seeds[0]]
        print(f"{name}: {args.base if name == 'base' else args.other} "
              f"(dynamics {first.get('dynamics_weights') or 'committed'}, "
              f"perception {first.get('perception_weights') or 'committed'})")
    print(f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)})")
    print(f"folded: base {sum(a[s]['success'] for s in seeds)}, "
          f"other {sum(b[s]['success'] for s in seeds)}")
    print(f"area mean: base {area_a.mean():.3f}, other {area_b.mean():.3f}")
    d = area_b - area_a
    less = int(np.sum(d < 0))
    p = wilcoxon(area_b, area_a).pvalue if np.any(d != 0) else 1.0
    print(f"other leaves less area on {less} of {len(seeds)} seeds, more on "
          f"{int(np.sum(d > 0))}; Wilcoxon signed-rank p = {p:.3g}")
    for s, x, y in zip(seeds, area_a, area_b, strict=True):
        print(f"  seed {s:3d}: {x:.3f} -> {y:.3f}")


if __name__ == "__main__":
    main()
