"""Tests of ``topofold bag``: the ROS-free core (writer, reader, recovery, metadata, info, timing)
and record / info / play / reindex across real processes over DDS."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from topofold.bag import BagError, BagReader, BagWriter, QosProfile, WriterConfig
from topofold.bag.info import format_duration, format_info, format_size
from topofold.bag.metadata import INFINITE_NS, BagMetadata, qos_list_from_yaml, read_metadata
from topofold.bag.playback import PlaybackClock, PlayConfig, playback_qos
from topofold.bag.reader import scan_file
from topofold.bag.recording import RecordConfig, choose_topics
from topofold.bag.reindex import reindex
from topofold.cli import main as topofold_main

REPO = Path(__file__).resolve().parent.parent
PEER = REPO / "tests" / "helpers" / "bag_peer.py"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
CHATTER, IMAGE = "/chatter", "/camera/image"
STRING_T, IMAGE_T = "std_msgs/msg/String", "sensor_msgs/msg/Image"
WIDTH, HEIGHT = 64, 48  # as tests/helpers/bag_peer.py publishes
T0_NS = 1_700_000_000_000_000_000
STEP_NS = 10_000_000
TIMEOUT_S = 30.0
N = 20


# ----------------------------------------------------------------------------- expected messages

def string_cdr(i: int) -> bytes:
    """The i-th /chatter message of the peer, serialized."""
    msg = TYPESTORE.types[STRING_T](data=f"hello {i}")
    return bytes(TYPESTORE.serialize_cdr(msg, STRING_T))


def image_cdr(i: int) -> bytes:
    """The i-th /camera/image message of the peer (64x48 rgb8 ramp shifted by i), serialized."""
    types = TYPESTORE.types
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=1000 + i, nanosec=1000 * i),
        frame_id="camera_color_optical")
    data = ((np.arange(WIDTH * HEIGHT * 3) + i) % 256).astype(np.uint8)
    msg = types[IMAGE_T](header=header, height=HEIGHT, width=WIDTH, encoding="rgb8",
                         is_bigendian=0, step=WIDTH * 3, data=data)
    return bytes(TYPESTORE.serialize_cdr(msg, IMAGE_T))


def assert_peer_messages(messages: list[tuple[str, object]], count: int) -> None:
    """Deserialized (topic, message) pairs are the peer's ``count`` messages of each, in order."""
    strings = [m for t, m in messages if t == CHATTER]
    images = [m for t, m in messages if t == IMAGE]
    assert [m.data for m in strings] == [f"hello {i}" for i in range(count)]
    assert len(images) == count
    for i, m in enumerate(images):
        assert (m.width, m.height, m.encoding, m.header.stamp.sec) == (WIDTH, HEIGHT, "rgb8",
                                                                        1000 + i)
        np.testing.assert_array_equal(m.data, (np.arange(WIDTH * HEIGHT * 3) + i) % 256)


def read_with_rosbags(bag: Path) -> list[tuple[str, object]]:
    """Every message of ``bag`` as rosbags deserializes it, in log-time order."""
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return [(c.topic, reader.deserialize(raw, c.msgtype))
                for c, _, raw in reader.messages()]


def write_bag(path: Path, count: int, flush_every: int | None = None,
              config: WriterConfig | None = None) -> list[tuple[str, int, bytes]]:
    """A bag of ``count`` strings and images at 10 ms steps; chunk finished every
    ``flush_every`` messages when given. Returns (topic, log time ns, cdr) as written."""
    written = []
    reliable = (QosProfile(history="unknown", depth=0),)
    with BagWriter(path, config or WriterConfig(flush_interval_s=3600)) as writer:
        writer.add_topic(CHATTER, STRING_T, reliable)
        writer.add_topic(IMAGE, IMAGE_T, reliable)
        for i in range(count):
            for k, (topic, data) in enumerate(((CHATTER, string_cdr(i)), (IMAGE, image_cdr(i)))):
                t = T0_NS + (2 * i + k) * STEP_NS
                writer.write(topic, data, t)
                written.append((topic, t, data))
                if flush_every and len(written) % flush_every == 0:
                    writer.flush()
    return written


