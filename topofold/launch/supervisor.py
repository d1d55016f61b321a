"""Process supervision for ``topofold launch``: start, prefix output, respawn, stop in order.

One child process per node, each in its own process group (a terminal's Ctrl-C reaches only the
launcher, which forwards it), stdout and stderr merged and printed line by line as ``[name] ...``.

Stopping (on SIGINT/SIGTERM/SIGHUP to the launcher, a node's death, or the end of the launch):
SIGINT to every child's group, up to ``sigint_grace_s``, then SIGTERM, up to ``sigterm_grace_s``,
then SIGKILL. Processes marked ``stop_last`` (the bag recorder) are stopped only after the others
have gone, so they capture everything, and get ``stop_last_grace_s`` to finalise. A second signal
during the stop skips the current wait.

Exit code of :meth:`Supervisor.run`: 0 after a signal, after every process exited 0, or after a
clean exit of an ``exit_shuts_down`` process; 1 when a process died (non-zero exit or signal)
without ``respawn``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import FrameType, MappingProxyType
from typing import IO, TextIO

from topofold.launch.errors import LaunchError

EXIT_OK = 0
EXIT_NODE_DIED = 1
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@dataclass(frozen=True)
class ProcessSpec:
    """One supervised process: its argv, extra environment and what to do when it exits."""

    name: str
    argv: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))
    respawn: bool = False
    respawn_delay_s: float = 1.0
    exit_shuts_down: bool = False
    # Started first, stopped after all others, not needed for "every process exited 0".
    stop_last: bool = False


@dataclass(frozen=True)
class SupervisorConfig:
    """Timing of the supervisor; the default stop of plain nodes ends within 5 s."""

    sigint_grace_s: float = 3.0
    sigterm_grace_s: float = 1.0
    stop_last_grace_s: float = 5.0  # time a recorder gets to finalise its bag after SIGINT
    poll_period_s: float = 0.05
    output_drain_s: float = 0.5  # wait for an exited process's last lines before reporting

    def __post_init__(self) -> None:
        for name in ("sigint_grace_s", "sigterm_grace_s", "stop_last_grace_s",
                     "poll_period_s", "output_drain_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def describe_exit(returncode: int) -> str:
    """``exit code 3`` or ``killed by signal SIGKILL`` for a Popen return code."""
    if returncode >= 0:
        return f"exit code {returncode}"
    try:
        name = signal.Signals(-returncode).name
    except ValueError:
        name = str(-returncode)
    return f"killed by signal {name}"


class _Output:
    """Line-wise, thread-safe writer of prefixed lines; silent once the reader has gone."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self._lock = threading.Lock()
        self._broken = False

    def line(self, prefix: str, text: str) -> None:
        with self._lock:
            if self._broken:
                return
            try:
                self._stream.write(f"[{prefix}] {text}\n")
                self._stream.flush()
            except (BrokenPipeError, ValueError, OSError):
                self._broken = True  # e.g. `topofold launch x | head`: keep supervising


class _Child:
    """A running (or exited, not yet handled) process of a spec."""

    def __init__(self, spec: ProcessSpec, proc: subprocess.Popen[bytes], output: _Output) -> None:
        self.spec = spec
        self.proc = proc
        self._pump = threading.Thread(target=self._pump_lines, args=(proc.stdout, output),
                                      name=f"launch-output-{spec.name}", daemon=True)
        self._pump.start()

    def _pump_lines(self, pipe: IO[bytes] | None, output: _Output) -> None:
        if pipe is None:
            return
        with pipe:
            for raw in iter(pipe.readline, b""):
                output.line(self.spec.name, raw.decode("utf-8", errors="replace").rstrip("\r\n"))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal_group(self, sig: signal.Signals) -> None:
        """Send ``sig`` to the child's process group while the child is not yet reaped."""
        # An unreaped child keeps its pid (and so its group id) ours; never signal a reused id.
        if self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass  # exited between the poll and the signal

    def drain(self, timeout_s: float) -> None:
        """Wait (bounded) for the output thread to print the process's last lines."""
        self._pump.join(timeout_s)


