"""The Foxglove bridge: a real Foxglove WebSocket client (protocol foxglove.sdk.v1) receives
TopoFold's JSON payloads with their schema and other messages as CDR with their definition."""

from __future__ import annotations

import json
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64, String

from msgs_json import bundled_schema, decode, encode
from msgs_json.examples import flat_jacket_graph
from topofold.bag.msgdefs import message_definition
from topofold.viz import FoxgloveBridgeConfig, FoxgloveSink, RateGate, payload_schema

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import foxglove_client  # noqa: E402

HELPERS = Path(__file__).parent / "helpers"


def test_the_sink_serves_json_and_cdr_channels_and_the_time() -> None:
    sink = FoxgloveSink(port=0)
    stop = threading.Event()
    try:
        sink.open_json("/topofold/graph", "topofold/TopoGraph")
        sink.open_cdr("/value", "std_msgs/msg/Float64", message_definition("std_msgs/msg/Float64"))
        graph = encode(flat_jacket_graph())
        value = serialize_message(Float64(data=2.5))

        def feed() -> None:
            t = 1_000
            while not stop.is_set():
                sink.log("/topofold/graph", graph, t)
                sink.log("/value", value, t)
                sink.time(t)
                t += 1_000
                time.sleep(0.05)

        threading.Thread(target=feed, daemon=True).start()
        channels, got, times, _ = foxglove_client.collect(sink.port,
                                                          ["/topofold/graph", "/value"])
    finally:
        stop.set()
        sink.close()
    g = channels["/topofold/graph"]
    assert (g["encoding"], g["schemaName"], g["schemaEncoding"]) == \
        ("json", "topofold/TopoGraph", "jsonschema")
    assert json.loads(g["schema"]) == bundled_schema("topofold/TopoGraph")
    assert decode(got["/topofold/graph"][0][1]) == flat_jacket_graph()
    v = channels["/value"]
    assert (v["encoding"], v["schemaName"], v["schemaEncoding"]) == \
        ("cdr", "std_msgs/msg/Float64", "ros2msg")
    assert deserialize_message(got["/value"][0][1], Float64).data == 2.5
    assert got["/value"][0][0] >= 1_000 and times and times[0] >= 1_000


def test_a_port_taken_is_one_clear_error() -> None:
    from topofold.viz import VizError

    first = FoxgloveSink(port=0)
    try:
        with pytest.raises(VizError, match=f"cannot serve Foxglove on 127.0.0.1:{first.port}"):
            FoxgloveSink(port=first.port)
    finally:
        first.close()


def test_config_payloads_and_rate() -> None:
    cfg = FoxgloveBridgeConfig(topics="/a, /b", exclude="/b")
    assert cfg.wants("/a") and not cfg.wants("/b") and not cfg.wants("/c")
    assert FoxgloveBridgeConfig(exclude="/camera/.*").wants("/topofold/graph")
    assert not FoxgloveBridgeConfig(exclude="/camera/.*").wants("/camera/color/image_raw")
    with pytest.raises(ValueError, match="not a regex"):
        FoxgloveBridgeConfig(exclude="(")
    with pytest.raises(ValueError, match="not a TCP port"):
        FoxgloveBridgeConfig(port=70000)
    assert payload_schema(encode(flat_jacket_graph())) == "topofold/TopoGraph"
    assert payload_schema("hello 3") is None
    assert payload_schema('{"schema": "topofold/TopoGraph"}') is None  # does not validate
    gate = RateGate(10.0)
    assert [gate.admit(t) for t in (0.0, 0.05, 0.1, 0.15, 0.21)] == [True, False, True, False,
                                                                    True]
    assert all(RateGate(0.0).admit(t) for t in (0.0, 0.0, 0.001))


@pytest.mark.ros
def test_the_bridge_node_forwards_the_live_graph(ros_env) -> None:
    procs = [subprocess.Popen([sys.executable, str(HELPERS / "topic_publisher.py"), topic,
                               "20", kind], env=ros_env)
             for topic, kind in (("/topofold/graph", "graph"), ("/value", "float"),
                                 ("/chatter", "text"))]
    bridge = subprocess.Popen([sys.executable, "-m", "topofold.ros.foxglove_bridge",
                               "--ros-args", "-p", "port:=0", "-p", "exclude:=/value"],
                              env=ros_env, stderr=subprocess.PIPE, text=True)
    procs.append(bridge)
    try:
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in bridge.stderr],
                         daemon=True).start()  # reads (and drains) the bridge's log
        port, deadline = None, time.monotonic() + 30
        while port is None and time.monotonic() < deadline:
            try:
                m = re.search(r"ws://127\.0\.0\.1:(\d+)", lines.get(timeout=1.0))
            except queue.Empty:
                continue
            port = int(m.group(1)) if m else None
        assert port, "the bridge did not say its port within 30 s"
        channels, got, _, advertised = foxglove_client.collect(
            port, ["/topofold/graph", "/chatter"], graph_shows="/value", timeout_s=60)
        assert channels["/topofold/graph"]["encoding"] == "json"
        assert decode(got["/topofold/graph"][0][1]).nodes == flat_jacket_graph().nodes
        # a String that is not a TopoFold payload goes as it is, CDR with its definition
        chatter = channels["/chatter"]
        assert (chatter["encoding"], chatter["schemaName"]) == ("cdr", "std_msgs/msg/String")
        assert deserialize_message(got["/chatter"][0][1], String).data.startswith("hello ")
        # an excluded topic is not advertised, though the bridge has seen its publisher (its
        # connection graph lists it)
        assert "/value" not in advertised and "/topofold/graph" in advertised
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