def run_cli(*args: str, env: dict[str, str] | None = None,
            timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    """``topofold ARGS`` in a child process."""
    return subprocess.run([sys.executable, "-m", "topofold.cli", *args], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=timeout, check=False)


# ------------------------------------------------------------------------------ core unit tests

@pytest.mark.parametrize("chunk_size", [1024, 512 * 1024], ids=["many-chunks", "one-chunk"])
def test_writer_reader_round_trip(tmp_path: Path, chunk_size: int) -> None:
    bag = tmp_path / "bag"
    written = write_bag(bag, 12, config=WriterConfig(chunk_size_bytes=chunk_size))

    reader = BagReader(bag)
    assert reader.clean and not reader.problems
    meta = reader.metadata
    assert meta.message_count == 24
    assert {t.name: t.message_count for t in meta.topics} == {CHATTER: 12, IMAGE: 12}
    assert meta.starting_time_ns == T0_NS and meta.duration_ns == 23 * STEP_NS
    got = [(m.topic, m.log_time_ns, m.data) for m in reader.messages()]
    assert got == written
    assert [m.data for m in reader.messages([IMAGE], T0_NS + 12 * STEP_NS)] == [
        d for t, ts, d in written if t == IMAGE and ts >= T0_NS + 12 * STEP_NS]
    assert_peer_messages(read_with_rosbags(bag), 12)


def test_metadata_yaml_is_rosbag2_v9(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    write_bag(bag, 3)
    text = (bag / "metadata.yaml").read_text()
    info = yaml.safe_load(text)["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["ros_distro"] == "jazzy" and info["custom_data"] is None
    assert info["relative_file_paths"] == ["bag_0.mcap"]
    assert info["files"][0]["message_count"] == 6
    topic = info["topics_with_message_count"][0]["topic_metadata"]
    assert topic["serialization_format"] == "cdr"
    assert topic["type_description_hash"].startswith("RIHS01_")
    qos = topic["offered_qos_profiles"][0]
    assert qos["reliability"] == "reliable" and qos["history"] == "unknown"
    assert qos["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    # yaml-cpp layout: sequences indented under their key, "" and ~ as rosbag2 writes them
    assert "\n  topics_with_message_count:\n    - topic_metadata:\n" in text
    assert '\n  compression_format: ""\n' in text and "\n  custom_data: ~\n" in text
    assert read_metadata(bag / "metadata.yaml") == BagMetadata.from_mapping(info)


def test_mcap_is_ros2_profile_with_msgdefs(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bag = tmp_path / "bag"
    write_bag(bag, 2)
    with (bag / "bag_0.mcap").open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        assert b"\n" + b"=" * 80 + b"\nMSG: std_msgs/Header\n" in schemas[IMAGE_T].data
        channel = next(c for c in summary.channels.values() if c.topic == IMAGE)
        assert channel.message_encoding == "cdr"
        assert qos_list_from_yaml(channel.metadata["offered_qos_profiles"])[0].depth == 0
    assert _rosbag2_record(bag / "bag_0.mcap")["version"] == 9


def test_qos_versions_8_and_9() -> None:
    v8 = ("- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n  deadline:\n    sec: "
          "2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 0\n    nsec: 5\n"
          "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 1\n    nsec: 0\n"
          "  avoid_ros_namespace_conventions: false\n")
    (qos,) = qos_list_from_yaml(v8)
    assert (qos.history, qos.reliability, qos.durability) == ("unknown", "best_effort",
                                                              "transient_local")
    assert qos.deadline_ns == INFINITE_NS and qos.lifespan_ns == 5
    assert qos.liveliness_lease_duration_ns == 1_000_000_000
    assert qos_list_from_yaml([qos.to_yaml()]) == (qos,)
    with pytest.raises(BagError, match="reliability"):
        qos_list_from_yaml([{**qos.to_yaml(), "reliability": "sometimes"}])


def test_writer_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "bag").mkdir()
    with pytest.raises(BagError, match="already exists"):
        BagWriter(tmp_path / "bag").open()
    assert topofold_main(["bag", "record", "-o", str(tmp_path / "bag"), "/chatter"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0]


def _rosbag2_record(mcap: Path) -> dict:
    """The metadata rosbag2 reads from the MCAP itself (it gives the QoS format version)."""
    from mcap.reader import make_reader

    with mcap.open("rb") as f:
        record = next(r for r in make_reader(f).iter_metadata() if r.name == "rosbag2")
    return yaml.safe_load(record.metadata["serialized_metadata"])


def _chunk_ends(mcap: Path) -> list[int]:
    from mcap.reader import make_reader

    with mcap.open("rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    return sorted(c.chunk_start_offset + c.chunk_length for c in indexes)


@pytest.mark.parametrize("cut_fraction", [0.05, 0.4, 0.75, 0.97])
def test_truncated_bag_is_read_to_last_chunk_and_reindexed(tmp_path: Path,
                                                           cut_fraction: float) -> None:
    bag = tmp_path / "bag"
    per_chunk = 4
    written = write_bag(bag, 10, flush_every=per_chunk)
    mcap = bag / "bag_0.mcap"
    (bag / "metadata.yaml").unlink()
    ends = _chunk_ends(mcap)
    data = mcap.read_bytes()
    cut = int(len(data) * cut_fraction)
    mcap.write_bytes(data[:cut])
    expected = written[:per_chunk * sum(end <= cut for end in ends)]

    reader = BagReader(bag)
    assert not reader.clean
    assert any("not closed cleanly" in p for p in reader.problems)
    assert reader.metadata.message_count == len(expected)
    assert [(m.topic, m.log_time_ns, m.data) for m in reader.messages()] == expected
    assert "Status:" in format_info(reader.metadata, reader.size_bytes, reader.problems)

    report = reindex(bag)
    assert f"recovered {len(expected)} messages" in report.notes[0]
    assert (bag / "bag_0.mcap.orig").read_bytes() == data[:cut]
    fixed = BagReader(bag)
    assert fixed.clean and fixed.metadata.message_count == len(expected)
    assert _rosbag2_record(bag / "bag_0.mcap")["message_count"] == len(expected)
    with AnyReader([bag], default_typestore=TYPESTORE) as any_reader:
        assert [(c.topic, t, bytes(raw)) for c, t, raw in any_reader.messages()] == expected


def test_corrupt_chunk_is_an_error_naming_the_file(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    write_bag(bag, 10, flush_every=4)
    mcap = bag / "bag_0.mcap"
    data = bytearray(mcap.read_bytes())
    data[_chunk_ends(mcap)[1] - 50] ^= 0xFF  # inside the second chunk's messages
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r"bag_0\.mcap: corrupt MCAP data"):
        list(BagReader(bag).messages())
    scan = scan_file(mcap)
    assert not scan.clean and scan.message_count == 4 and "corrupt chunk record" in scan.problem


@pytest.mark.parametrize(("damage", "expected"), [
    ("not-a-bag", r"bag: not a bag \(no metadata\.yaml and no \.mcap file in it\)"),
    ("missing", r"bag: no such bag"),
    ("garbage-mcap", r"bag_0\.mcap: not an MCAP file \(does not start with the MCAP magic\)"),
    ("empty-mcap", r"bag_0\.mcap: not an MCAP file \(is empty\)"),
    ("truncated", r"bag_0\.mcap: truncated at byte \d+: a chunk record .* metadata\.yaml lists 8 "
                  r"messages, 0 are readable \(run `topofold bag reindex .*bag` to keep"),
    ("bad-yaml", r"metadata\.yaml: not valid YAML at line 2$"),
    ("not-metadata", r"metadata\.yaml: lacks the field 'topics_with_message_count'$"),
    ("missing-file", r"bag_0\.mcap: listed in metadata\.yaml but missing$"),
])
def test_bad_bags_give_one_clear_line(tmp_path: Path, damage: str, expected: str) -> None:
    bag = tmp_path / "bag"
    if damage == "not-a-bag":
        bag.mkdir()
        (bag / "notes.txt").write_text("hello")
    elif damage in ("garbage-mcap", "empty-mcap"):
        bag.mkdir()
        (bag / "bag_0.mcap").write_bytes(os.urandom(4096) if damage == "garbage-mcap" else b"")
    elif damage != "missing":
        write_bag(bag, 4)
        mcap, meta = bag / "bag_0.mcap", bag / "metadata.yaml"
        if damage == "truncated":
            mcap.write_bytes(mcap.read_bytes()[:len(mcap.read_bytes()) // 2])
        elif damage == "bad-yaml":
            meta.write_text("rosbag2_bagfile_information: {version: [9\n")
        elif damage == "not-metadata":
            meta.write_text("rosbag2_bagfile_information:\n  version: 9\n")
        elif damage == "missing-file":
            mcap.unlink()
    for verb in ("info", "play"):
        result = run_cli("bag", verb, str(bag))
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 1, result
        assert "Traceback" not in result.stderr
        assert len(lines) == 1 and lines[0].startswith(f"topofold bag: error: {bag}"), lines
        assert re.search(expected, lines[0]), lines[0]


def test_info_layout() -> None:
    assert format_size(512) == "512 B" and format_size(17203) == "16.8 KiB"
    assert format_duration(9_900_149_787) == "9.900149787s"


def test_playback_clock_and_qos() -> None:
    clock = PlaybackClock(bag_start_ns=1_000, wall_start_ns=50, rate=2.0)
    assert clock.wall_time_ns(1_000) == 50 and clock.wall_time_ns(3_000) == 1_050
    assert clock.bag_time_ns(clock.wall_time_ns(7_000)) == 7_000
    assert playback_qos((), 100) == QosProfile(depth=100)
    mixed = (QosProfile(reliability="best_effort"), QosProfile(depth=500))
    assert playback_qos(mixed, 100) == QosProfile(reliability="best_effort", depth=500)
    latched = (QosProfile(history="unknown", depth=0, durability="transient_local"),)
    assert playback_qos(latched, 10) == QosProfile(depth=10, durability="transient_local")
    with pytest.raises(BagError, match="rate"):
        PlayConfig(rate=0)
    with pytest.raises(BagError, match="cannot --loop"):
        PlayConfig(lockstep_topic="/topofold/graph", loop=True)
    with pytest.raises(BagError, match="lockstep_timeout_s"):
        PlayConfig(lockstep_timeout_s=-1)


def test_choose_topics() -> None:
    graph = {"/a": ["std_msgs/msg/String"], "/_hidden": ["std_msgs/msg/String"],
             "/two": ["std_msgs/msg/String", "std_msgs/msg/Bool"], "/quiet": ["x/msg/Y"]}
    published = ["/a", "/_hidden", "/two"]
    every = choose_topics(RecordConfig(all_topics=True), graph, published, [])
    assert [(c.name, bool(c.reason)) for c in every] == [("/a", False), ("/two", True)]
    assert choose_topics(RecordConfig(all_topics=True), graph, published, ["/a", "/two"]) == []
    named = choose_topics(RecordConfig(topics=("/_hidden", "/quiet")), graph, published, [])
    assert [c.name for c in named] == ["/_hidden"]
    with pytest.raises(BagError, match="-a"):
        RecordConfig()


def test_bag_core_does_not_import_ros() -> None:
    code = ("import sys, topofold.bag.cli, topofold.bag.reindex\n"
            "bad = [m for m in sys.modules if m.startswith('rclpy') or m.split('.')[0]"
            ".endswith('_msgs')]\nassert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=TIMEOUT_S)


# ------------------------------------------------------------------- processes over DDS (ros)

class Proc:
    """A child process whose stdout lines are collected by a thread."""

    def __init__(self, args: list[str], env: dict[str, str], stdin: bool = False) -> None:
        self.popen = subprocess.Popen(args, env=env, cwd=REPO, text=True,
                                      stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, pattern: str, timeout: float = TIMEOUT_S) -> str:
        """The first line (seen so far or to come) matching ``pattern``."""
        for line in self.lines:
            if re.search(pattern, line):
                return line
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no line matching {pattern!r} within {timeout} s; "
                                     f"got {self.lines}") from None
            if line is None:
                raise AssertionError(f"process ended before {pattern!r}: {self.lines}, "
                                     f"stderr {self.stderr()}")
            self.lines.append(line)
            if re.search(pattern, line):
                return line

    def send(self, text: str) -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(text)
        self.popen.stdin.flush()

    def finish(self, timeout: float = TIMEOUT_S) -> int:
        """Wait for the exit; returns the exit code with every stdout line collected."""
        code = self.popen.wait(timeout=timeout)
        self._thread.join(timeout=5)
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                return code
            if line is not None:
                self.lines.append(line)

    def stderr(self) -> str:
        return self.popen.stderr.read() if self.popen.poll() is not None else "(running)"


@pytest.fixture
def spawn(ros_env: dict[str, str]) -> Iterator:
    """Start children on the test's private ROS domain; kills the ones left at the end."""
    started: list[Proc] = []

    def start(*args: str, stdin: bool = False) -> Proc:
        proc = Proc([sys.executable, *args], ros_env, stdin=stdin)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.popen.poll() is None:
            proc.popen.kill()
            proc.popen.wait(timeout=10)


def _talk(spawn, recorder: Proc) -> None:
    """Publish N of each message once the recorder has subscribed to both topics."""
    talker = spawn(str(PEER), "talk", str(N), stdin=True)
    recorder.wait_for(re.escape(f"Subscribed to topic '{CHATTER}'"))
    recorder.wait_for(re.escape(f"Subscribed to topic '{IMAGE}'"))
    talker.send("go\n")
    assert talker.finish() == 0 and talker.lines[-1] == f"done {N}", talker.stderr()


@pytest.mark.ros
def test_record_info_play_round_trip(tmp_path: Path, spawn, ros_env: dict[str, str]) -> None:
    bag = tmp_path / "bag"
    recorder = spawn("-m", "topofold.cli", "bag", "record", "-o", str(bag), CHATTER, IMAGE)
    _talk(spawn, recorder)
    recorder.wait_for("^Ready: recording 2 topics")
    recorder.popen.send_signal(signal.SIGINT)
    assert recorder.finish() == 0, recorder.stderr()
    assert recorder.lines[-1] == f"Recorded {2 * N} messages on 2 topics to {bag}"

    info = run_cli("bag", "info", str(bag), env=ros_env)
    assert info.returncode == 0, info.stderr
    assert re.search(r"^Messages: +40$", info.stdout, re.M)
    for topic, msgtype in ((CHATTER, STRING_T), (IMAGE, IMAGE_T)):
        assert (f"Topic: {topic} | Type: {msgtype} | Count: {N} | Serialization Format: cdr"
                in info.stdout)
    recorded = read_with_rosbags(bag)
    assert_peer_messages(recorded, N)
    raw = {t: [m.data for m in BagReader(bag).messages([t])] for t in (CHATTER, IMAGE)}

    listener = spawn(str(PEER), "listen", str(N))
    listener.wait_for("^ready$")
    player = run_cli("bag", "play", str(bag), "--wait-for-subscribers", "1", "--clock", "100",
                     env=ros_env)
    assert player.returncode == 0, player.stderr
    assert player.stdout.strip().splitlines()[-1] == f"Played {2 * N} messages"
    assert listener.finish() == 0, listener.stderr()
    heard = [json.loads(line) for line in listener.lines[1:]]
    for topic in (CHATTER, IMAGE):
        assert [bytes.fromhex(h["data"]) for h in heard if h["topic"] == topic] == raw[topic]
    ticks = [TYPESTORE.deserialize_cdr(bytes.fromhex(h["data"]), "rosgraph_msgs/msg/Clock")
             for h in heard if h["topic"] == "/clock"]
    meta = BagReader(bag).metadata
    assert ticks, "no /clock message"
    for tick in ticks:  # bag time, within the recording
        assert meta.starting_time_ns <= tick.clock.sec * 10**9 + tick.clock.nanosec
        assert tick.clock.sec * 10**9 + tick.clock.nanosec <= meta.end_time_ns


@pytest.mark.ros
def test_killed_recorder_bag_is_recovered(tmp_path: Path, spawn, ros_env: dict[str, str]) -> None:
    bag = tmp_path / "bag"
    recorder = spawn("-m", "topofold.cli", "bag", "record", "-a", "-o", str(bag),
                     "--flush-interval", "0.2")
    recorder.wait_for("^Ready: recording all topics")  # the talker's topics appear later
    _talk(spawn, recorder)
    mcap = bag / "bag_0.mcap"
    deadline = time.monotonic() + TIMEOUT_S
    while sum(t.message_count for t in scan_file(mcap).topics
              if t.name in (CHATTER, IMAGE)) < 2 * N:
        assert time.monotonic() < deadline, "recorder did not flush its chunks"
        time.sleep(0.05)
    recorder.popen.kill()
    recorder.finish()
    assert not (bag / "metadata.yaml").exists()

    info = run_cli("bag", "info", str(bag), env=ros_env)
    assert info.returncode == 0, info.stderr
    assert "not closed cleanly" in info.stdout and "metadata.yaml is missing" in info.stdout
    assert f"Topic: {IMAGE} | Type: {IMAGE_T} | Count: {N} |" in info.stdout
    with pytest.raises((OSError, AnyReaderError)):  # rosbags cannot open it as it is
        read_with_rosbags(bag)

    fixed = run_cli("bag", "reindex", str(bag), env=ros_env)
    assert fixed.returncode == 0, fixed.stderr
    assert "recovered" in fixed.stdout and "bag_0.mcap.orig" in fixed.stdout
    assert_peer_messages([(t, m) for t, m in read_with_rosbags(bag) if t in (CHATTER, IMAGE)], N)


@pytest.mark.ros
def test_record_stops_at_duration_and_max_messages(tmp_path: Path, spawn) -> None:
    timed = spawn("-m", "topofold.cli", "bag", "record", "-a", "-o", str(tmp_path / "timed"),
                  "--duration", "0.5")
    counted = spawn("-m", "topofold.cli", "bag", "record", "-o", str(tmp_path / "counted"),
                    "--max-messages", "5", CHATTER, IMAGE)
    talker = spawn(str(PEER), "talk", str(N), stdin=True)
    counted.wait_for("^Ready: recording 2 topics")
    talker.send("go\n")
    assert counted.finish() == 0, counted.stderr()
    assert counted.lines[-1] == f"Recorded 5 messages on 2 topics to {tmp_path / 'counted'}"
    assert BagReader(tmp_path / "counted").metadata.message_count == 5
    assert timed.finish() == 0, timed.stderr()
    assert BagReader(tmp_path / "timed").clean
    talker.finish()


def test_record_all_leaves_out_the_excluded_topics() -> None:
    from topofold.bag.recording import RecordConfig, choose_topics

    graph = {"/camera/depth/image_raw": ["sensor_msgs/msg/Image"],
             "/camera/color/image_raw": ["sensor_msgs/msg/Image"],
             "/topofold/graph": ["std_msgs/msg/String"]}
    cfg = RecordConfig(all_topics=True, exclude="/camera/depth/.*|/topofold/debug/image")
    chosen = [c.name for c in choose_topics(cfg, graph, graph, ())]
    assert chosen == ["/camera/color/image_raw", "/topofold/graph"]
    with pytest.raises(BagError, match="not a regular expression"):
        RecordConfig(all_topics=True, exclude="(")
