"""The main job's report from a recorded run (no ROS): a run whose simulated cloth blew up is
void whatever its area says, and says so; so is a run the operator stopped."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

from msgs_json.examples import examples, flat_jacket_truth
from topofold.foldrun import FoldLog, _read_explosion, fold_report
from topofold_sim.session import EXPLODED_KEY


def _folded_log() -> FoldLog:
    done = replace(examples()["FoldStatus"], stage="done", done=True, message="done")
    truth = flat_jacket_truth()
    small = replace(truth, area_m2=0.3 * truth.flat_area_m2)
    log = FoldLog(bag=Path("bag"), statuses=[done], wall_s=1.0)
    log.truths = {truth.stamp_ns: small}
    return log


def test_a_run_whose_cloth_exploded_is_no_success() -> None:
    log = _folded_log()
    assert fold_report(log)["success"] and fold_report(log)["cloth_exploded_at_s"] is None
    reason = "the simulated cloth exploded at sim 41.2 s (a failure of the cloth solver...)"
    array = SimpleNamespace(status=[
        SimpleNamespace(name="controller", message="ok", values=[]),
        SimpleNamespace(name="sim", message=reason,
                        values=[SimpleNamespace(key="ticks", value="1236"),
                                SimpleNamespace(key=EXPLODED_KEY, value="41.200")])])
    _read_explosion(log, array)
    report = fold_report(log)
    assert not report["success"] and report["cloth_exploded_at_s"] == 41.2
    assert report["message"] == reason


def test_a_run_the_operator_stopped_is_no_success() -> None:
    from topofold_control.controller import STOPPED_PREFIX

    log = _folded_log()
    assert not fold_report(log)["stopped_by_operator"]
    stop = replace(log.statuses[0], success=False,
                   message=f"{STOPPED_PREFIX} at stage place, fold 2 body: stop called")
    log.statuses = [stop]
    report = fold_report(log)
    assert report["stopped_by_operator"] and not report["success"]  # the area is folded
    assert report["message"].startswith(STOPPED_PREFIX)
