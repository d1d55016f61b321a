"""``topofold bench system``: the sim_fold node graph measured through ROS.

Runs ``topofold fold``'s launch (one process per node, the sim in lockstep) on one seed and
reads the figures from its bag and from ``/proc``: the perception feedback rate (controller
ticks that had the graph of their own frame), the controller's period and its jitter on sim time
and on wall time, the image-to-command latency (the wall time from the camera image of frame t
reaching the recorder to the controller's action for tick t reaching it: extraction or
tracking, dynamics and the controller's tick, through DDS), the sim's real-time factor and the
CPU each node used (share of one core over the run).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from topofold.measure import Report, percentiles

PERIOD_S = 1.0 / 30.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _descendants(root: int) -> dict[int, str]:
    """pid -> node name (``__node:=NAME``) of the processes under ``root``."""
    parent: dict[int, int] = {}
    names: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        for arg in cmd:
            if arg.startswith(b"__node:="):
                names[int(d.name)] = arg.split(b"=", 1)[1].decode()
        if b"record" in cmd and b"bag" in cmd:
            names.setdefault(int(d.name), "recorder")
    out = {}
    for pid, name in names.items():
        p = pid
        while p in parent and p != root and p > 1:
            p = parent[p]
        if p == root:
            out[pid] = name
    return out


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def bench_system(seed: int = 7, mode: str = "full", max_folds: int = 1,
                 domain_id: int = 93) -> Report:
    from topofold.foldrun import fold_report, read_fold
    from topofold.mainjob import launch_command

    report = Report(command=f"topofold bench system --seed {seed} --mode {mode} "
                            f"--max-folds {max_folds}")
    with tempfile.TemporaryDirectory(prefix="topofold-bench-system-") as tmp:
        args = argparse.Namespace(mode=mode, seed=seed, max_folds=max_folds, garment="",
                                  render_cues=False, perception_weights="")
        cmd = launch_command(args, Path(tmp) / "bag", domain_id)
        print(f"[bench system] seed {seed}, mode {mode}, {max_folds} fold(s) through the "
              f"node graph (a few minutes)", flush=True)
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        cpu: dict[str, float] = {}
        seen: dict[int, str] = {}
        while proc.poll() is None:
            seen.update(_descendants(proc.pid))
            for pid, name in seen.items():
                c = _cpu_s(pid)
                if c is not None:
                    cpu[name] = c
            time.sleep(0.5)
        wall = time.monotonic() - t0
        output = proc.stdout.read() if proc.stdout else ""
        if proc.returncode != 0:
            raise SystemExit(f"topofold bench system: the launch exited {proc.returncode}:\n"
                             + output[-3000:])
        log = read_fold(Path(tmp) / "bag")
        rep = fold_report(log)
    stamps = sorted(log.action_log_ns)
    wall_period = np.diff([log.action_log_ns[s] for s in stamps]) * 1e-9
    sim_period = np.diff(stamps) * 1e-9
    for k in ("feedback_rate_hz", "ticks_with_their_frames_graph", "controller_ticks",
              "image_to_command_ms_p50", "image_to_command_ms_p95", "real_time_factor",
              "sim_time_s", "wall_s", "done", "area_ratio", "folds_used"):
        report.figure(k, rep[k])
    latencies = [(log.action_log_ns[t] - log.image_log_ns[t]) * 1e-6 for t in stamps
                 if t in log.image_log_ns]
    for k, v in percentiles(latencies, "image_to_command", "ms").items():
        report.figure(k, v)
    table = report.table("controller period (s) and jitter |period - 1/30 s| (ms), lockstep",
                         ["clock", "ticks", "period_mean_s", "jitter_p50_ms", "jitter_p99_ms"])
    for clock, periods in (("sim time", sim_period), ("wall (lockstep: the sim's pace)",
                                                        wall_period)):
        jitter = np.abs(periods - PERIOD_S) * 1e3
        table.add(clock=clock, ticks=len(periods), period_mean_s=float(periods.mean()),
                  jitter_p50_ms=float(np.percentile(jitter, 50)),
                  jitter_p99_ms=float(np.percentile(jitter, 99)))
    cpu_table = report.table(f"CPU per node over {wall:.0f} s wall (1.0 = one core)",
                             ["node", "cpu_s", "cores"])
    for name, c in sorted(cpu.items(), key=lambda kv: -kv[1]):
        cpu_table.add(node=name, cpu_s=c, cores=c / wall)
    return report
