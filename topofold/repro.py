"""The same numbers on every machine: OpenBLAS's kernels pinned, and a record of what ran.

numpy and scipy bundle OpenBLAS built for many CPUs at once (``DYNAMIC_ARCH``); at load it
picks the kernels for the CPU it finds (``Haswell`` on an AVX2 machine, ``SkylakeX`` or
``Cooperlake`` on an AVX-512 one). Those kernels sum in different orders, so a matrix product
differs in its last bits from one CPU kind to another, and the cloth is chaotic enough to grow
that into another fold: the same seed's scripted fold ended at 0.3405 of the flat area with
the Haswell kernels and 0.2569 with the Prescott ones (which this build reports as Katmai)
on one machine (``topofold sim fold-demo --seeds 0..0``, OPENBLAS_CORETYPE set by hand),
and the perception dataset of seed 0 drawn on an AVX2 machine (session 32) held 153 episodes
where the committed card's draw, made on another machine, held 152.

So on an x86-64 CPU with AVX2 and FMA every TopoFold process asks OpenBLAS for its Haswell
kernels (``OPENBLAS_CORETYPE=Haswell``, read once, when numpy first loads OpenBLAS): importing
any TopoFold package does it before numpy loads, and ``./run`` exports it for every process
it starts. A value the user sets is kept. Elsewhere (an older x86-64 CPU, aarch64) OpenBLAS
chooses as before and the dataset cards say which kernels ran.

What this does not pin: torch's own kernels (oneDNN and MKL pick per CPU too: training is
seeded and repeatable on one machine, not bit-identical across CPU kinds), and numpy's own
SIMD loops, which dispatch on the CPU as well (on one AVX2 machine, the sim gave the same
fold with numpy's AVX2 loops turned off: ``NPY_DISABLE_CPU_FEATURES=X86_V3``), and numba's
code, compiled for the host (the same fold with ``NUMBA_CPU_NAME=generic``).
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

PINNED_OPENBLAS_CORE = "Haswell"
# The CPU flags the Haswell kernels need (/proc/cpuinfo names)
HASWELL_FLAGS = frozenset({"avx2", "fma"})
ENV = "OPENBLAS_CORETYPE"


def core_for(machine: str, cpu_flags: frozenset[str] | set[str]) -> str | None:
    """The OpenBLAS kernels to pin on a CPU of ``machine`` (``platform.machine()``) with
    ``cpu_flags``: Haswell's where they run, else None (OpenBLAS picks)."""
    if machine.lower() in ("x86_64", "amd64") and HASWELL_FLAGS <= set(cpu_flags):
        return PINNED_OPENBLAS_CORE
    return None


def _cpuinfo(*keys: str) -> str | None:
    """The value of the first /proc/cpuinfo line starting with one of ``keys`` (None: none,
    or no /proc/cpuinfo)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    return next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(keys)), None)


def cpu_flags() -> frozenset[str]:
    """This CPU's flags from /proc/cpuinfo (empty where there is none)."""
    return frozenset((_cpuinfo("flags", "Features") or "").split())


def cpu_model() -> str:
    """This CPU's model name, as /proc/cpuinfo gives it (or ``platform.processor()``)."""
    return _cpuinfo("model name") or platform.processor() or "unknown"


def wanted_core() -> str | None:
    """The kernels this machine should run: the user's OPENBLAS_CORETYPE, else the pinned
    ones where they run, else None."""
    return os.environ.get(ENV) or core_for(platform.machine(), cpu_flags())


def pin_blas_kernels() -> bool:
    """Set OPENBLAS_CORETYPE for this process and its children, unless the user set it, the
    CPU cannot run the pinned kernels, or numpy is loaded already (too late: see
    :func:`blas_report`). True when it was set here."""
    if ENV in os.environ or "numpy" in sys.modules:
        return False
    core = core_for(platform.machine(), cpu_flags())
    if core is None:
        return False
    os.environ[ENV] = core
    return True


def blas_report() -> dict:
    """Which OpenBLAS kernels this process runs (numpy's OpenBLAS, and scipy's where scipy is
    loaded), and whether they are the ones wanted: ``{"openblas_core", "openblas_version",
    "wanted_core", "pinned", "warning"}``, each library's core and version joined by ", " in
    load order where they differ (``warning`` empty when all is well). Loads numpy."""
    import numpy as np  # noqa: F401  (threadpoolctl reports the libraries loaded)
    from threadpoolctl import threadpool_info

    infos = [i for i in threadpool_info() if i.get("internal_api") == "openblas"]
    cores = list(dict.fromkeys(str(i.get("architecture")) for i in infos))
    core = ", ".join(cores) or None
    version = ", ".join(dict.fromkeys(str(i.get("version")) for i in infos)) or None
    want = wanted_core()
    pinned = want is not None and bool(cores) and all(c.lower() == want.lower() for c in cores)
    warning = ""
    if want is not None and not pinned:
        warning = (f"numpy runs OpenBLAS's {core or 'unknown'} kernels, not {want}: the sim's "
                   "results will differ from TopoFold's datasets and figures in their last "
                   f"bits and then in whole folds. Set {ENV}={want} before Python starts "
                   "(./run does), or import a TopoFold package before numpy.")
    return {"openblas_core": core, "openblas_version": version, "wanted_core": want,
            "pinned": pinned, "warning": warning}


def machine_record() -> dict:
    """What a dataset card keeps of the machine that drew it."""
    import numpy as np

    rep = blas_report()
    return {"cpu": cpu_model(), "machine": platform.machine(),
            "python": platform.python_version(), "numpy": np.__version__,
            "openblas_core": rep["openblas_core"], "openblas_version": rep["openblas_version"],
            "openblas_pinned": rep["pinned"]}


def machine_line(record: dict | None) -> str:
    """A card's line for :func:`machine_record`'s output (older cards have none)."""
    if not record:
        return "- machine: not recorded (drawn before session 32)"
    pinned = "pinned" if record.get("openblas_pinned") else "not pinned"
    return (f"- machine: {record.get('cpu')} ({record.get('machine')}), Python "
            f"{record.get('python')}, numpy {record.get('numpy')}, OpenBLAS "
            f"{record.get('openblas_version')} with its {record.get('openblas_core')} kernels "
            f"({pinned}; `topofold/repro.py`)")


def digest_files(paths: list[Path]) -> str:
    """sha256 (hex, first 16 digits) of the files' contents in the order given, a ``.gz``
    file's decompressed (its header holds a time stamp): two draws of a dataset hold the same
    episodes exactly when their digests agree."""
    import gzip
    import hashlib

    h = hashlib.sha256()
    for p in paths:
        data = gzip.decompress(p.read_bytes()) if p.suffix == ".gz" else p.read_bytes()
        h.update(p.name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:16]


def warn_if_unpinned(what: str) -> None:
    """Say on stderr, before ``what`` starts, when OpenBLAS runs other kernels than wanted."""
    warning = blas_report()["warning"]
    if warning:
        print(f"[topofold] {what}: {warning}", file=sys.stderr, flush=True)
