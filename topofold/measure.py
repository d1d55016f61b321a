"""The convention of every measuring command (``topofold bench ...``, ``topofold eval ...``).

A measuring command builds one :class:`Report`: named figures whose names carry their units
(``rtf``, ``tick_ms_p99``, ``rmse_mm``) and optional tables. On the terminal it prints readable
tables; with ``--json`` it prints the same figures as one JSON object on stdout, so that results
can be compared run to run (``jq``, a spreadsheet, a regression check).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def seed_range(text: str) -> list[int]:
    """argparse type of ``--seeds``: ``A..B`` (inclusive) or one number."""
    if ".." in text:
        lo, hi = text.split("..", 1)
        if not (lo.isdigit() and hi.isdigit()) or int(hi) < int(lo):
            raise argparse.ArgumentTypeError(f"--seeds {text!r}: use A..B with A <= B")
        return list(range(int(lo), int(hi) + 1))
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: use A..B or one number")
    return [int(text)]


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """Add the standard ``--json`` flag to a measuring command."""
    parser.add_argument("--json", action="store_true",
                        help="print the figures as one JSON object on stdout instead of tables")


def percentiles(samples: Sequence[float], prefix: str, unit: str) -> dict[str, float]:
    """``{prefix_unit_mean, _p50, _p95, _p99, _max}`` of ``samples`` (NaN when empty)."""
    arr = np.asarray(samples, dtype=float)
    keys = ("mean", "p50", "p95", "p99", "max")
    if arr.size == 0:
        return {f"{prefix}_{unit}_{k}": math.nan for k in keys}
    values = (arr.mean(), *np.percentile(arr, [50, 95, 99]), arr.max())
    return {f"{prefix}_{unit}_{k}": float(v) for k, v in zip(keys, values, strict=True)}


@dataclass
class Table:
    """Rows of a table, each a dict keyed by the column names."""

    title: str
    columns: list[str]
    rows: list[dict[str, Any]] = field(default_factory=list)

    def add(self, **row: Any) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise ValueError(f"table {self.title!r} has no columns {sorted(unknown)}")
        self.rows.append(row)

    def render(self) -> str:
        cells = [[_fmt(r.get(c, "")) for c in self.columns] for r in self.rows]
        widths = [max([len(c)] + [len(row[i]) for row in cells])
                  for i, c in enumerate(self.columns)]
        line = "  ".join(c.ljust(w) for c, w in zip(self.columns, widths, strict=True))
        out = [self.title, line, "  ".join("-" * w for w in widths)]
        out += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
        return "\n".join(out)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.3e}"
    return str(value)


def _blas() -> dict[str, Any]:
    """The OpenBLAS kernels this process runs (``topofold/repro.py``): a figure's machine."""
    from topofold.repro import blas_report

    rep = blas_report()
    return {"openblas_core": rep["openblas_core"], "openblas_pinned": rep["pinned"]}


@dataclass
class Report:
    """Everything one measuring command found: figures (name -> number) and tables."""

    command: str
    figures: dict[str, float | int | str | None] = field(default_factory=dict)
    tables: list[Table] = field(default_factory=list)

    def figure(self, name: str, value: float | int | str | None) -> None:
        if not _NAME.match(name):
            raise ValueError(f"figure name {name!r}: use lower_snake_case with its unit")
        self.figures[name] = value

    def table(self, title: str, columns: list[str]) -> Table:
        t = Table(title, columns)
        self.tables.append(t)
        return t

    def as_json(self) -> dict[str, Any]:
        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, np.generic):
                return v.item()
            return v

        return {
            "command": self.command,
            "machine": {"python": platform.python_version(), "platform": platform.platform(),
                        **_blas()},
            "figures": {k: clean(v) for k, v in self.figures.items()},
            "tables": {t.title: [{k: clean(v) for k, v in r.items()} for r in t.rows]
                       for t in self.tables},
        }

    def emit(self, as_json: bool, stream: TextIO | None = None) -> None:
        """Print the report: tables for people, or one JSON object with ``as_json``."""
        stream = stream or sys.stdout
        if as_json:
            json.dump(self.as_json(), stream, indent=None, separators=(",", ":"))
            stream.write("\n")
            return
        for t in self.tables:
            stream.write(t.render() + "\n\n")
        if self.figures:
            width = max(len(k) for k in self.figures)
            stream.write(f"{self.command}\n")
            for k, v in self.figures.items():
                stream.write(f"  {k.ljust(width)}  {_fmt(v)}\n")
