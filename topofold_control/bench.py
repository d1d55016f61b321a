"""``topofold bench control``: the controller's tick compute time (in process, over a real
fold in the sim) and, with ``--ros``, its period and jitter through the ROS graph on sim time
and on wall time (the sim in lockstep and free-running at wall pace), and of the controller
node alone as a free-running servo on its own wall-clock timer (``tick_timer``), fed at 30 Hz
the way a camera pipeline would feed it on a real robot."""

from __future__ import annotations

import numpy as np

from topofold.measure import Report, percentiles

PERIOD_S = 1.0 / 30.0


def bench_control(seed: int = 0, sim_s: float = 20.0, ros_seconds: float = 0.0,
                  domain_id: int = 91) -> Report:
    from topofold.inprocess import run_fold

    result = run_fold(seed, jacobian="sim_fd", max_sim_s=sim_s)
    report = Report(command=f"topofold bench control --seed {seed} --sim-s {sim_s}"
                            + (f" --ros {ros_seconds}" if ros_seconds else ""))
    for k, v in percentiles(result.tick_ms, "tick_compute", "ms").items():
        report.figure(k, v)
    report.figure("ticks", len(result.tick_ms))
    table = report.table("controller period (s) and jitter |period - 1/30 s| (ms)",
                         ["clock", "ticks", "period_mean_s", "jitter_p50_ms", "jitter_p99_ms",
                          "jitter_max_ms"])
    if ros_seconds > 0:
        from topofold.ros.bench_control import record_servo_ticks, record_status_times

        runs = [(("sim time (lockstep)", "wall (lockstep)"),
                 record_status_times(ros_seconds, seed, True, domain_id)),
                (("sim time (free)", "wall (free-running)"),
                 record_status_times(ros_seconds, seed, False, domain_id)),
                (("servo timer: tick stamps", "servo timer: arrivals"),
                 record_servo_ticks(ros_seconds, seed, domain_id + 1))]
        for (stamped_clock, arrival_clock), samples in runs:
            stamped = np.diff([s[1] for s in samples]) * 1e-9
            arrival = np.diff([s[0] for s in samples])
            for clock, periods in ((stamped_clock, stamped), (arrival_clock, arrival)):
                jitter = np.abs(periods - PERIOD_S) * 1e3
                table.add(clock=clock, ticks=len(periods), period_mean_s=float(periods.mean()),
                          jitter_p50_ms=float(np.percentile(jitter, 50)),
                          jitter_p99_ms=float(np.percentile(jitter, 99)),
                          jitter_max_ms=float(jitter.max()))
                figure = {"wall (free-running)": "wall_jitter_free_p99_ms",
                          "servo timer: tick stamps": "servo_wall_jitter_p99_ms"}.get(clock)
                if figure:
                    report.figure(figure, float(np.percentile(jitter, 99)))
    return report
