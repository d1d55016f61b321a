"""How well `topofold calibrate robot` places the arm, and what a base that is off costs a fold.

    PYTHONPATH=. .venv/bin/python docs/results/scripts/robot_base_study.py accuracy
    PYTHONPATH=. .venv/bin/python docs/results/scripts/robot_base_study.py fold --seeds 0..4 \\
        --out runs/robot_base
    PYTHONPATH=. .venv/bin/python docs/results/scripts/robot_base_study.py touches \\
        --out runs/robot_base/touches.yaml     # then: ./run calibrate robot THAT --out ...
    PYTHONPATH=. .venv/bin/python docs/results/scripts/robot_base_study.py overlay \\
        --robot-base runs/robot_base/robot.yaml --out docs/robot_base_check.png

accuracy: the sim's own arm (PyBullet, its base moved off the bench's default) is driven onto
board corners by the controller's IK; the joint angles are read back from PyBullet, the touched
table points perturbed by a hand's placing error (sigma per axis in xy, and in z), and the base
fitted with the bench's nominal kinematics. Printed: the base's error and the largest error it
makes over the work area (the controller's workspace box on the table), median and p95 over
seeded trials, for several touch sets and placing errors; and the error the fit expects from
its own residuals (``BaseFit.expected_area_mm``, rms at the work area's worst point), with the
share of trials whose largest error is within twice it.

fold: the in-process fold (ground-truth graph, the sim's finite-difference Jacobian) of each
seed with the sim's arm moved, the controller told (a) the bench's default base, (b) the base
calibrated from 6 touches with 1 mm placing error, (c) the true base.

touches: the touches file of (b), as ``topofold calibrate touch`` writes it, for ``topofold
calibrate robot``.

overlay: the sim camera's frame of the moved arm over the table, with ``calibrate check
--joints``'s drawing of the arm by its kinematics at the bench's base (left) and at
``--robot-base`` (right), the arm's part of the frame enlarged. Printed per run and per
base: folded (the bench's trial success), area, and each grasp's miss: how far (horizontally)
the fingers closed from where the controller sent them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as p

from topofold_control.arm import DiffIK, PandaModel, Workspace
from topofold_control.base_calibration import Touch, fit_base
from topofold_sim import panda
from topofold_sim.scene import Arm

# The sim's arm, moved as a base set down by hand might be: 25 mm, 15 mm and 2 degrees off.
MOVED = panda.BasePose((0.025, -0.545, 0.0), (0.0, 0.0, panda.BASE_YAW_RAD + math.radians(2.0)))
BOARD_CORNERS = {  # table points of the touch sets (m): a 7x5 board's corners, laid twice
    "4 corners, one board place": [(-0.10, -0.10), (0.10, -0.10), (0.10, 0.02), (-0.10, 0.02)],
    "6 corners, two board places": [(-0.25, -0.15), (-0.05, -0.15), (-0.15, 0.0),
                                    (0.05, -0.15), (0.25, -0.15), (0.15, 0.0)],
    "9 points over the work area": [(x, y) for x in (-0.3, 0.0, 0.3) for y in (-0.2, -0.05,
                                                                              0.1)],
}


def reach(ik: DiffIK, target: np.ndarray, steps: int = 4000) -> np.ndarray:
    """Joint angles with the grasp point on ``target`` (the gripper pointing down)."""
    q = np.array(panda.HOME_Q_RAD, dtype=float)
    qd = np.zeros(panda.NUM_JOINTS)
    for _ in range(steps):
        err = target - ik.model.grasp_position(q)
        if np.linalg.norm(err) < 1e-7:
            break
        qd = ik.command(q, qd, np.clip(6.0 * err, -0.3, 0.3), 1 / 30).qd
        q = q + qd / 30
    return q


def sim_touches(base: panda.BasePose, points_xy: list[tuple[float, float]]
                ) -> tuple[list[Touch], float]:
    """Touches of the sim's arm standing at ``base``: q read back from PyBullet, the point
    PyBullet's grasp link is at; and the largest distance of that point from its target."""
    client = p.connect(p.DIRECT)
    try:
        arm = Arm(client, base=base)
        ik = DiffIK(PandaModel(base))
        touches, worst = [], 0.0
        for i, (x, y) in enumerate(points_xy):
            target = np.array([x, y, 0.0])
            arm.reset(reach(ik, target))
            q = np.array([p.getJointState(arm.body, j, physicsClientId=client)[0]
                          for j in range(panda.NUM_JOINTS)])
            at = np.asarray(p.getLinkState(arm.body, panda.GRASP_LINK,
                                           computeForwardKinematics=True,
                                           physicsClientId=client)[4])
            worst = max(worst, float(np.linalg.norm(at - target)))
            touches.append(Touch(q, at, f"p{i}"))  # where PyBullet's tool point is
        return touches, worst
    finally:
        p.disconnect(client)