class Supervisor:
    """Runs a set of processes until a signal, a death or the end; see the module docstring."""

    def __init__(self, specs: Sequence[ProcessSpec], config: SupervisorConfig | None = None,
                 base_env: Mapping[str, str] | None = None, out: TextIO | None = None) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise LaunchError(f"process names must be unique, got {names}")
        if not specs:
            raise LaunchError("nothing to launch")
        self.specs = tuple(specs)
        self.config = config or SupervisorConfig()
        self._base_env = dict(os.environ if base_env is None else base_env)
        self._output = _Output(out or sys.stdout)
        self._children: dict[str, _Child] = {}
        self._respawn_at: dict[str, float] = {}  # name -> monotonic time of the restart
        self._finished: set[str] = set()  # exited 0, not respawning
        self._signal_received: int | None = None
        self._stopping = False
        self._skip_wait = False

    def log(self, text: str) -> None:
        """A ``[launch] ...`` line in the same stream as the children's output."""
        self._output.line("launch", text)

    def run(self) -> int:
        """Start every process, supervise until the launch ends, stop everything; exit code."""
        previous = self._install_signal_handlers()
        try:
            for spec in sorted(self.specs, key=lambda s: not s.stop_last):
                self._start(spec)
            return self._supervise()
        finally:
            self.stop_all()
            self._restore_signal_handlers(previous)

    def _supervise(self) -> int:
        while True:
            if self._signal_received is not None:
                self.log(f"received {signal.Signals(self._signal_received).name}, "
                         f"shutting down")
                return EXIT_OK
            for name, child in list(self._children.items()):
                if not child.alive():
                    code = self._handle_exit(name, child)
                    if code is not None:
                        return code
            now = time.monotonic()
            for name, due in list(self._respawn_at.items()):
                if now >= due:
                    del self._respawn_at[name]
                    self._start(next(s for s in self.specs if s.name == name))
            main = [s.name for s in self.specs if not s.stop_last]
            if all(name in self._finished for name in main):
                self.log("all processes exited cleanly, shutting down")
                return EXIT_OK
            time.sleep(self.config.poll_period_s)

    def _handle_exit(self, name: str, child: _Child) -> int | None:
        """React to the exit of ``child``; an exit code ends the launch, None goes on."""
        del self._children[name]
        child.drain(self.config.output_drain_s)
        spec, code = child.spec, child.proc.returncode
        what = f"process {name} (pid {child.proc.pid}) exited with {describe_exit(code)}"
        if spec.respawn:
            self.log(f"{what}; respawning in {spec.respawn_delay_s:g} s")
            self._respawn_at[name] = time.monotonic() + spec.respawn_delay_s
            return None
        if code != 0:
            self.log(f"ERROR: process {name} died (pid {child.proc.pid}, {describe_exit(code)}, "
                     f"cmd {' '.join(spec.argv)}); stopping the others")
            return EXIT_NODE_DIED
        self.log(f"process {name} (pid {child.proc.pid}) finished cleanly")
        self._finished.add(name)
        if spec.exit_shuts_down:
            self.log(f"{name} has exit_shuts_down, shutting down")
            return EXIT_OK
        return None

    def _start(self, spec: ProcessSpec) -> None:
        env = {**self._base_env, **spec.env}
        try:
            proc = subprocess.Popen(
                spec.argv, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, process_group=0)
        except OSError as err:
            raise LaunchError(f"cannot start {spec.name} ({' '.join(spec.argv)}): {err}") \
                from err
        # Logged before the output thread starts, so it precedes the process's own lines.
        self.log(f"started {spec.name} pid {proc.pid}")
        self._children[spec.name] = _Child(spec, proc, self._output)

    def stop_all(self) -> None:
        """Stop every running process (plain ones first, then ``stop_last`` ones); idempotent."""
        self._stopping = True
        self._respawn_at.clear()
        children = list(self._children.values())
        self._stop([c for c in children if not c.spec.stop_last], self.config.sigint_grace_s)
        self._stop([c for c in children if c.spec.stop_last], self.config.stop_last_grace_s)
        self._children.clear()

    def _stop(self, children: list[_Child], sigint_grace_s: float) -> None:
        stages = ((signal.SIGINT, sigint_grace_s), (signal.SIGTERM, self.config.sigterm_grace_s))
        for sig, grace_s in stages:
            alive = [c for c in children if c.alive()]
            if not alive:
                break
            if sig != signal.SIGINT:
                self.log(f"{', '.join(c.spec.name for c in alive)} still running after "
                         f"SIGINT, escalating to {sig.name}")
            for child in alive:
                child.signal_group(sig)
            self._wait_for_exit(alive, grace_s)
        alive = [c for c in children if c.alive()]
        if alive:
            self.log(f"{', '.join(c.spec.name for c in alive)} still running, sending SIGKILL")
            for child in alive:
                child.signal_group(signal.SIGKILL)
                child.proc.wait()
        for child in children:
            child.drain(self.config.output_drain_s)
            if child.proc.returncode not in (0, None):
                self.log(f"process {child.spec.name} (pid {child.proc.pid}) stopped with "
                         f"{describe_exit(child.proc.returncode)}")

    def _wait_for_exit(self, children: list[_Child], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        self._skip_wait = False
        while any(c.alive() for c in children) and time.monotonic() < deadline:
            if self._skip_wait:
                return
            time.sleep(self.config.poll_period_s)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        # Only flags here: the main loop and the stop waits look at them between sleeps.
        if self._stopping:
            self._skip_wait = True
        elif self._signal_received is None:
            self._signal_received = signum

    def _install_signal_handlers(self) -> dict[int, object]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {sig: signal.signal(sig, self._on_signal) for sig in _STOP_SIGNALS}

    @staticmethod
    def _restore_signal_handlers(previous: dict[int, object]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
