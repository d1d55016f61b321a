"""The open-loop rollout error against training episodes (docs/dynamics_data_scaling.png).

    PYTHONPATH=. .venv/bin/python docs/results/scripts/data_scaling.py

The points are the measurements of docs/results/dynamics.md (sessions 22-23: the committed
recipe on folds4's train split, then with folds5's and folds6's added, each evaluated on folds4's
test split with `eval dynamics`), copied here; the curves are the two fits that page describes:
session 22's power law through the first two points, and error = E + c N^-b through all three."""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

EPISODES = np.array([123.0, 244.0, 378.0])
ROLLOUT_MM = np.array([22.25, 19.91, 19.37])  # mean over the 94 test folds
SLEEVE_MM = np.array([20.4, 17.9, 17.3])
BODY_MM = np.array([31.9, 30.6, 30.3])
GOAL_MM = 15.0


def floor_fit(n: np.ndarray, e: np.ndarray) -> tuple[float, float, float]:
    """E, c, b of e = E + c n^-b through three points."""
    ratio = (e[0] - e[1]) / (e[1] - e[2])

    def gap(b: float) -> float:
        return (n[0] ** -b - n[1] ** -b) / (n[1] ** -b - n[2] ** -b) - ratio
    b = brentq(gap, 1e-3, 20.0)
    c = (e[0] - e[1]) / (n[0] ** -b - n[1] ** -b)
    return float(e[0] - c * n[0] ** -b), float(c), float(b)


def main() -> None:
    n = np.geomspace(100, 3000, 200)
    slope = np.log(ROLLOUT_MM[1] / ROLLOUT_MM[0]) / np.log(EPISODES[1] / EPISODES[0])
    floor, c, b = floor_fit(EPISODES, ROLLOUT_MM)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(EPISODES, ROLLOUT_MM, "ko-", label="all folds (measured)")
    ax.plot(EPISODES, SLEEVE_MM, "s--", color="tab:blue", label="sleeve folds (measured)")
    ax.plot(EPISODES, BODY_MM, "^--", color="tab:red", label="body folds (measured)")
    ax.plot(n, ROLLOUT_MM[0] * (n / EPISODES[0]) ** slope, ":", color="grey",
            label=f"power law through the first two (N^{slope:.2f})")
    ax.plot(n, floor + c * n ** -b, "-", color="tab:green", alpha=0.6,
            label=f"E + c N^-b through all three (E = {floor:.1f} mm)")
    ax.axhline(GOAL_MM, color="k", lw=0.8)
    ax.text(110, GOAL_MM - 1.2, "goal 15 mm", fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("training episodes (committed recipe)")
    ax.set_ylabel("open-loop rollout error, mean (mm)")
    ax.set_ylim(10, 34)
    ax.set_title("f_forward: rollout error on folds4's test split against training data",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    out = Path(__file__).parents[2] / "dynamics_data_scaling.png"
    fig.savefig(out, dpi=110)
    print(f"slope {slope:.3f}, floor fit E={floor:.2f} c={c:.1f} b={b:.2f} -> {out}")


if __name__ == "__main__":
    main()
