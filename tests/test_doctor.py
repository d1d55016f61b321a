"""`topofold doctor`: every check reports (ok / warn / FAIL with what to do), never crashes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from topofold.ros import doctor


def test_pin_problems_name_each_unmet_requirement() -> None:
    have = {"torch": "2.13.0+cpu", "numpy": "2.4.5", "pin": "4.1.0"}.get
    lines = doctor.pin_problems(["torch==2.13.0", "numpy==2.4.6", "pin>=3.0,<5", "mcap>=1.6",
                                 'pytest>=8; extra == "dev"'], have)
    assert lines == ["numpy 2.4.5 is installed, ==2.4.6 wanted",
                     "mcap is not installed (wanted >=1.6)"]


def test_a_check_that_raises_is_a_fail_not_a_crash(monkeypatch) -> None:
    def broken() -> doctor.Check:
        raise RuntimeError("no such library")

    monkeypatch.setitem(doctor.CHECKS, "disk", broken)
    [check] = doctor.run_checks(["disk"])
    assert check.status == doctor.FAIL and "RuntimeError: no such library" in check.detail
    assert check.fix


@pytest.mark.ros
def test_dds_not_heard_in_time_says_what_to_check(ros_env) -> None:
    check = doctor.check_dds(timeout_s=0.01)
    assert check.status == doctor.FAIL
    assert "ROS_DOMAIN_ID" in check.fix and "LOCALHOST" in check.fix


@pytest.mark.ros
def test_doctor_finds_this_machine_ready(ros_env) -> None:
    out = subprocess.run([sys.executable, "-m", "topofold.cli", "doctor", "--json"],
                         env=ros_env, capture_output=True, text=True, timeout=120)
    report = json.loads(out.stdout)
    by_name = {c["name"]: c for c in report["checks"]}
    assert out.returncode == 0 and report["ok"], report
    assert set(by_name) == set(doctor.CHECKS)
    assert by_name["dds"]["status"] == "ok" and by_name["weights"]["status"] == "ok"
    assert all(c["status"] in ("ok", "warn") for c in report["checks"])
    out = subprocess.run([sys.executable, "-m", "topofold.cli", "doctor", "--skip", "nope"],
                         env=ros_env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "no check called nope" in out.stderr


def test_a_real_cameras_calibration_and_frames_are_checked(tmp_path, capsys) -> None:
    import cv2
    import numpy as np

    from topofold.cli import main
    from topofold_perception.bridge import Calibration

    K = np.array([[400.0, 0, 160], [0, 400, 120], [0, 0, 1]])
    R = np.diag([1.0, -1, -1])
    calibrated = tmp_path / "camera.yaml"
    calibrated.write_text(Calibration(320, 240, K, "plumb_bob", np.zeros(5), np.eye(3),
                                      np.c_[K, np.zeros(3)], R,
                                      -R @ np.array([0, 0, 1.0])).to_yaml())
    no_pose = tmp_path / "no_pose.yaml"
    no_pose.write_text(Calibration(320, 240, K, "plumb_bob", np.zeros(5), np.eye(3),
                                   np.c_[K, np.zeros(3)]).to_yaml())
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0.png"), np.zeros((240, 320, 3), np.uint8))
    small = tmp_path / "small"
    small.mkdir()
    cv2.imwrite(str(small / "0.png"), np.zeros((120, 160, 3), np.uint8))

    assert doctor.check_calibration(calibrated).status == doctor.OK
    check = doctor.check_calibration(no_pose)
    assert check.status == doctor.FAIL and "calibrate table" in check.fix
    assert doctor.check_calibration(tmp_path / "missing.yaml").status == doctor.FAIL
    assert doctor.check_camera(str(frames), calibrated).status == doctor.OK
    check = doctor.check_camera(str(small), calibrated)
    assert check.status == doctor.FAIL and "not the calibrated 320x240" in check.detail
    check = doctor.check_camera(str(tmp_path / "nothing"), None)
    assert check.status == doctor.FAIL and "no such image folder" in check.detail

    every = list(doctor.CHECKS)
    assert main(["doctor", "--skip", *every, "--calibration", str(calibrated),
                 "--camera", str(frames)]) == 0
    out = capsys.readouterr().out
    assert "calibration" in out and "a 320x240 frame" in out and "ready" in out
    assert main(["doctor", "--skip", *every, "--calibration", str(no_pose)]) == 1
