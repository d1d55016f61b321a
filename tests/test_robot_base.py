"""Where the arm stands: the base pose setting, `topofold calibrate touch | robot`, and the sim,
the controller and the main job following a base other than the bench's."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import yaml

from topofold.cli import main as topofold_main
from topofold_control.arm import PandaModel
from topofold_control.base_calibration import (
    BaseCalibrationError,
    Touch,
    fit_base,
    load_touches,
    panda_joint_angles,
    touches_to_yaml,
)
from topofold_sim import panda
from topofold_sim.errors import SimError
from topofold_sim.scene import Arm

HELPERS = Path(__file__).parent / "helpers"
sys.path.insert(0, str(HELPERS))
from topic_publisher import JOINT_Q  # noqa: E402

# A base set down by hand: 25 mm and 15 mm off, turned 2 degrees.
MOVED = panda.BasePose((0.025, -0.545, 0.003), (0.0, 0.0, panda.BASE_YAW_RAD + math.radians(2)))
POSTURE = np.array([0.0, 0.2, 0.0, -2.0, 0.0, 2.2, math.pi / 4])


def _sim_touches(base: panda.BasePose, count: int = 6, seed: int = 0) -> list[Touch]:
    """Touches of PyBullet's arm standing at ``base``: seeded joint angles about a posture over
    the table, the touched point where PyBullet puts the grasp link."""
    rng = np.random.default_rng(seed)
    client = p.connect(p.DIRECT)
    try:
        arm = Arm(client, base=base)
        touches = []
        for i in range(count):
            q = POSTURE + rng.normal(0.0, 0.35, panda.NUM_JOINTS)
            arm.reset(q)
            at = p.getLinkState(arm.body, panda.GRASP_LINK, computeForwardKinematics=True,
                                physicsClientId=client)[4]
            touches.append(Touch(q, np.asarray(at), f"p{i}"))
        return touches
    finally:
        p.disconnect(client)


def _pose_error(a: panda.BasePose, b: panda.BasePose) -> tuple[float, float]:
    return (float(np.linalg.norm(a.translation - b.translation)),
            float(np.abs(a.rotation() - b.rotation()).max()))


@pytest.mark.parametrize("dof", [4, 6])
def test_the_fit_finds_where_the_sims_arm_stands(dof: int) -> None:
    fit = fit_base(_sim_touches(MOVED), dof)
    shift, turn = _pose_error(fit.base, MOVED)
    assert shift < 1e-6 and turn < 1e-6  # PyBullet's kinematics and pinocchio's agree
    assert fit.rms_mm < 1e-3 and not fit.warnings
    assert np.all(fit.leave_one_out_mm < 1e-3)
    assert fit.moved_from(panda.BasePose())[1] == pytest.approx(2.0, abs=1e-6)


def test_a_tilted_base_needs_the_full_fit_and_the_upright_one_says_so() -> None:
    tilted = panda.BasePose(MOVED.xyz_m, (math.radians(1.5), math.radians(-1.0),
                                          MOVED.rpy_rad[2]))
    touches = _sim_touches(tilted, 8)
    full = fit_base(touches, 6)
    assert max(_pose_error(full.base, tilted)) < 1e-6
    upright = fit_base(touches, 4)
    assert upright.tilt_deg == pytest.approx(full.tilt_deg)
    assert any("tilts the base" in w for w in upright.warnings)
    assert upright.rms_mm > 1.0


def test_placing_errors_of_a_millimetre_keep_the_work_area_within_a_few() -> None:
    rng = np.random.default_rng(3)
    touches = _sim_touches(MOVED, 6, seed=1)
    worst, ratios = 0.0, []
    area = np.array([(x, y, 0.0) for x in (-0.55, 0.0, 0.55) for y in (-0.35, 0.05, 0.45)])
    for _ in range(20):
        noisy = [Touch(t.q_rad, t.point_m + rng.normal(0.0, 1e-3, 3), t.label) for t in touches]
        fit = fit_base(noisy, 4)
        assert 0.3 < fit.rms_mm < 3.0
        worst = max(worst, _pose_error(fit.base, MOVED)[0])
        # where a commanded work-area point lands with the fitted base, against the truth
        landed = ((area - fit.base.translation) @ fit.base.rotation()) @ MOVED.rotation().T \
            + MOVED.translation
        ratios.append(np.max(np.linalg.norm(landed - area, axis=1)) * 1e3
                      / fit.expected_area_mm)
    assert worst < 5e-3
    # the error the fit expects from its residuals is the size of the error it makes
    assert 0.4 < float(np.median(ratios)) < 2.5


def test_a_bad_touch_stands_out() -> None:
    touches = _sim_touches(MOVED, 7, seed=2)
    bad = touches[3]
    touches[3] = Touch(bad.q_rad, bad.point_m + np.array([0.02, 0.0, 0.0]), bad.label)
    fit = fit_base(touches, 4)
    assert int(np.argmax(fit.residual_mm)) == 3
    assert int(np.argmax(fit.leave_one_out_mm)) == 3
    assert any(w.startswith("p3 lies") for w in fit.warnings)


def test_touches_that_cannot_fix_the_base_are_refused() -> None:
    touches = _sim_touches(MOVED, 6)
    with pytest.raises(BaseCalibrationError, match="needs at least 3"):
        fit_base(touches[:2], 4)
    with pytest.raises(BaseCalibrationError, match="needs at least 4"):
        fit_base(touches[:3], 6)
    line = [Touch(t.q_rad, np.array([0.1 * i, 0.0, 0.0]), t.label)
            for i, t in enumerate(touches)]
    with pytest.raises(BaseCalibrationError, match="on one line"):
        fit_base(line, 6)
    close = [Touch(t.q_rad, np.array([0.001 * i, 0.002 * i, 0.0]), t.label)
             for i, t in enumerate(touches)]
    with pytest.raises(BaseCalibrationError, match="too close together"):
        fit_base(close, 4)
    with pytest.raises(BaseCalibrationError, match="dof must be 4"):
        fit_base(touches, 5)
    with pytest.raises(BaseCalibrationError, match="q_rad must be 7"):
        Touch(np.zeros(6), np.zeros(3))


def test_the_base_and_touch_files_round_trip_and_bad_ones_say_why(tmp_path: Path) -> None:
    f = tmp_path / "robot.yaml"
    f.write_text(yaml.safe_dump(MOVED.to_yaml_doc(fit={"dof": 4})))
    assert panda.load_base_pose(f) == MOVED
    assert panda.base_pose_setting("") == panda.BasePose() and panda.BasePose().is_nominal
    (tmp_path / "bad.yaml").write_text("robot_base: {xyz_m: [1, 2]}\n")
    with pytest.raises(SimError, match="three finite xyz_m"):
        panda.load_base_pose(tmp_path / "bad.yaml")
    (tmp_path / "none.yaml").write_text("image_width: 640\n")
    with pytest.raises(SimError, match="no 'robot_base' mapping"):
        panda.load_base_pose(tmp_path / "none.yaml")
    touches = _sim_touches(MOVED, 4)
    t = tmp_path / "touches.yaml"
    t.write_text(touches_to_yaml(touches, tip_offset_mm=7.0))
    back, meta = load_touches(t)
    assert meta == {"tip_offset_mm": 7.0}
    assert all(np.allclose(a.q_rad, b.q_rad) and np.allclose(a.point_m, b.point_m)
               and a.label == b.label for a, b in zip(back, touches, strict=True))
    t.write_text("touches: [{label: x, q_rad: [0, 0]}]\n")
    with pytest.raises(BaseCalibrationError, match="touch 0 needs point_m"):
        load_touches(t)


def test_joint_states_are_read_by_name() -> None:
    names = ["panda_finger_joint1", *[f"panda_joint{i}" for i in range(7, 0, -1)]]
    q = panda_joint_angles(names, [0.04, *JOINT_Q[::-1]])
    assert q.tolist() == list(JOINT_Q)
    with pytest.raises(BaseCalibrationError, match="no panda_joint7"):
        panda_joint_angles(names[2:], [0.0] * 6)
    fr3 = [n.replace("panda_joint", "fr3_joint") for n in names]
    assert panda_joint_angles(fr3, [0.04, *JOINT_Q[::-1]], "fr3_joint").tolist() == list(JOINT_Q)


def test_the_sim_and_the_controller_stand_the_arm_where_told() -> None:
    from topofold_control.controller import ControllerConfig, FoldController

    ctrl = FoldController(ControllerConfig(robot_base=MOVED))
    assert np.allclose(ctrl.base_xy, MOVED.xyz_m[:2])
    client = p.connect(p.DIRECT)
    try:
        arm = Arm(client, base=MOVED)
        rng = np.random.default_rng(5)
        for _ in range(5):
            q = POSTURE + rng.normal(0.0, 0.3, panda.NUM_JOINTS)
            arm.reset(q)
            at = p.getLinkState(arm.body, panda.GRASP_LINK, computeForwardKinematics=True,
                                physicsClientId=client)[4]
            assert np.allclose(ctrl.ik.model.grasp_position(q), at, atol=1e-6)
            assert not np.allclose(PandaModel().grasp_position(q), at, atol=1e-3)
    finally:
        p.disconnect(client)


def test_calibrate_robot_writes_a_base_the_nodes_read(tmp_path: Path, capsys) -> None:
    touches = tmp_path / "touches.yaml"
    touches.write_text(touches_to_yaml(_sim_touches(MOVED, 6)))
    out = tmp_path / "cell" / "robot.yaml"
    assert topofold_main(["calibrate", "robot", str(touches), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "4-DoF fit of 6 touches" in text and "leaving one touch out" in text
    assert max(_pose_error(panda.load_base_pose(out), MOVED)) < 1e-6
    assert (tmp_path / "cell" / "robot_touches.png").stat().st_size > 10_000
    # a touch offset shifts the base along the gripper's axis (down, touching from above)
    assert topofold_main(["calibrate", "robot", str(touches), "--out", str(out),
                          "--tip-offset-mm", "10"]) == 0
    assert panda.load_base_pose(out).xyz_m[2] == pytest.approx(MOVED.xyz_m[2] + 0.01,
                                                               abs=2e-3)
    capsys.readouterr()
    assert topofold_main(["calibrate", "robot", str(tmp_path / "nope.yaml"), "--out",
                          str(out)]) == 1
    assert "cannot read the touches" in capsys.readouterr().err


def test_the_main_job_passes_the_base_to_the_sim_and_the_controller(tmp_path: Path) -> None:
    import argparse

    from topofold.mainjob import MainJobError, add_arguments, launch_command

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert not any("robot_base" in a for a in launch_command(parser.parse_args([]),
                                                              Path("bag"), 7))
    base, off = tmp_path / "robot.yaml", tmp_path / "off.yaml"
    base.write_text(yaml.safe_dump(MOVED.to_yaml_doc()))
    off.write_text(yaml.safe_dump(panda.BasePose().to_yaml_doc()))
    cmd = launch_command(parser.parse_args(["--robot-base", str(base)]), Path("bag"), 7)
    assert f"controller.robot_base:={base}" in cmd and f"sim.robot_base:={base}" in cmd
    cmd = launch_command(parser.parse_args(["--robot-base", str(base), "--sim-robot-base",
                                            str(off)]), Path("bag"), 7)
    assert f"controller.robot_base:={base}" in cmd and f"sim.robot_base:={off}" in cmd
    with pytest.raises(MainJobError, match="--robot-base: cannot read"):
        launch_command(parser.parse_args(["--robot-base", str(tmp_path / "x.yaml")]),
                       Path("bag"), 7)


@pytest.mark.ros
def test_calibrate_touch_records_the_arms_joint_states(ros_env, tmp_path: Path) -> None:
    pub = subprocess.Popen([sys.executable, str(HELPERS / "topic_publisher.py"),
                            "/joint_states", "30", "joints"], env=ros_env)
    try:
        out = tmp_path / "touches.yaml"
        run = subprocess.run(
            [sys.executable, "-m", "topofold.cli", "calibrate", "touch", "--out", str(out),
             "--corners", "0,5", "--origin=-0.1,0.05", "--point", "0.2,-0.1",
             "--timeout-s", "20", "--tip-offset-mm", "8"],
            env=ros_env, input="\ns\n\n", capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stdout + run.stderr
        assert "skipped" in run.stdout and "2 touches" in run.stdout
        touches, meta = load_touches(out)
        assert [t.label for t in touches] == ["corner 0", "point (0.2,-0.1)"]
        assert np.allclose(touches[0].q_rad, JOINT_Q)
        # corner 0 lies one square in from the board's printed top-left corner: +x along the
        # first row, and down the print, which is the table's -y at yaw 0 (7x5, 40 mm)
        assert np.allclose(touches[0].point_m, [-0.06, 0.01, 0.0])
        assert np.allclose(touches[1].point_m, [0.2, -0.1, 0.0])
        assert meta["joint_states"] == "/joint_states" and meta["tip_offset_mm"] == 8.0
    finally:
        pub.send_signal(signal.SIGINT)
        try:
            pub.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pub.kill()


@pytest.mark.ros
def test_calibrate_touch_without_an_arm_says_what_to_start(ros_env, tmp_path: Path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "topofold.cli", "calibrate", "touch", "--out",
         str(tmp_path / "t.yaml"), "--point", "0.1,0.1", "--timeout-s", "1"],
        env=ros_env, input="\n", capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert "0 of 5 joint states on /joint_states in 1 s" in run.stderr
    assert "topofold launch sim" in run.stderr


def test_doctor_checks_a_robot_base(tmp_path: Path, capsys) -> None:
    from topofold.ros import doctor

    touches = tmp_path / "touches.yaml"
    touches.write_text(touches_to_yaml(_sim_touches(MOVED, 6)))
    good = tmp_path / "robot.yaml"
    assert topofold_main(["calibrate", "robot", str(touches), "--out", str(good)]) == 0
    check = doctor.check_robot_base(good)
    assert check.status == doctor.OK and "fitted (4-DoF) from 6 touches" in check.detail
    bare = tmp_path / "bare.yaml"
    bare.write_text(yaml.safe_dump(MOVED.to_yaml_doc()))
    assert doctor.check_robot_base(bare).status == doctor.WARN
    rough = tmp_path / "rough.yaml"
    rough.write_text(yaml.safe_dump(MOVED.to_yaml_doc(fit={"dof": 4, "touches": 5,
                                                           "rms_mm": 6.0})))
    check = doctor.check_robot_base(rough)
    assert check.status == doctor.WARN and "touch again" in check.fix
    assert doctor.check_robot_base(tmp_path / "missing.yaml").status == doctor.FAIL
    capsys.readouterr()
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(good)]) == 0
    assert "robot_base" in capsys.readouterr().out


@pytest.mark.ros
def test_a_node_given_a_base_file_it_cannot_read_says_so(ros_env, tmp_path: Path) -> None:
    run = subprocess.run([sys.executable, "-m", "topofold_control.node", "--ros-args", "-p",
                          f"robot_base:={tmp_path / 'none.yaml'}"],
                         env=ros_env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "cannot read the robot base file" in run.stderr and "Traceback" not in run.stderr


@pytest.mark.ros
@pytest.mark.parametrize(("override", "says"), [
    ("workspace_hi:=[-0.6, 0.4, 0.3]", "every lo below its hi"),  # x: hi under lo
    ("rate_hz:=30", "a float with a decimal point"),  # an integer for a float
    ("home_q:=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "inside the Panda's limits"),  # joint 4
])
def test_a_controller_given_a_setting_it_cannot_take_says_why(ros_env, override: str,
                                                              says: str) -> None:
    run = subprocess.run([sys.executable, "-m", "topofold_control.node", "--ros-args", "-p",
                          override], env=ros_env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert says in run.stderr and "Traceback" not in run.stderr


def test_the_home_pose_is_a_setting_the_controller_goes_to() -> None:
    from topofold_control.controller import ControllerConfig, ControllerInput, FoldController
    from topofold_sim import panda as sim_panda

    home = np.array(sim_panda.HOME_Q_RAD) + np.array([0.3, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
    ctrl = FoldController(ControllerConfig(home_q=tuple(home)))
    q = np.array(sim_panda.HOME_Q_RAD)
    qd = np.zeros(7)
    for k in range(150):  # extract: to its home first, within the limits
        out = ctrl.tick(ControllerInput(k / 30, q, qd, False, None))
        q, qd = q + out.qd / 30, out.qd
    assert np.abs(q - home).max() < 0.02 and ctrl.stage == "extract"


def test_the_workspace_is_a_setting_the_ik_keeps() -> None:
    from topofold.errors import TopofoldError
    from topofold_control.arm import Workspace
    from topofold_control.controller import ControllerConfig, FoldController

    with pytest.raises(TopofoldError, match="every lo below its hi"):
        Workspace((0.1, 0.0, 0.0), (0.0, 0.2, 0.3))
    with pytest.raises(TopofoldError, match="three finite numbers"):
        Workspace((0.0, 0.0), (0.1, 0.2, 0.3))
    small = Workspace((-0.2, -0.2, 0.0), (0.2, 0.2, 0.2))
    ctrl = FoldController(ControllerConfig(workspace=small))
    assert ctrl.ik.cfg.workspace == small
    grasp = np.array([0.0, 0.0, 0.15])
    # a velocity that would take the grasp point out through the box's top face is cut to it
    out, clipped = ctrl.ik._keep_in_workspace(grasp, np.array([0.1, 0.0, 3.0]), 1 / 30)
    assert clipped and np.isclose(grasp[2] + out[2] / 30, small.hi[2]) and out[0] == 0.1


def test_calibrate_check_draws_the_arm_by_its_kinematics(tmp_path: Path, capsys) -> None:
    from topofold.cli import main
    from topofold_sim.scene import Bench, SimConfig

    q = np.array([0.2, 0.7, 0.0, -1.3, 0.0, 2.0, 0.785])
    chain = PandaModel(MOVED).skeleton(q)
    assert chain.shape == (panda.NUM_JOINTS + 2, 3)
    assert np.allclose(chain[0], MOVED.xyz_m)
    import cv2

    with Bench(SimConfig(robot_base=MOVED)) as bench:
        bench.arm.reset(q)
        at = p.getLinkState(bench.arm.body, panda.GRASP_LINK, computeForwardKinematics=True,
                            physicsClientId=bench.arm.client)[4]
        assert np.allclose(chain[-1], at, atol=1e-6)
        image = tmp_path / "arm.png"
        cv2.imwrite(str(image), cv2.cvtColor(bench.render_background().rgb, cv2.COLOR_RGB2BGR))
    base = tmp_path / "robot.yaml"
    base.write_text(yaml.safe_dump(MOVED.to_yaml_doc()))
    camera = str(Path(__file__).resolve().parent.parent / "ros_ws/config/sim_camera.yaml")
    plain, drawn = tmp_path / "plain.png", tmp_path / "drawn.png"
    assert main(["calibrate", "check", str(image), "--calibration", camera, "--overlay",
                 str(plain)]) == 0
    assert main(["calibrate", "check", str(image), "--calibration", camera, "--robot-base",
                 str(base), "--joints", ",".join(map(str, q)), "--overlay", str(drawn)]) == 0
    assert "the arm by its kinematics" in capsys.readouterr().out
    differ = np.any(cv2.imread(str(plain)) != cv2.imread(str(drawn)), axis=2)
    assert 200 < differ.sum() < 0.2 * differ.size
    assert main(["calibrate", "check", str(image), "--calibration", camera, "--joints",
                 "1,2,3"]) == 1
    assert "the Panda has 7" in capsys.readouterr().err


def test_doctor_checks_that_the_camera_the_workspace_and_the_arm_fit(tmp_path: Path,
                                                                     capsys) -> None:
    from topofold.ros import doctor
    from topofold_control.arm import POSTURE_Q_RAD, Workspace
    from topofold_control.cell_layout import cell_layout
    from topofold_perception.types import CameraModel
    from topofold_sim.camera import CameraConfig

    calib = Path("ros_ws/config/sim_camera.yaml")
    base = tmp_path / "robot.yaml"
    base.write_text(yaml.safe_dump(MOVED.to_yaml_doc()))
    check = doctor.check_cell(calib, base)
    assert check.status == doctor.OK, check
    assert "at home 0 of" in check.detail and "the arm reaches" in check.detail
    # over the table, the posture the approach starts from hides part of the image
    check = doctor.check_cell(calib, base, tuple(POSTURE_Q_RAD))
    assert check.status == doctor.WARN and "home_q" in check.fix
    far = tmp_path / "far.yaml"  # the arm a metre and a half off the table's edge
    far.write_text(yaml.safe_dump(panda.BasePose(xyz_m=(0.0, -2.0, 0.0),
                                                 rpy_rad=(0.0, 0.0, math.pi / 2)).to_yaml_doc()))
    check = doctor.check_cell(calib, far)
    assert check.status == doctor.WARN and "reaches little" in check.fix
    cam = CameraModel.from_sim(CameraConfig())
    elsewhere = CameraModel(cam.width, cam.height, cam.K, cam.R_cam_table,
                            cam.t_cam_table + cam.R_cam_table @ np.array([5.0, 0.0, 0.0]))
    assert cell_layout(elsewhere).seen_area_m2 == 0.0  # (doctor: FAIL, frames not shared)
    capsys.readouterr()
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(base),
                          "--calibration", str(calib), "--home-q",
                          ",".join(str(v) for v in POSTURE_Q_RAD)]) == 0
    out = capsys.readouterr().out
    assert f"{doctor.WARN:>4}  cell" in out
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(base),
                          "--calibration", str(calib), "--home-q", "0,0,0,0,0,0"]) == 1
    assert "--home-q: 6 angles given, the Panda has 7" in capsys.readouterr().err
    # the controller's own workspace box: a smaller table is a smaller area seen
    small = doctor.check_cell(calib, base, workspace=Workspace((-0.2, -0.2, 0.0),
                                                               (0.2, 0.2, 0.3)))
    assert "of the workspace's 0.16 m²" in small.detail, small
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(base),
                          "--calibration", str(calib), "--workspace-lo=-0.2,-0.2,0",
                          "--workspace-hi", "0.2,0.2,0.3"]) == 0
    assert "of the workspace's 0.16 m²" in capsys.readouterr().out
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(base),
                          "--calibration", str(calib), "--workspace-hi", "0.2,0.2"]) == 1
    assert "--workspace-hi '0.2,0.2': give x,y,z" in capsys.readouterr().err
    assert topofold_main(["doctor", "--skip", *doctor.CHECKS, "--robot-base", str(base),
                          "--calibration", str(calib), "--workspace-hi=-0.9,0,0.3"]) == 1
    assert "every lo below its hi" in capsys.readouterr().err
