"""Tests of ``topofold launch``: profile validation (pure), supervision, and the demo node graph.

Supervision tests use a tiny non-ROS ``fake_node`` module written to tmp_path (fast and exact);
the ``ros``-marked tests run the real demo talker and listener over DDS on a private domain and
wait for log lines, never for fixed times.
"""

from __future__ import annotations

import io
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from topofold.cli import main as topofold_main
from topofold.launch.errors import LaunchError
from topofold.launch.profile import (
    list_profile_files,
    load_profile,
    node_command,
    parse_override,
    render_param_value,
    with_overrides,
)
from topofold.launch.supervisor import ProcessSpec, Supervisor, SupervisorConfig

REPO = Path(__file__).resolve().parent.parent
ROS_WS = REPO / "ros_ws"
STOP_LIMIT_S = 5.0  # the whole stop after SIGINT must end within this
LINE_TIMEOUT_S = 30.0  # generous: discovery plus imports on a busy 2-core machine

# A stand-in node: behaviour from FAKE_* variables, so supervision is tested without DDS.
FAKE_NODE = '''
import os, signal, sys, time
from pathlib import Path

name = os.environ.get("FAKE_NAME", "fake")
log = os.environ.get("FAKE_LOG")

def on_sigint(signum, frame):
    if log:
        with open(log, "a") as f:
            f.write(f"{name} SIGINT\\n")
    sys.exit(0)

signal.signal(signal.SIGINT, on_sigint)
for sig in os.environ.get("FAKE_IGNORE", "").split(","):
    if sig:
        signal.signal(getattr(signal, "SIG" + sig), signal.SIG_IGN)
if os.environ.get("FAKE_READY"):
    Path(os.environ["FAKE_READY"]).touch()
print(f"{name} up, args {sys.argv[1:]}", flush=True)
for path in filter(None, os.environ.get("FAKE_WAIT_FOR", "").split(",")):
    while not Path(path).exists():
        time.sleep(0.01)
if "FAKE_EXIT" in os.environ:
    time.sleep(float(os.environ.get("FAKE_SLEEP_S", "0")))
    print(f"{name} exiting", flush=True)
    sys.exit(int(os.environ["FAKE_EXIT"]))
while True:
    time.sleep(1.0)
'''


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live (not zombie) process."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


class LaunchRun:
    """A ``topofold launch`` subprocess whose output is collected line by line."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "topofold.cli", "launch", *args], cwd=REPO, env=env,
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    @property
    def output(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def wait_line(self, pattern: str, timeout_s: float = LINE_TIMEOUT_S,
                  count: int = 1) -> list[re.Match[str]]:
        """The first ``count`` lines matching ``pattern``; fails with the output on timeout."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                matches = [m for m in map(regex.search, self.lines) if m]
                if len(matches) >= count:
                    return matches[:count]
                remaining = deadline - time.monotonic()
                ended = self.proc.poll() is not None and not self._reader.is_alive()
                if remaining <= 0 or ended:
                    pytest.fail(f"no {count} line(s) matching {pattern!r} within {timeout_s} s; "
                                f"output:\n" + "\n".join(self.lines))
                self._cond.wait(min(remaining, 0.2))

    def pids(self) -> dict[str, list[int]]:
        """Pids of every ``[launch] started NAME pid N`` line so far, by name."""
        found: dict[str, list[int]] = {}
        for m in map(re.compile(r"^\[launch\] started (\w+) pid (\d+)$").match, self.lines):
            if m:
                found.setdefault(m[1], []).append(int(m[2]))
        return found

    def wait_exit(self, timeout_s: float = 15.0) -> int:
        """The launcher's exit code, once its output is read to the end."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launcher still running after {timeout_s} s; output:\n{self.output}")
        self._reader.join(5.0)
        return code

    def stop_and_time(self) -> tuple[int, float]:
        """SIGINT the launcher: (exit code, seconds until it exited)."""
        start = time.monotonic()
        self.proc.send_signal(signal.SIGINT)
        code = self.wait_exit(timeout_s=STOP_LIMIT_S + 5.0)
        return code, time.monotonic() - start

    def kill_everything(self) -> None:
        """Cleanup after a failed test: no launcher or child outlives it."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for pids in self.pids().values():
            for pid in pids:
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def launch(ros_env: dict[str, str]) -> Iterator[Callable[..., LaunchRun]]:
    """Start ``topofold launch ARGS...`` on the private domain; everything is killed after."""
    runs: list[LaunchRun] = []

    def start(*args: str) -> LaunchRun:
        run = LaunchRun(list(args), ros_env)
        runs.append(run)
        return run

    yield start
    for run in runs:
        run.kill_everything()


