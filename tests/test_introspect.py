"""`topofold node list | info`, `topofold topic info` and `topofold param ...` over real DDS,
against a running dynamics node (a real TopoFold node, its parameters from declare_config)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from rcl_interfaces.msg import ParameterType
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from topofold.ros.param_cli import parameter_value, value_text
from topofold.ros.topic import qos_mismatches

HELPER = Path(__file__).parent / "helpers" / "topic_publisher.py"
TOPOFOLD = [sys.executable, "-m", "topofold.cli"]


def _topofold(env: dict[str, str], *args: str, timeout: float = 60
              ) -> subprocess.CompletedProcess:
    return subprocess.run([*TOPOFOLD, *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def _until(env: dict[str, str], shows: list[str], *args: str, timeout_s: float = 40
           ) -> subprocess.CompletedProcess:
    """``topofold ARGS`` again until its output holds every text of ``shows`` (or the time is
    up): each run is a new process that discovers the graph anew, and discovery can bring a
    node's endpoints a moment apart."""
    deadline = time.monotonic() + timeout_s
    while True:
        out = _topofold(env, *args)
        if all(t in out.stdout for t in shows) or time.monotonic() > deadline:
            return out


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture
def dynamics(ros_env: dict[str, str]) -> Iterator[dict[str, str]]:
    """A dynamics node launched with use_feedback:=false; the environment to reach it."""
    proc = subprocess.Popen([sys.executable, "-m", "topofold_dynamics.node", "--ros-args",
                             "-p", "use_feedback:=false"], env=ros_env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # `node info` waits for the node and until its endpoints settle: the node is up
        out = _topofold(ros_env, "node", "info", "dynamics", "--wait", "30")
        assert out.returncode == 0, out.stderr
        yield ros_env
    finally:
        _stop(proc)


@pytest.mark.ros
def test_node_list_and_info_show_the_running_node(dynamics) -> None:
    out = _until(dynamics, ["/topofold/tracks: ", "/topofold/jacobian: ", "SetParameters"],
                 "node", "info", "dynamics", "--wait", "20")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert text.startswith("/dynamics\n")
    subs = text.split("  Subscribers:\n")[1].split("  Publishers:\n")[0]
    pubs = text.split("  Publishers:\n")[1].split("  Service Servers:\n")[0]
    for topic in ("/topofold/action", "/topofold/graph/observed", "/topofold/tracks"):
        assert f"    {topic}: std_msgs/msg/String" in subs
    for topic in ("/topofold/graph", "/topofold/graph/predicted", "/topofold/jacobian"):
        assert f"    {topic}: std_msgs/msg/String" in pubs
    assert "/diagnostics: diagnostic_msgs/msg/DiagnosticArray" in pubs
    assert "/dynamics/set_parameters: rcl_interfaces/srv/SetParameters" in text

    out = _topofold(dynamics, "node", "list")
    assert out.returncode == 0, out.stderr
    # the tool's own node is hidden, as ros2's are
    assert out.stdout.split() == ["/dynamics"]

    out = _topofold(dynamics, "node", "info", "/nobody", "--wait", "4")
    assert out.returncode == 1
    assert "no node /nobody appeared" in out.stderr and "/dynamics" in out.stderr


@pytest.mark.ros
def test_topic_info_counts_endpoints_and_names_a_qos_that_cannot_match(dynamics) -> None:
    # a best-effort publisher on a topic the dynamics node subscribes to reliably
    pub = subprocess.Popen([sys.executable, str(HELPER), "/topofold/action", "5", "graph",
                            "best_effort"], env=dynamics)
    try:
        out = _until(dynamics, ["Publisher count: 1", "Subscription count: 1"],
                     "topic", "info", "/topofold/action", "-v")
        assert out.returncode == 0, out.stderr
        text = out.stdout
        assert "Type: std_msgs/msg/String" in text
        assert "Publisher count: 1" in text and "Subscription count: 1" in text
        assert "Node name: dynamics" in text and "Node name: topic_publisher" in text
        assert "Reliability: BEST_EFFORT" in text and "Reliability: RELIABLE" in text
        assert "/dynamics gets nothing from /topic_publisher: Best effort publisher and " \
               "reliable subscription" in text
    finally:
        _stop(pub)
    out = _topofold(dynamics, "topic", "info", "/no/such/topic", "--wait", "1.5")
    assert out.returncode == 1 and "no topic /no/such/topic" in out.stderr


@pytest.mark.ros
def test_params_of_a_running_node_read_only_as_it_reads_them(dynamics) -> None:
    out = _topofold(dynamics, "param", "list", "dynamics", "--timeout", "20")
    assert out.returncode == 0, out.stderr
    names = out.stdout.split()[1:]
    assert {"observed_topic", "use_feedback", "weights_dir", "use_sim_time"} <= set(names)

    out = _topofold(dynamics, "param", "get", "dynamics", "use_feedback", "--timeout", "20")
    assert out.returncode == 0 and out.stdout.strip() == "Boolean value is: False"

    out = _topofold(dynamics, "param", "describe", "/dynamics", "observed_topic",
                    "--timeout", "20")
    assert "Type: string" in out.stdout and "Read only: True" in out.stdout
    assert "relaunch with -p dynamics.observed_topic:=VALUE" in out.stdout

    # the node reads its configuration at startup: a change is refused, with the reason
    out = _topofold(dynamics, "param", "set", "dynamics", "use_feedback", "true",
                    "--timeout", "20")
    assert out.returncode == 1
    assert "read-only" in out.stderr
    # rclpy's own use_sim_time is live, and takes effect
    out = _topofold(dynamics, "param", "set", "dynamics", "use_sim_time", "true",
                    "--timeout", "20")
    assert out.returncode == 0 and "Set parameter successful" in out.stdout

    out = _topofold(dynamics, "param", "dump", "dynamics", "--timeout", "20")
    dumped = yaml.safe_load(out.stdout)["/dynamics"]["ros__parameters"]
    assert dumped["use_feedback"] is False and dumped["use_sim_time"] is True
    assert dumped["observed_topic"] == "/topofold/graph/observed"

    out = _topofold(dynamics, "param", "get", "dynamics", "no_such_parameter",
                    "--timeout", "20")
    assert out.returncode == 1 and "no parameter no_such_parameter" in out.stderr


def test_a_parameter_value_takes_the_declared_numeric_type() -> None:
    double, integer = ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER
    assert parameter_value("20", double).type == double
    assert parameter_value("20", double).double_value == 20.0
    assert parameter_value("20", integer).integer_value == 20
    assert parameter_value("true", double).type == ParameterType.PARAMETER_BOOL
    arr = parameter_value("[1, 2.5]", ParameterType.PARAMETER_DOUBLE_ARRAY)
    assert list(arr.double_array_value) == [1.0, 2.5]
    assert parameter_value("[a, b]", integer).type == ParameterType.PARAMETER_STRING_ARRAY
    assert parameter_value("/x/y", ParameterType.PARAMETER_STRING).string_value == "/x/y"
    assert value_text(parameter_value("0.5", double)) == "Double value is: 0.5"
    # a string parameter takes the text as given; an empty list fits any array
    string = ParameterType.PARAMETER_STRING
    assert parameter_value("5", string).string_value == "5"
    assert parameter_value("true", string).string_value == "true"
    empty = parameter_value("[]", ParameterType.PARAMETER_INTEGER_ARRAY)
    assert empty.type == ParameterType.PARAMETER_INTEGER_ARRAY
    assert list(empty.integer_array_value) == []
    from rcl_interfaces.msg import ParameterValue

    assert value_text(ParameterValue()) == "Parameter not set."


def test_qos_mismatches_name_the_pairs_that_cannot_match() -> None:
    def endpoint(name: str, **qos) -> SimpleNamespace:
        return SimpleNamespace(node_name=name, node_namespace="/",
                               qos_profile=QoSProfile(depth=10, **qos))

    reliable = endpoint("reliable_sub", reliability=ReliabilityPolicy.RELIABLE)
    best = endpoint("best_effort_sub", reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = endpoint("latched_sub", reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub_best = endpoint("camera", reliability=ReliabilityPolicy.BEST_EFFORT)
    pub_reliable = endpoint("sim", reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
    lines = qos_mismatches([pub_best], [reliable, best])
    assert lines == ["/reliable_sub gets nothing from /camera: Best effort publisher and "
                     "reliable subscription"]
    assert qos_mismatches([pub_reliable], [reliable, best]) == []
    [line] = qos_mismatches([pub_reliable], [latched])
    assert line.startswith("/latched_sub gets nothing from /sim: ") and "olatile" in line
