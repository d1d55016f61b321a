"""The measuring-command convention: tables for people, one JSON object with --json."""

from __future__ import annotations

import argparse
import io
import json
import math

import pytest

from topofold.measure import Report, add_json_flag, percentiles


def _report() -> Report:
    r = Report(command="topofold bench demo")
    r.figure("rtf", 0.5)
    r.figure("tick_ms_p99", 2.25)
    r.figure("missing_ms", math.nan)
    t = r.table("per size", ["nodes", "ms_per_frame"])
    t.add(nodes=16, ms_per_frame=0.75)
    t.add(nodes=64, ms_per_frame=2.5)
    return r


def test_json_output_is_one_object_with_the_same_figures() -> None:
    out = io.StringIO()
    _report().emit(as_json=True, stream=out)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1
    body = json.loads(lines[0])
    assert body["figures"] == {"rtf": 0.5, "tick_ms_p99": 2.25, "missing_ms": None}
    assert body["tables"]["per size"][1] == {"nodes": 64, "ms_per_frame": 2.5}
    assert body["command"] == "topofold bench demo"


def test_table_output_is_aligned_and_readable() -> None:
    out = io.StringIO()
    _report().emit(as_json=False, stream=out)
    text = out.getvalue()
    assert "nodes  ms_per_frame" in text
    assert "tick_ms_p99  2.25" in text and "n/a" in text


def test_names_must_carry_units_in_snake_case() -> None:
    with pytest.raises(ValueError, match="lower_snake_case"):
        Report(command="x").figure("Tick Time", 1.0)
    with pytest.raises(ValueError, match="no columns"):
        Report(command="x").table("t", ["a"]).add(b=1)


def test_percentiles_and_flag() -> None:
    f = percentiles([1.0, 2.0, 3.0, 4.0], "tick", "ms")
    assert f["tick_ms_max"] == 4.0 and f["tick_ms_p50"] == 2.5
    assert math.isnan(percentiles([], "tick", "ms")["tick_ms_mean"])
    parser = argparse.ArgumentParser()
    add_json_flag(parser)
    assert parser.parse_args(["--json"]).json is True


def test_bench_fold_reports_what_each_kind_of_fold_did_to_the_area() -> None:
    from topofold.benchfold import _fold_effects

    def fold(kind, before, after, placed=0.01, outline=None, shift=0.01):
        return {"kind": kind, "area_before": before, "area_after": after,
                "placed_error_m": placed, "outline_ratio": outline, "base_shift_m": shift}

    rows = [{"mode": "full", "folds": [fold("sleeve_left", 1.0, 0.8), fold("body", 0.8, 0.4,
                                                                           outline=0.5),
                                       fold("body", 0.4, 0.38, shift=0.12)]},
            {"mode": "full", "folds": [fold("body", 0.9, 0.6), fold("body", 0.6, 0.6, None)]}]
    r = Report(command="topofold bench fold")
    _fold_effects(r, rows, ["full"])
    got = {row["fold"]: row for row in r.tables[0].rows}
    assert got["sleeve"]["placed"] == 1 and got["sleeve"]["area_ratio_mean"] == pytest.approx(0.8)
    assert got["first body"]["placed"] == 2 and got["first body"]["halved_or_better"] == 1
    assert got["first body"]["area_ratio_mean"] == pytest.approx((0.5 + 2 / 3) / 2)
    assert got["later body"]["placed"] == 1 and got["later body"]["given_up"] == 1
    assert got["first body"]["planned_mean"] == pytest.approx(0.5)  # the one that has it
    assert got["sleeve"]["planned_mean"] is None
    assert got["later body"]["base_shift_cm"] == pytest.approx(12.0)  # the placed one only