@pytest.fixture
def fake_path(tmp_path: Path) -> Path:
    """A folder holding ``fake_node.py``, to put on a node's PYTHONPATH."""
    folder = tmp_path / "fake"
    folder.mkdir()
    (folder / "fake_node.py").write_text(FAKE_NODE)
    return folder


def write_profile(tmp_path: Path, text: str, name: str = "profile.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def fake_node(name: str, fake_path: Path, extra: str = "", **env: object) -> str:
    """A profile node entry running fake_node with FAKE_* variables."""
    variables = {"PYTHONPATH": str(fake_path), "FAKE_NAME": name,
                 **{f"FAKE_{k.upper()}": str(v) for k, v in env.items()}}
    env_text = ", ".join(f"{k}: {str(v)!r}" for k, v in variables.items())
    return f"  - {{name: {name}, module: fake_node, env: {{{env_text}}}{extra}}}\n"


# --------------------------------------------------------------------------- profiles (pure)

@pytest.mark.parametrize("path", list_profile_files(ROS_WS), ids=lambda p: p.stem)
def test_shipped_profiles_are_valid(path: Path) -> None:
    profile = load_profile(str(path), ROS_WS)
    assert profile.description and profile.nodes


def test_talk_listen_profile_by_name() -> None:
    profile = load_profile("talk_listen", ROS_WS)
    assert [n.name for n in profile.nodes] == ["talker", "listener"]
    assert profile.node("talker").module == "topofold.nodes.demo_talker"


def test_node_command_renders_every_part(tmp_path: Path) -> None:
    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "t.yaml").write_text("talker:\n  ros__parameters: {count: 1}\n")
    path = write_profile(tmp_path, """\
        description: all the parts
        nodes:
          - name: talker
            module: topofold.nodes.demo_talker
            parameters: {rate_hz: 2.0, enabled: true, ids: [1, 2], limits: {max: 3}}
            params_file: config/t.yaml
            remappings: {chatter: /demo/chatter}
        """)
    spec = load_profile(str(path), ros_ws=tmp_path).nodes[0]
    argv = node_command(spec, python="PY")
    params_file = str((tmp_path / "config" / "t.yaml").resolve())
    # the file first: rcl lets later rules win, so inline parameters override the file
    assert argv == ("PY", "-m", "topofold.nodes.demo_talker", "--ros-args",
                    "-r", "__node:=talker", "--params-file", params_file,
                    "-p", "rate_hz:=2.0", "-p", "enabled:=true", "-p", "ids:=[1, 2]",
                    "-p", "limits.max:=3", "-r", "chatter:=/demo/chatter")


@pytest.mark.parametrize(("value", "literal"), [
    (True, "true"), (False, "false"), (3, "3"), (2.0, "2.0"), (1e-9, "1e-09"),
    ("hello world", "hello world"), ("/chatter", "/chatter"),
    ("true", "'true'"), ("1.5", "'1.5'"), ("a: b", "'a: b'"), ("", "''"), ("it's", "'it''s'"),
    ((1, 2, 3), "[1, 2, 3]"), ((True, False), "[true, false]"), (("a", "b c"), "['a', 'b c']"),
    ((0.5, 1.0), "[0.5, 1.0]"),
])
def test_param_values_render_as_ros_literals(value: object, literal: str) -> None:
    assert render_param_value(value) == literal  # type: ignore[arg-type]


