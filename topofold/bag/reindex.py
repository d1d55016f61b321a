"""``topofold bag reindex``: make a bag whose recorder died readable again.

Every MCAP file without a proper footer is rewritten from its readable part (the damaged
original is kept next to it as ``<file>.orig``), then ``metadata.yaml`` is rebuilt from the files.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from topofold.bag.errors import BagError
from topofold.bag.metadata import METADATA_FILE, BagMetadata, write_metadata
from topofold.bag.reader import (
    MCAP_ERRORS,
    FilePart,
    RecordScanner,
    closed_summary,
    file_part_from_scan,
    file_part_from_summary,
    merge_file_metadata,
    scan_file,
)
from topofold.bag.writer import (
    LIBRARY,
    PROFILE,
    ROSBAG2_METADATA_KEY,
    ROSBAG2_METADATA_RECORD,
    WriterConfig,
)

BACKUP_SUFFIX = ".orig"


@dataclass(frozen=True)
class ReindexReport:
    """What reindex did: the new metadata and one line per storage file."""

    metadata: BagMetadata
    notes: tuple[str, ...]


def _split_index(path: Path) -> tuple[str, int]:
    # rosbag2 numbers split files <name>_<N>.mcap; order them by N, not as text.
    match = re.search(r"_(\d+)\.mcap$", path.name)
    return (path.name, -1) if match is None else (path.name[:match.start()], int(match[1]))


def _rewrite(path: Path, backup: Path, metadata: BagMetadata) -> None:
    """Copy the readable records of ``backup`` into a new, properly closed ``path``.

    The ``rosbag2`` metadata record is written anew from ``metadata``: rosbag2 reads the
    version of the channels' QoS strings from it.
    """
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with path.open("xb") as out:
        writer = Writer(out, chunk_size=WriterConfig().chunk_size_bytes,
                        compression=CompressionType.NONE)
        started = False
        for record in RecordScanner(backup).records():
            if not started:
                profile = record.profile if isinstance(record, Header) else PROFILE
                writer.start(profile=profile or PROFILE, library=f"{LIBRARY} (reindex)")
                started = True
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding,
                                                               record.data)
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                    dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
            elif isinstance(record, Metadata) and record.name != ROSBAG2_METADATA_RECORD:
                writer.add_metadata(record.name, dict(record.metadata))
        if not started:
            writer.start(profile=PROFILE, library=f"{LIBRARY} (reindex)")
        writer.add_metadata(ROSBAG2_METADATA_RECORD,
                            {ROSBAG2_METADATA_KEY: metadata.to_serialized_metadata()})
        writer.finish()


def _rewrite_keeping_backup(path: Path, metadata: BagMetadata) -> Path:
    backup = path.with_name(path.name + BACKUP_SUFFIX)
    if backup.exists():
        raise BagError(f"{backup} already exists; move it away before reindexing again")
    try:
        path.rename(backup)
    except OSError as err:
        raise BagError(f"cannot rename {path} to {backup}: {err}") from err
    try:
        _rewrite(path, backup, metadata)
    except (OSError, BagError, *MCAP_ERRORS) as err:
        path.unlink(missing_ok=True)
        backup.rename(path)
        if isinstance(err, BagError):
            raise
        raise BagError(f"cannot rewrite {path}: {err}") from err
    return backup


def reindex(folder: Path | str) -> ReindexReport:
    """Rebuild ``metadata.yaml`` of the bag in ``folder``, repairing unclosed MCAP files."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BagError(f"{folder}: not a bag folder")
    files = sorted((p for p in folder.glob("*.mcap") if p.is_file()), key=_split_index)
    if not files:
        raise BagError(f"{folder}: not a bag (no .mcap file in it)")
    parts: list[FilePart] = []
    notes = []
    for path in files:
        summary = closed_summary(path)
        if summary is not None:
            parts.append(file_part_from_summary(path, summary))
            notes.append(f"{path.name}: closed cleanly, {parts[-1].message_count} messages")
            continue
        scan = scan_file(path)
        if scan.clean:
            notes.append(f"{path.name}: closed cleanly (no index), {scan.message_count} "
                         f"messages")
        else:
            backup = _rewrite_keeping_backup(
                path, merge_file_metadata([file_part_from_scan(scan)], folder))
            share = 100.0 * scan.readable_bytes / scan.size_bytes if scan.size_bytes else 0.0
            notes.append(f"{path.name}: recovered {scan.message_count} messages from "
                         f"{scan.readable_bytes} of {scan.size_bytes} bytes ({share:.1f} %, "
                         f"{scan.problem}); the damaged original is kept as {backup.name}")
        parts.append(file_part_from_scan(scan))
    metadata = merge_file_metadata(parts, folder)
    write_metadata(folder / METADATA_FILE, metadata)
    return ReindexReport(metadata=metadata, notes=tuple(notes))
