"""End to end through the launcher: the main job runs the demo graph, records it, reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

pytestmark = pytest.mark.ros


def test_main_job_writes_a_run_folder_with_a_readable_bag(tmp_path: Path, ros_env) -> None:
    out = subprocess.run([sys.executable, "-m", "topofold.cli", "fold", "--runs-dir",
                          str(tmp_path), "--domain-id", ros_env["ROS_DOMAIN_ID"]],
                         env=ros_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "Traceback" not in out.stdout + out.stderr
    runs = [p for p in tmp_path.iterdir() if p.name != "latest"]
    assert len(runs) == 1 and (tmp_path / "latest").resolve() == runs[0].resolve()
    report = json.loads((runs[0] / "report.json").read_text())
    graph = report["topics"]["/topofold/graph"]
    # 30 Hz for 5 s of fold and hold; the publisher waited for the recorder to subscribe.
    assert graph["count"] == report["graphs"] >= 140
    assert report["first_graph"].startswith("seq 0:")
    assert graph["rate_hz"] == pytest.approx(30, abs=1.5)
    assert report["stages"] == ["approach", "lift", "place", "leave", "done"]
    assert report["invalid_payloads"] == 0 and report["clean"]
    assert report["max_sleeve_height_m"] > 0.2  # the sleeve swung up through its arc
    with AnyReader([runs[0] / "bag"]) as reader:
        topics = {c.topic for c in reader.connections}
        assert {"/topofold/graph", "/topofold/fold_status"} <= topics