BAD_PROFILES = [
    ("- just a list\n", ["a profile is a mapping"]),
    ("nodes: [{name: a, module: m}]\n", ["missing key 'description'"]),
    ("description: d\n", ["key 'nodes'", "non-empty list"]),
    ("description: d\nnodes: []\n", ["key 'nodes'"]),
    ("description: d\nnodez: []\n", ["unknown key 'nodez'"]),
    ("description: d\nnodes: [{module: m}]\n", ["nodes[0]", "key 'name'"]),
    ("description: d\nnodes: [{name: 1abc, module: m}]\n", ["key 'name'", "'1abc'"]),
    ("description: d\nnodes: [{name: a}]\n", ["nodes[0] (a)", "key 'module'"]),
    ("description: d\nnodes: [{name: a, module: 'not a module'}]\n", ["key 'module'"]),
    ("description: d\nnodes: [{name: a, module: m, respwan: true}]\n",
     ["nodes[0] (a)", "unknown key 'respwan'"]),
    ("description: d\nnodes: [{name: a, module: m, respawn: 'yes please'}]\n",
     ["key 'respawn'", "true or false"]),
    ("description: d\nnodes: [{name: a, module: m, respawn_delay_s: -1}]\n",
     ["key 'respawn_delay_s'"]),
    ("description: d\nnodes: [{name: a, module: m, respawn: true, exit_shuts_down: true}]\n",
     ["'respawn' and 'exit_shuts_down'"]),
    ("description: d\nnodes: [{name: a, module: m, parameters: [1]}]\n",
     ["key 'parameters'", "mapping"]),
    ("description: d\nnodes: [{name: a, module: m, parameters: {x: [1, a]}}]\n",
     ["key 'parameters': x", "one type"]),
    ("description: d\nnodes: [{name: a, module: m, parameters: {x: null}}]\n",
     ["key 'parameters': x"]),
    ("description: d\nnodes: [{name: a, module: m, params_file: missing.yaml}]\n",
     ["key 'params_file'", "missing.yaml", "does not exist"]),
    ("description: d\nnodes: [{name: a, module: m, remappings: {x: 1}}]\n", ["key 'remappings'"]),
    ("description: d\nnodes: [{name: a, module: m, env: {1X: a}}]\n", ["key 'env'"]),
    ("description: d\nnodes: [{name: a, module: m}, {name: a, module: n}]\n",
     ["nodes[1]", "used twice"]),
    ("description: d\nnodes: [{name: launch, module: m}]\n", ["reserved"]),
    ("description: d\nnodes: [{name: a, module: m\n", ["not valid YAML", "line"]),
]


@pytest.mark.parametrize(("text", "expected"), BAD_PROFILES,
                         ids=[e[0] for _, e in BAD_PROFILES])
def test_profile_errors_name_the_file_and_key(tmp_path: Path, text: str,
                                              expected: list[str]) -> None:
    path = write_profile(tmp_path, text)
    with pytest.raises(LaunchError) as info:
        load_profile(str(path), ros_ws=tmp_path)
    message = str(info.value)
    assert str(path) in message
    for part in expected:
        assert part in message


def test_unknown_profile_lists_the_known_ones() -> None:
    with pytest.raises(LaunchError, match=r"no profile named 'nope'.*talk_listen"):
        load_profile("nope", ROS_WS)


def test_overrides_parse_yaml_and_replace_parameters() -> None:
    assert parse_override("talker.rate_hz:=20") == ("talker", "rate_hz", 20)
    assert parse_override("talker.a.b:=[1, 2]") == ("talker", "a.b", (1, 2))
    assert parse_override("talker.name:=hi") == ("talker", "name", "hi")
    profile = with_overrides(load_profile("talk_listen", ROS_WS),
                             ["talker.rate_hz:=20", "listener.exit_after:=3"])
    assert dict(profile.node("talker").parameters) == {"rate_hz": 20}
    assert dict(profile.node("listener").parameters) == {"exit_after": 3}


def test_a_star_override_sets_the_parameter_on_every_node_that_names_it() -> None:
    profile = with_overrides(load_profile("perception", ROS_WS),
                             ["*.calibration:=cam.yaml", "extractor.calibration:=other.yaml"])
    calibrations = {spec.name: spec.parameters.get("calibration") for spec in profile.nodes}
    assert calibrations == {"camera_bridge": "cam.yaml", "extractor": "other.yaml",
                            "tracker": "cam.yaml", "dynamics": None}


@pytest.mark.parametrize(("override", "expected"), [
    ("nobody.rate_hz:=1", "node 'nobody' is not in profile talk_listen"),
    ("*.calibration:=x.yaml", "no node of profile talk_listen names the parameter"),
    ("talker.rate_hz=1", "expected NODE.PARAM:=VALUE"),
    ("rate_hz:=1", "expected NODE.PARAM:=VALUE"),
    ("talker.x:={a: 1}", "a parameter is a bool, int, float, string or a list"),
])
def test_bad_overrides_are_clear_errors(override: str, expected: str) -> None:
    with pytest.raises(LaunchError, match=re.escape(expected)):
        with_overrides(load_profile("talk_listen", ROS_WS), [override])


def test_cli_unknown_node_in_override_exits_non_zero(capsys: pytest.CaptureFixture[str]) -> None:
    code = topofold_main(["launch", "talk_listen", "-p", "nobody.rate_hz:=20"])
    err = capsys.readouterr().err
    assert code != 0
    assert "node 'nobody' is not in profile talk_listen" in err
    assert "talker, listener" in err