def test_bench_fold_reports_where_the_folds_left_the_feature_nodes_in_truth() -> None:
    from topofold.benchfold import _truth_errors

    def fold(kind, errors):
        return {"kind": kind, "truth_errors_m": errors}

    rows = [{"mode": "full", "folds": [fold("sleeve_left", [0.01, 0.03]),
                                       fold("body", [0.02, 0.06, None]), fold("body", [])]},
            {"mode": "open_loop", "folds": [fold("body", [0.2])]}]
    r = Report(command="topofold bench fold")
    _truth_errors(r, rows, ["full", "open_loop"])
    got = {(row["mode"], row["fold"]): row for row in r.tables[0].rows}
    assert set(got) == {("full", "sleeve"), ("full", "first body"), ("open_loop", "first body")}
    sleeve = got[("full", "sleeve")]
    assert sleeve["nodes"] == 2 and sleeve["node_error_cm_median"] == pytest.approx(2.0)
    assert sleeve["fold_max_cm_median"] == pytest.approx(3.0)
    assert sleeve["nodes_within_2cm"] == pytest.approx(0.5)
    assert got[("full", "first body")]["nodes_within_5cm"] == pytest.approx(0.5)
    assert got[("open_loop", "first body")]["nodes_within_5cm"] == 0.0


def test_bench_fold_compares_modes_seed_by_seed() -> None:
    """The Wilson interval of a rate, and the paired table: seeds only one mode folds (sign
    test) and the area each leaves on the same seed (Wilcoxon)."""
    from topofold.benchfold import _paired, wilson_interval

    lo, hi = wilson_interval(20, 20)
    assert lo == pytest.approx(0.839, abs=1e-3) and hi == 1.0
    lo, hi = wilson_interval(17, 20)
    assert lo == pytest.approx(0.640, abs=1e-3) and hi == pytest.approx(0.948, abs=1e-3)
    seeds = list(range(12))
    rows = {}
    for s in seeds:
        rows[(s, "full")] = {"success": True, "area_ratio": 0.25 + 0.001 * s}
        rows[(s, "open_loop")] = {"success": s >= 8, "area_ratio": 0.45 + 0.001 * s}
    r = Report(command="topofold bench fold")
    _paired(r, rows, seeds, ["full", "open_loop"])
    row = r.tables[0].rows[0]
    assert (row["both"], row["only_first"], row["only_second"]) == (4, 8, 0)
    assert row["sign_test_p"] == pytest.approx(2 * 0.5 ** 8)
    assert row["first_less_area"] == 12 and row["area_diff_mean"] == pytest.approx(-0.2)
    assert row["wilcoxon_p"] < 0.01


def test_bench_fold_refuses_rows_of_other_weights(tmp_path) -> None:
    """A rerun into an ``--out`` whose rows ran other weights stops before running anything
    (rows from before the weights were recorded count as the committed ones)."""
    import json

    from topofold.benchfold import _row_file, bench_fold

    f = _row_file(tmp_path, 0, "full", False, "")
    f.parent.mkdir(parents=True)
    f.write_text(json.dumps({"seed": 0, "mode": "full", "success": True}))
    with pytest.raises(SystemExit, match="give another --out"):
        bench_fold([0], ["full"], out=tmp_path, dynamics_weights="topofold_dynamics/weights")
    with pytest.raises(SystemExit, match="no forward.pt"):
        bench_fold([0], ["full"], out=tmp_path, dynamics_weights=str(tmp_path))


def test_bench_fold_jacobian_ablation_is_checked_and_kept_apart(tmp_path) -> None:
    """``--jacobian none`` (J_f never used): an unknown choice or one through ROS stops before
    any trial runs, and its rows go to their own variant, not over the learned J_f's."""
    from topofold.benchfold import _row_file, bench_fold

    with pytest.raises(SystemExit, match="use learned or none"):
        bench_fold([0], ["full"], out=tmp_path, jacobian="sim_fd")
    with pytest.raises(SystemExit, match="in process only"):
        bench_fold([0], ["full"], out=tmp_path, ros=True, jacobian="none")
    assert _row_file(tmp_path, 0, "full", False, "no_jacobian") != \
        _row_file(tmp_path, 0, "full", False, "")


def test_without_the_jacobian_the_controller_runs_its_fallback_law() -> None:
    """``bench fold --jacobian none`` (run_system(use_jacobian=False)): the source hands the
    controller no J_f, so no tick runs the Jacobian law (with it, seed 7's sleeve fold has
    50+ such ticks: tests/test_mainjob.py) and the fold still happens."""
    from topofold.system import run_system

    modes: list[str] = []
    result, _ = run_system(7, "truth", max_folds=1, use_jacobian=False,
                           on_tick=lambda _s, ctrl: modes.append(ctrl.mode))
    assert result.done and result.folds_used == 1
    assert "jacobian" not in modes and modes.count("fallback") > 50