def work_area_error_mm(fitted: panda.BasePose, true: panda.BasePose) -> float:
    ws = Workspace()
    area = np.array([(x, y, 0.0) for x in np.linspace(ws.lo[0], ws.hi[0], 5)
                     for y in np.linspace(ws.lo[1], ws.hi[1], 5)])
    # a point the controller commands at `area` (by the fitted base) lands here (true base)
    in_base = (area - fitted.translation) @ fitted.rotation()
    landed = in_base @ true.rotation().T + true.translation
    return float(np.max(np.linalg.norm(landed - area, axis=1))) * 1e3


def perturbed(touches: list[Touch], rng: np.random.Generator, sigma_xy_m: float,
              sigma_z_m: float) -> list[Touch]:
    out = []
    for t in touches:
        noise = rng.normal(0.0, 1.0, 3) * np.array([sigma_xy_m, sigma_xy_m, sigma_z_m])
        out.append(Touch(t.q_rad, t.point_m + noise, t.label))
    return out


def run_accuracy(args: argparse.Namespace) -> None:
    print(f"the sim's arm at {MOVED} (the bench's default {panda.BasePose()})")
    print(f"  nominal kinematics without calibrating: the work area is off by up to "
          f"{work_area_error_mm(panda.BasePose(), MOVED):.1f} mm")
    print(f"{'touch set':<30} {'sigma xy/z mm':>13} {'dof':>3} {'base mm p50/p95':>16} "
          f"{'yaw deg p95':>11} {'work area mm p50/p95':>21} {'rms mm p50':>10} "
          f"{'expected mm p50':>15} {'within 2x expected':>18}")
    for name, points in BOARD_CORNERS.items():
        touches, worst = sim_touches(MOVED, points)
        exact = fit_base(touches, 4)
        print(f"{name:<30} (IK within {worst * 1e3:.2f} mm of the targets; no noise: base "
              f"error {np.linalg.norm(exact.base.translation - MOVED.translation) * 1e3:.1e} mm)")
        for sigma_xy, sigma_z in ((0.5e-3, 0.5e-3), (1e-3, 1e-3), (2e-3, 1e-3)):
            for dof in (4, 6):
                rng = np.random.default_rng(0)
                base_mm, yaw_deg, area_mm, rms, expected = [], [], [], [], []
                for _ in range(args.trials):
                    fit = fit_base(perturbed(touches, rng, sigma_xy, sigma_z), dof)
                    base_mm.append(np.linalg.norm(fit.base.translation - MOVED.translation) * 1e3)
                    yaw_deg.append(abs(math.degrees(fit.base.rpy_rad[2] - MOVED.rpy_rad[2])))
                    area_mm.append(work_area_error_mm(fit.base, MOVED))
                    rms.append(fit.rms_mm)
                    expected.append(fit.expected_area_mm)
                q = lambda a, pct: float(np.percentile(a, pct))  # noqa: E731
                print(f"{'':<30} {sigma_xy * 1e3:>6.1f}/{sigma_z * 1e3:<6.1f} {dof:>3} "
                      f"{q(base_mm, 50):>7.2f}/{q(base_mm, 95):<8.2f} {q(yaw_deg, 95):>11.3f} "
                      f"{q(area_mm, 50):>10.2f}/{q(area_mm, 95):<10.2f} {q(rms, 50):>10.2f} "
                      f"{q(expected, 50):>15.2f} "
                      f"{np.mean(np.array(area_mm) <= 2 * np.array(expected)):>18.0%}")