def test_cli_show_prints_resolved_commands(capsys: pytest.CaptureFixture[str],
                                           tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    code = topofold_main(["launch", "talk_listen", "--show", "-p", "talker.rate_hz:=20",
                          "--domain-id", "17", "--record", str(bag)])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    assert "ROS_DOMAIN_ID=17" in out[1] and "ROS_AUTOMATIC_DISCOVERY_RANGE=" in out[1]
    assert [line.split(":")[0] for line in out[2:]] == ["talker", "listener", "recorder"]
    assert "-m topofold.nodes.demo_talker --ros-args -r __node:=talker -p rate_hz:=20" in out[2]
    assert out[4].endswith(f"-m topofold.cli bag record -a -o {bag}  # stopped last")
    assert not bag.exists()


def test_cli_rejects_bad_domain_id(capsys: pytest.CaptureFixture[str]) -> None:
    assert topofold_main(["launch", "talk_listen", "--show", "--domain-id", "300"]) == 1
    assert "--domain-id must be in 0..232" in capsys.readouterr().err


def test_cli_list_describes_profiles(capsys: pytest.CaptureFixture[str]) -> None:
    assert topofold_main(["launch", "--list"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^talk_listen +demo talker and listener", out, re.MULTILINE)


def test_launch_core_does_not_import_ros() -> None:
    code = ("import sys, topofold.launch.cli, topofold.launch.supervisor, "
            "topofold.launch.profile; "
            "bad = [m for m in sys.modules if m.startswith('rclpy') or m.endswith('_msgs')]; "
            "sys.exit(f'imported {bad}' if bad else 0)")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                            text=True, timeout=30)
    assert result.returncode == 0, result.stderr


# --------------------------------------------------------------- supervision (fake nodes)

def test_all_processes_exiting_zero_ends_the_launch_with_zero(
        launch: Callable[..., LaunchRun], tmp_path: Path, fake_path: Path) -> None:
    path = write_profile(tmp_path, "description: two short jobs\nnodes:\n"
                         + fake_node("quick", fake_path, exit=0)
                         + fake_node("slow", fake_path, exit=0, sleep_s=0.5))
    run = launch(str(path))
    assert run.wait_exit() == 0
    assert "[quick] quick up, args ['--ros-args', '-r', '__node:=quick']" in run.output
    assert "[launch] process quick" in run.output and "finished cleanly" in run.output
    assert run.output.index("process quick") < run.output.index("process slow")
    assert "all processes exited cleanly" in run.output


def test_non_zero_exit_stops_the_others_and_fails(
        launch: Callable[..., LaunchRun], tmp_path: Path, fake_path: Path) -> None:
    path = write_profile(tmp_path, "description: one crash\nnodes:\n"
                         + fake_node("steady", fake_path)
                         + fake_node("crasher", fake_path, exit=3, sleep_s=0.3))
    run = launch(str(path))
    assert run.wait_exit() == 1
    assert re.search(r"ERROR: process crasher died \(pid \d+, exit code 3", run.output)
    # the crasher's last line is printed before the launcher reports its death
    assert run.output.index("[crasher] crasher exiting") < run.output.index("died")
    assert not _alive(run.pids()["steady"][0])


def test_respawn_restarts_a_node(launch: Callable[..., LaunchRun], tmp_path: Path,
                                 fake_path: Path) -> None:
    path = write_profile(
        tmp_path, "description: respawning crasher\nnodes:\n"
        + fake_node("flaky", fake_path, exit=3, extra=", respawn: true, respawn_delay_s: 0.1"))
    run = launch(str(path))
    run.wait_line(r"^\[launch\] started flaky pid \d+$", count=3)
    assert "respawning in 0.1 s" in run.output
    assert len(set(run.pids()["flaky"])) >= 3
    code, _ = run.stop_and_time()
    assert code == 0
    assert "died" not in run.output


def test_stop_escalates_to_sigterm_and_sigkill_within_the_limit(
        launch: Callable[..., LaunchRun], tmp_path: Path, fake_path: Path) -> None:
    ready = tmp_path / "ready"
    path = write_profile(tmp_path, "description: stubborn nodes\nnodes:\n"
                         + fake_node("deaf", fake_path, ignore="INT", ready=ready)
                         + fake_node("deafer", fake_path, ignore="INT,TERM", ready=f"{ready}2"))
    run = launch(str(path))
    deadline = time.monotonic() + LINE_TIMEOUT_S
    while not (ready.exists() and Path(f"{ready}2").exists()):
        assert time.monotonic() < deadline and run.proc.poll() is None, run.output
        time.sleep(0.02)
    code, elapsed = run.stop_and_time()
    assert code == 0
    assert elapsed < STOP_LIMIT_S
    assert "deaf, deafer still running after SIGINT, escalating to SIGTERM" in run.output
    assert "deafer still running, sending SIGKILL" in run.output
    assert not any(_alive(p) for pids in run.pids().values() for p in pids)


def test_stop_last_process_is_stopped_after_the_others(tmp_path: Path, fake_path: Path) -> None:
    log, ready = tmp_path / "stops.log", tmp_path / "ready"

    def spec(name: str, **env: str) -> ProcessSpec:
        return ProcessSpec(
            name=name, argv=(sys.executable, "-m", "fake_node"),
            env={"PYTHONPATH": str(fake_path), "FAKE_NAME": name, "FAKE_LOG": str(log), **env},
            stop_last=name == "recorder", exit_shuts_down=name == "job")

    specs = [spec("node", FAKE_READY=f"{ready}.node"),
             spec("recorder", FAKE_READY=f"{ready}.recorder"),
             spec("job", FAKE_EXIT="0", FAKE_WAIT_FOR=f"{ready}.node,{ready}.recorder")]
    out = io.StringIO()
    code = Supervisor(specs, SupervisorConfig(), out=out).run()
    assert code == 0, out.getvalue()
    assert log.read_text().splitlines() == ["node SIGINT", "recorder SIGINT"]
    assert out.getvalue().index("started recorder") < out.getvalue().index("started node")


# ------------------------------------------------------------------ demo graph over DDS

@pytest.mark.ros
def test_talk_listen_runs_and_sigint_stops_everything(
        launch: Callable[..., LaunchRun]) -> None:
    run = launch("talk_listen", "-p", "talker.rate_hz:=10")
    run.wait_line(r"^\[listener\] .*heard: hello world: \d+")
    pids = run.pids()
    assert set(pids) == {"talker", "listener"}
    code, elapsed = run.stop_and_time()
    assert code == 0, run.output
    assert elapsed < STOP_LIMIT_S
    assert not any(_alive(p) for p in (pids["talker"][0], pids["listener"][0]))
    assert "[launch] received SIGINT, shutting down" in run.output
    assert "died" not in run.output


@pytest.mark.ros
def test_killed_node_fails_the_launch_and_is_named(launch: Callable[..., LaunchRun]) -> None:
    run = launch("talk_listen", "-p", "talker.rate_hz:=10")
    run.wait_line(r"^\[listener\] .*heard: ")
    pids = run.pids()
    os.kill(pids["talker"][0], signal.SIGKILL)
    assert run.wait_exit() == 1
    assert re.search(rf"ERROR: process talker died \(pid {pids['talker'][0]}, "
                     r"killed by signal SIGKILL", run.output)
    assert not _alive(pids["listener"][0])


@pytest.mark.ros
def test_parameter_override_reaches_the_node(launch: Callable[..., LaunchRun],
                                             tmp_path: Path) -> None:
    path = write_profile(tmp_path, """\
        description: a talker alone
        nodes:
          - {name: talker, module: topofold.nodes.demo_talker, parameters: {rate_hz: 2.0}}
        """)
    # count makes the talker end by itself: every node exited 0 -> the launch returns 0
    run = launch(str(path), "-p", "talker.rate_hz:=20", "-p", "talker.count:=3")
    assert run.wait_exit(timeout_s=LINE_TIMEOUT_S) == 0, run.output
    assert re.search(r"^\[talker\] .*at rate_hz=20 \(count=3\)", run.output, re.MULTILINE)
    assert len(re.findall(r"publishing: hello world", run.output)) == 3


@pytest.mark.ros
def test_exit_shuts_down_node_ends_the_launch(launch: Callable[..., LaunchRun],
                                              tmp_path: Path) -> None:
    path = write_profile(tmp_path, """\
        description: the listener ends the launch after 3 messages
        nodes:
          - {name: talker, module: topofold.nodes.demo_talker, parameters: {rate_hz: 20.0}}
          - name: listener
            module: topofold.nodes.demo_listener
            parameters: {exit_after: 3}
            exit_shuts_down: true
        """)
    run = launch(str(path))
    assert run.wait_exit(timeout_s=LINE_TIMEOUT_S) == 0, run.output
    assert len(re.findall(r"^\[listener\] .*heard: ", run.output, re.MULTILINE)) == 3
    assert "listener has exit_shuts_down, shutting down" in run.output
    assert not _alive(run.pids()["talker"][0])


def test_a_bag_replaces_the_camera_bridge_and_ends_the_launch(tmp_path: Path) -> None:
    from topofold.launch.cli import PLAYER_NAME, REPLAY_TOPICS, process_specs

    profile = load_profile("perception")
    assert profile.node("camera_bridge").replaced_by_bag
    live = [s.name for s in process_specs(profile, None)]
    assert live == ["camera_bridge", "extractor", "tracker", "dynamics"]
    with pytest.raises(LaunchError, match="not a bag folder"):
        process_specs(profile, None, bag=str(tmp_path))
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    specs = process_specs(profile, str(tmp_path / "rec"), "/camera/.*", bag=str(tmp_path))
    names = [s.name for s in specs]
    assert "camera_bridge" not in names and names[-2:] == [PLAYER_NAME, "recorder"]
    player = specs[names.index(PLAYER_NAME)]
    assert player.exit_shuts_down and set(REPLAY_TOPICS) <= set(player.argv)
    assert specs[-1].argv[-2:] == ("--exclude", "/camera/.*")


def test_the_replay_profile_needs_a_bag_and_plays_it_in_lockstep(tmp_path: Path) -> None:
    from topofold.launch.cli import PLAYER_NAME, RECORDER_NODE_NAME, process_specs

    profile = load_profile("replay")
    assert profile.replay_lockstep_on == "/topofold/graph"
    with pytest.raises(LaunchError, match="replays a recorded run: give it one with --bag"):
        process_specs(profile, None)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    specs = process_specs(profile, str(tmp_path / "rec"), bag=str(tmp_path))
    argv = next(s for s in specs if s.name == PLAYER_NAME).argv
    assert argv[argv.index("--lockstep") + 1] == "/topofold/graph"
    # every node of the profile, and the recorder, is up before the first frame
    waited = argv[argv.index("--wait-for-nodes") + 1].split(",")
    assert waited == ["extractor", "tracker", "dynamics", RECORDER_NODE_NAME]
    assert "--lockstep" not in next(s for s in process_specs(
        load_profile("perception"), None, bag=str(tmp_path)) if s.name == PLAYER_NAME).argv
    bad = tmp_path / "bad.yaml"
    bad.write_text("description: x\nreplay: {lockstep_on: topofold/graph}\n"
                   "nodes: [{name: a, module: m}]\n")
    with pytest.raises(LaunchError, match="'lockstep_on' must be an absolute topic"):
        load_profile(str(bad))


def test_with_adds_a_profiles_nodes_and_overrides_reach_them(capsys) -> None:
    code = topofold_main(["launch", "sim_fold", "--with", "foxglove", "--show",
                          "-p", "foxglove_bridge.port:=9000"])
    out = capsys.readouterr().out.splitlines()
    assert code == 0
    names = [line.split(":")[0] for line in out[2:]]
    assert names[-1] == "foxglove_bridge" and names[:-1] == [
        n.name for n in load_profile("sim_fold").nodes]
    assert "-m topofold.ros.foxglove_bridge" in out[-1] and "-p port:=9000" in out[-1]
    # a node name once only, and no replay profile as an extra
    assert topofold_main(["launch", "sim_fold", "--with", "sim", "--show"]) == 1
    assert "a node named 'sim' is already in the launch" in capsys.readouterr().err
    assert topofold_main(["launch", "sim_fold", "--with", "replay", "--show"]) == 1
    assert "a replay profile runs on its own" in capsys.readouterr().err


def test_the_main_job_can_serve_itself_to_foxglove() -> None:
    import argparse

    from topofold.mainjob import MainJobError, add_arguments, launch_command

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    plain = launch_command(parser.parse_args([]), Path("bag"), 7)
    assert "--with" not in plain
    cmd = launch_command(parser.parse_args(["--foxglove"]), Path("bag"), 7)
    assert cmd[cmd.index("--with") + 1] == "foxglove"
    assert "foxglove_bridge.port:=8765" in cmd
    cmd = launch_command(parser.parse_args(["--foxglove", "9001"]), Path("bag"), 7)
    assert "foxglove_bridge.port:=9001" in cmd
    # a port taken stops the main job before it starts, saying what to do
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(MainJobError, match=f"--foxglove {port}: the port is in use"):
            launch_command(parser.parse_args(["--foxglove", str(port)]), Path("bag"), 7)
