"""The text of ``topofold bag info``, laid out as ``ros2 bag info`` prints it."""

from __future__ import annotations

import time
from collections.abc import Sequence

from topofold.bag.metadata import BagMetadata

_LABEL_WIDTH = 19  # "Topic information: " — ros2 bag info aligns every value after it
_NS_PER_S = 1_000_000_000
_UNITS = ("B", "KiB", "MiB", "GiB", "TiB")


def format_size(size_bytes: int) -> str:
    """``16.8 KiB``: binary units, one decimal (as rosbag2)."""
    value = float(size_bytes)
    for unit in _UNITS:
        if value < 1024 or unit == _UNITS[-1]:
            return f"{int(value)} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def format_duration(duration_ns: int) -> str:
    """``9.900149787s``."""
    return f"{duration_ns // _NS_PER_S}.{duration_ns % _NS_PER_S:09d}s"


def format_time(time_ns: int) -> str:
    """``Jun  3 2024 17:00:26.262331431 (1717426826.262331431)``, local time."""
    seconds, nanos = divmod(time_ns, _NS_PER_S)
    local = time.strftime("%b %e %Y %H:%M:%S", time.localtime(seconds))
    return f"{local}.{nanos:09d} ({seconds}.{nanos:09d})"


def _row(label: str, value: str) -> str:
    return f"{label + ':':<{_LABEL_WIDTH}}{value}".rstrip()


def format_info(metadata: BagMetadata, size_bytes: int, problems: Sequence[str] = ()) -> str:
    """The report: files, size, storage, duration, start, end, counts, one line per topic.

    ``problems`` (what had to be recovered) come first, one ``Status:`` line each.
    """
    lines = [""]
    lines += [_row("Status", p) for p in problems]
    files = list(metadata.relative_file_paths) or [""]
    lines.append(_row("Files", files[0]))
    lines += [" " * _LABEL_WIDTH + f for f in files[1:]]
    lines.append(_row("Bag size", format_size(size_bytes)))
    lines.append(_row("Storage id", metadata.storage_identifier))
    if metadata.ros_distro:
        lines.append(_row("ROS Distro", metadata.ros_distro))
    lines.append(_row("Duration", format_duration(metadata.duration_ns)))
    if metadata.message_count:
        lines.append(_row("Start", format_time(metadata.starting_time_ns)))
        lines.append(_row("End", format_time(metadata.end_time_ns)))
    lines.append(_row("Messages", str(metadata.message_count)))
    topics = [f"Topic: {t.name} | Type: {t.type} | Count: {t.message_count} | "
              f"Serialization Format: {t.serialization_format}" for t in metadata.topics]
    lines.append(_row("Topic information", topics[0] if topics else ""))
    lines += [" " * _LABEL_WIDTH + t for t in topics[1:]]
    return "\n".join(lines) + "\n"
