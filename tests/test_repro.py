"""The same numbers on every machine: OpenBLAS's kernels pinned (topofold/repro.py), and the
sim's numbers held to the draw the datasets were made with."""

from __future__ import annotations

import gzip
import json
import os
import platform
import subprocess
import sys

import pytest

from topofold import repro
from topofold_sim import fingerprint

CAN_PIN = repro.core_for(platform.machine(), repro.cpu_flags()) is not None
needs_pin = pytest.mark.skipif(not CAN_PIN, reason="this CPU cannot run OpenBLAS's Haswell "
                               "kernels (x86-64 with AVX2 and FMA): nothing is pinned here")
# The recorded draw was checked on an AVX2 CPU without AVX-512; numpy's own AVX-512 loops, which
# such a CPU runs, were not measured (topofold/repro.py): there the draw is expected, not known
AVX512 = "avx512f" in repro.cpu_flags()


# A fresh process's view: the kernels it runs, and OPENBLAS_CORETYPE as the pin left it
PROBE = ("import json, os, topofold_sim; from topofold.repro import blas_report; "
         "print(json.dumps({**blas_report(), 'env': os.environ.get('OPENBLAS_CORETYPE')}))")
FINGERPRINT = ["-m", "topofold.cli", "sim", "fingerprint", "--json"]


def _python(args: list[str], ok: bool | None = True, **env: str) -> subprocess.CompletedProcess:
    """``python ARGS`` in a fresh process whose environment has no OPENBLAS_CORETYPE but what
    ``env`` sets; ``ok``: whether it must succeed (None: either)."""
    e = {k: v for k, v in os.environ.items() if k != repro.ENV}
    e.update(env)
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300,
                         env=e)
    assert ok is None or (out.returncode == 0) == ok, out.stdout[-1000:] + out.stderr[-2000:]
    return out


def _probe(**env: str) -> dict:
    return json.loads(_python(["-c", PROBE], **env).stdout.strip().splitlines()[-1])


def test_the_pinned_kernels_where_the_cpu_runs_them() -> None:
    assert repro.core_for("x86_64", {"sse2", "avx2", "fma"}) == "Haswell"
    assert repro.core_for("x86_64", {"sse2", "avx"}) is None
    assert repro.core_for("aarch64", {"avx2", "fma"}) is None


@needs_pin
def test_a_fresh_process_gets_the_pinned_kernels_by_importing_any_package() -> None:
    rep = _probe()
    # the pin itself set it (the environment had none; on an AVX2 CPU OpenBLAS would pick
    # Haswell's kernels anyway, so the core alone would not show that the pin acted)
    assert rep["env"] == "Haswell"
    assert rep["openblas_core"] == "Haswell" and rep["pinned"] and not rep["warning"]


@needs_pin
def test_a_users_choice_is_kept_and_a_late_pin_is_reported() -> None:
    rep = _probe(OPENBLAS_CORETYPE="Sandybridge")
    assert rep["env"] == "Sandybridge"
    assert rep["openblas_core"] == "Sandybridge" and rep["pinned"]
    # numpy loaded with other kernels before the pin could act: said, not hidden
    late = ("import os, json, numpy; os.environ['OPENBLAS_CORETYPE'] = 'Haswell'; "
            "from topofold.repro import blas_report; print(json.dumps(blas_report()))")
    out = _python(["-c", late], OPENBLAS_CORETYPE="Sandybridge")
    rep = json.loads(out.stdout.splitlines()[-1])
    assert not rep["pinned"] and "Sandybridge kernels, not Haswell" in rep["warning"]


@needs_pin
@pytest.mark.xfail(AVX512, strict=False, reason="unmeasured: numpy's AVX-512 loops may move the "
                   "cloth on this CPU even with the pinned OpenBLAS kernels (topofold/repro.py)")
def test_the_sims_numbers_are_the_recorded_draws_and_depend_on_the_kernels() -> None:
    rep = json.loads(_python(FINGERPRINT, ok=None).stdout)["figures"]
    assert rep["positions_sha256"] == fingerprint.RECORDED and rep["matches_recorded"] == 1, (
        "the quick fling of seed 5 no longer lands where the datasets' draw put it: if the "
        "sim changed on purpose, update topofold_sim/fingerprint.py's RECORDED and draw the "
        "datasets again; if not, the numerics under it changed (numpy or scipy build, CPU "
        "dispatch: topofold/repro.py)")
    # another kernel set moves the cloth (why the kernels are pinned at all), and the command
    # says so with its exit status
    other = _python(FINGERPRINT, ok=False, OPENBLAS_CORETYPE="Sandybridge")
    assert json.loads(other.stdout)["figures"]["matches_recorded"] == 0
    assert "elsewhere than the recorded draw" in other.stderr


def test_a_digest_reads_gzip_contents_not_their_time_stamps(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "ep.jsonl.gz").write_bytes(gzip.compress(b'{"tick": 0}\n', mtime=1))
    (b / "ep.jsonl.gz").write_bytes(gzip.compress(b'{"tick": 0}\n', mtime=2))
    assert (a / "ep.jsonl.gz").read_bytes() != (b / "ep.jsonl.gz").read_bytes()
    assert repro.digest_files([a / "ep.jsonl.gz"]) == repro.digest_files([b / "ep.jsonl.gz"])
    (a / "c.json").write_text('{"tick": 1}')
    assert repro.digest_files([a / "ep.jsonl.gz", a / "c.json"]) != \
        repro.digest_files([a / "c.json"])
    assert len(repro.digest_files([a / "c.json"])) == 16


def test_a_card_line_names_the_kernels() -> None:
    rec = repro.machine_record()
    assert rec["numpy"] and rec["openblas_core"]
    line = repro.machine_line(rec)
    assert rec["openblas_core"] in line and ("not pinned" in line) != rec["openblas_pinned"]
    assert "not recorded" in repro.machine_line(None)