def parse_seeds(text: str) -> list[int]:
    if ".." in text:
        a, b = text.split("..")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def run_fold_study(args: argparse.Namespace) -> None:
    from topofold.foldrun import trial_success
    from topofold.inprocess import run_fold
    from topofold_control.controller import ControllerConfig
    from topofold_sim.scene import SimConfig
    from topofold_sim.session import SessionConfig

    calibrated = fit_base(calibration_touches(), 4).base
    print(f"calibrated from 6 touches (1 mm): {calibrated}; work area off by "
          f"{work_area_error_mm(calibrated, MOVED):.2f} mm (uncalibrated "
          f"{work_area_error_mm(panda.BasePose(), MOVED):.1f} mm)", flush=True)
    bases = {"default base (not calibrated)": panda.BasePose(), "calibrated": calibrated,
             "true base": MOVED}
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    session_cfg = SessionConfig(sim=SimConfig(robot_base=MOVED))
    for seed in parse_seeds(args.seeds):
        for name, base in bases.items():
            t0 = time.monotonic()
            misses: list[float] = []
            last = ["extract"]

            def on_tick(session, ctrl, misses=misses, last=last) -> None:
                # the grasp closed: where the fingers are (the sim's truth) against where the
                # controller sent them (its goal, in the table frame by its base)
                if ctrl.stage == "lift" and last[0] == "approach":
                    arm = session.bench.arm
                    at = p.getLinkState(arm.body, panda.GRASP_LINK,
                                        computeForwardKinematics=True,
                                        physicsClientId=arm.client)[4]
                    goal = ctrl._waypoints[-1]
                    misses.append(float(np.linalg.norm(np.asarray(at)[:2] - goal[:2])))
                last[0] = ctrl.stage

            r = run_fold(seed, "sim_fd", session_cfg=session_cfg,
                         controller_cfg=ControllerConfig(robot_base=base), on_tick=on_tick)
            errors = [f.truth_error_m for f in r.folds if math.isfinite(f.truth_error_m)]
            row = {"seed": seed, "controller_base": name,
                   "success": trial_success(r.done, r.area_ratio, r.folds_used, r.on_table),
                   "done": r.done,
                   "area_ratio": r.area_ratio, "folds": len(r.folds),
                   "released": sum(f.released for f in r.folds),
                   "truth_error_m_median": float(np.median(errors)) if errors else None,
                   "grasp_miss_m": misses,
                   "wall_s": time.monotonic() - t0, "message": r.message}
            rows.append(row)
            print(json.dumps(row), flush=True)
            (args.out / "rows.json").write_text(json.dumps(rows, indent=1))
    print(f"{'controller base':<32} {'folded':>7} {'area mean':>9} {'released/folds':>14} "
          f"{'truth error median mm':>21} {'grasp miss mm p50/max':>21}")
    for name in bases:
        mine = [r for r in rows if r["controller_base"] == name]
        errs = [r["truth_error_m_median"] for r in mine if r["truth_error_m_median"] is not None]
        miss = [m for r in mine for m in r["grasp_miss_m"]] or [float("nan")]
        print(f"{name:<32} {sum(bool(r['success']) for r in mine):>4}/{len(mine):<2} "
              f"{np.mean([r['area_ratio'] for r in mine]):>9.3f} "
              f"{sum(r['released'] for r in mine):>7}/{sum(r['folds'] for r in mine):<6} "
              f"{np.median(errs) * 1e3 if errs else float('nan'):>21.1f} "
              f"{np.median(miss) * 1e3:>10.1f}/{np.max(miss) * 1e3:<10.1f}")


def calibration_touches() -> list[Touch]:
    """The 6 touches of the fold study's calibration: two board places, 1 mm placing error."""
    touches, _ = sim_touches(MOVED, BOARD_CORNERS["6 corners, two board places"])
    return perturbed(touches, np.random.default_rng(1), 1e-3, 1e-3)


def run_touches(args: argparse.Namespace) -> None:
    from topofold_control.base_calibration import touches_to_yaml

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(touches_to_yaml(calibration_touches(),
                                        made_by="docs/results/scripts/robot_base_study.py",
                                        true_base={"xyz_m": list(MOVED.xyz_m),
                                                   "rpy_rad": list(MOVED.rpy_rad)}))
    print(f"-> {args.out}")


def run_overlay(args: argparse.Namespace) -> None:
    import cv2

    from topofold_perception.bridge import load_calibration
    from topofold_perception.calibrate import draw_table_check
    from topofold_sim.scene import Bench, SimConfig

    q = np.array([0.063, 0.467, 0.036, -2.208, -0.036, 2.675, 0.785])  # grasp 6 cm over (-5, 0)
    with Bench(SimConfig(robot_base=MOVED)) as bench:
        bench.arm.reset(q)
        rgb = bench.render_background().rgb
    camera = load_calibration(Path(__file__).resolve().parents[3]
                              / "ros_ws/config/sim_camera.yaml")
    panels = []
    for base in (panda.BasePose(), panda.load_base_pose(args.robot_base)):
        drawn = draw_table_check(rgb, camera, skeleton_m=PandaModel(base).skeleton(q))
        crop = drawn[64:256, 40:200]  # the arm's part of the frame (it reaches in from below)
        panels.append(cv2.resize(crop, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST))
    gap = np.full((panels[0].shape[0], 12, 3), 255, np.uint8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.hstack([panels[0], gap, panels[1]]),
                                            cv2.COLOR_RGB2BGR))
    print(f"-> {args.out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    a = sub.add_parser("accuracy")
    a.add_argument("--trials", type=int, default=300)
    f = sub.add_parser("fold")
    f.add_argument("--seeds", default="0..4")
    f.add_argument("--out", type=Path, default=Path("runs/robot_base"))
    t = sub.add_parser("touches")
    t.add_argument("--out", type=Path, default=Path("runs/robot_base/touches.yaml"))
    o = sub.add_parser("overlay")
    o.add_argument("--robot-base", type=Path, required=True)
    o.add_argument("--out", type=Path, default=Path("docs/robot_base_check.png"))
    args = parser.parse_args(argv)
    {"accuracy": run_accuracy, "fold": run_fold_study, "touches": run_touches,
     "overlay": run_overlay}[args.what](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
