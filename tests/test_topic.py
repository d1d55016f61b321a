"""`topofold topic list | echo | hz` over real DDS, across processes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from msgs_json import decode, to_dict
from msgs_json.examples import flat_jacket_graph

HELPER = Path(__file__).parent / "helpers" / "topic_publisher.py"
TOPOFOLD = [sys.executable, "-m", "topofold.cli"]

pytestmark = pytest.mark.ros


@pytest.fixture
def publisher(ros_env: dict[str, str]) -> Iterator[callable]:
    procs: list[subprocess.Popen] = []

    def start(topic: str, rate_hz: float, kind: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, str(HELPER), topic, str(rate_hz), kind],
                                env=ros_env)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


def _topofold(env: dict[str, str], *args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([*TOPOFOLD, *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_echo_once_receives_the_published_graph(ros_env, publisher) -> None:
    publisher("/topofold/graph", 20, "graph")
    out = _topofold(ros_env, "topic", "echo", "/topofold/graph", "--once", "--json")
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout.rsplit("---", 1)[0])
    expected = to_dict(flat_jacket_graph())
    body_seq, expected["seq"] = body["seq"], 0
    body["seq"] = 0
    assert body == expected
    assert decode(json.dumps({**body, "seq": body_seq})).seq == body_seq


def test_echo_field_and_summary(ros_env, publisher) -> None:
    publisher("/topofold/graph", 20, "graph")
    out = _topofold(ros_env, "topic", "echo", "/topofold/graph", "--once", "--field",
                    "nodes.3.p")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("---")[0].strip() == "[0.2, 0.3, 0.0]"
    out = _topofold(ros_env, "topic", "echo", "/topofold/graph", "--once", "--summary")
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip()
    assert "nodes=12 (vertex=6 crease=0 sleeve=6)" in line
    assert "regions=3 (body=1 sleeve=2)" in line and "edges=12" in line


def test_echo_common_interfaces_message_and_list(ros_env, publisher) -> None:
    publisher("/value", 20, "float")
    out = _topofold(ros_env, "topic", "echo", "/value", "--count", "2")
    assert out.returncode == 0, out.stderr
    values = [float(b.split(":")[1]) for b in out.stdout.split("---") if "data" in b]
    assert len(values) == 2 and values[1] == values[0] + 1
    out = _topofold(ros_env, "topic", "list", "-t")
    assert "/value [std_msgs/msg/Float64]" in out.stdout.splitlines()


def test_echo_unknown_topic_times_out_with_a_clear_error(ros_env) -> None:
    out = _topofold(ros_env, "topic", "echo", "/nobody/here", "--timeout", "1")
    assert out.returncode == 1
    assert "no publisher of /nobody/here appeared" in out.stderr
    assert "Traceback" not in out.stderr


def test_hz_reads_a_30_hz_publisher(ros_env, publisher) -> None:
    publisher("/value", 30, "float")
    out = _topofold(ros_env, "topic", "hz", "/value", "--duration", "4", "--json")
    assert out.returncode == 0, out.stderr
    figures = json.loads(out.stdout)["figures"]
    assert figures["rate_hz"] == pytest.approx(30, abs=1), figures
    assert figures["window"] >= 90


def _echo_beside(env: dict[str, str], *args: str) -> subprocess.Popen:
    return subprocess.Popen([*TOPOFOLD, "topic", "echo", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_pub_once_reaches_an_echo_with_the_fields_given(ros_env) -> None:
    echo = _echo_beside(ros_env, "/velocity_controller/commands", "--once", "--timeout", "30")
    try:
        # pub waits for the echo's subscription (which waits for pub's publisher) and then
        # for the reliable message's acknowledgement
        out = _topofold(ros_env, "topic", "pub", "/velocity_controller/commands",
                        "std_msgs/msg/Float64MultiArray", "{data: [0, 0, 0.1, 0, 0, 0, 0]}",
                        "-1", "--timeout", "30")
        assert out.returncode == 0, out.stderr
        assert "publishing #1" in out.stdout
        text, err = echo.communicate(timeout=30)
    finally:
        echo.kill()
    assert echo.returncode == 0, err
    assert "data: [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0]" in text


def test_pub_file_sends_a_validated_topofold_message(ros_env, tmp_path) -> None:
    from msgs_json import encode

    graph = tmp_path / "graph.json"
    graph.write_text(encode(flat_jacket_graph()))
    echo = _echo_beside(ros_env, "/topofold/graph/observed", "--once", "--summary",
                        "--timeout", "30")
    try:
        out = _topofold(ros_env, "topic", "pub", "/topofold/graph/observed", "--file",
                        str(graph), "--once", "--timeout", "30")
        assert out.returncode == 0, out.stderr
        text, err = echo.communicate(timeout=30)
    finally:
        echo.kill()
    assert echo.returncode == 0, err
    assert "nodes=12 (vertex=6 crease=0 sleeve=6)" in text

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**json.loads(encode(flat_jacket_graph())), "nodes": "none"}))
    out = _topofold(ros_env, "topic", "pub", "/topofold/graph/observed", "--file", str(bad),
                    "--once")
    assert out.returncode == 1 and "is not a valid TopoFold message" in out.stderr


def test_pub_refuses_a_value_that_does_not_fit_its_field() -> None:
    from geometry_msgs.msg import PoseArray
    from std_msgs.msg import Float64, UInt8

    from topofold.errors import TopofoldError
    from topofold.ros.topic_pub import checked, fill_message

    with pytest.raises(TopofoldError, match=r"field data \(double\): 'abc' does not fit"):
        fill_message(checked(Float64), {"data": "abc"})
    with pytest.raises(TopofoldError, match=r"field data \(uint8\): 300 does not fit"):
        fill_message(checked(UInt8), {"data": 300})
    with pytest.raises(TopofoldError, match="has no field dat "):
        fill_message(checked(Float64), {"dat": 1.0})
    with pytest.raises(TopofoldError, match=r"field poses\.1\.position\.y"):
        fill_message(checked(PoseArray), {"poses": [{}, {"position": {"y": "q"}}]})
    msg = fill_message(checked(PoseArray), {"header": {"frame_id": "table"},
                                            "poses": [{"position": {"x": 1}}]})
    assert msg.header.frame_id == "table" and msg.poses[0].position.x == 1.0
    assert fill_message(checked(Float64), {"data": 2}).data == 2.0


def test_a_byte_field_reads_as_a_number_and_a_byte_array_as_a_list() -> None:
    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import Image

    from topofold.ros.common import message_to_plain

    assert message_to_plain(DiagnosticStatus(level=b"\x02"))["level"] == 2
    assert message_to_plain(Image(data=[1, 2, 3]))["data"] == [1, 2, 3]


def test_sigterm_stops_an_echo_quietly(ros_env, publisher) -> None:
    """`timeout 10 topofold topic echo ...` or a supervisor's SIGTERM: rclpy shuts the context
    down, and the command ends with 143 and no ExternalShutdownException traceback."""
    publisher("/topofold/graph", 20, "graph")
    proc = subprocess.Popen([*TOPOFOLD, "topic", "echo", "/topofold/graph", "--summary"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    first = proc.stdout.readline()  # echoing: the subscription is live
    assert first.startswith("TopoGraph"), first
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 143, err
    assert "Traceback" not in err
