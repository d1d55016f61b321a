"""Read a bag: its metadata and its raw CDR messages, also when it was not closed cleanly.

A bag that was closed properly is read through ``metadata.yaml`` and the MCAP summary. When
``metadata.yaml`` is missing or a file has no footer (the recorder was killed), the MCAP files are
read sequentially up to the last complete record (a chunk counts only when all of it is there
and its CRC matches) and the metadata is rebuilt from what was read.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import zstandard
from mcap.exceptions import McapError, UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, McapRecord, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from topofold.bag.errors import BagError
from topofold.bag.metadata import (
    METADATA_FILE,
    STORAGE_ID,
    BagMetadata,
    FileInfo,
    TopicInfo,
    qos_list_from_yaml,
    read_metadata,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
# opcode, record length (8 + 8 + 4 bytes), summary_start, summary_offset_start, summary_crc
_FOOTER = struct.Struct("<BQQQI")
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
# What the mcap library raises on bytes that are not what they claim to be.
MCAP_ERRORS = (McapError, ValueError, struct.error, KeyError, IndexError, EOFError,
               zstandard.ZstdError)  # a corrupt zstd-compressed chunk


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: raw CDR bytes, times in nanoseconds since the epoch."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass(frozen=True)
class FileScan:
    """What was read of one MCAP file; times in nanoseconds since the epoch."""

    path: Path
    size_bytes: int
    readable_bytes: int
    clean: bool
    problem: str
    topics: tuple[TopicInfo, ...]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    schemas: dict[int, Schema] = field(default_factory=dict, compare=False, repr=False)
    channels: dict[int, Channel] = field(default_factory=dict, compare=False, repr=False)


def _opcode_name(opcode: int) -> str:
    return Opcode(opcode).name.lower() if opcode in _KNOWN_OPCODES else f"opcode 0x{opcode:02x}"


def _parse_record(opcode: int, raw: bytes) -> list[McapRecord]:
    """The records in one complete record's bytes: a chunk's content (CRC checked) or itself."""
    if opcode not in _KNOWN_OPCODES:
        return []  # MCAP readers skip record types they do not know
    reader = StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True,
                          validate_crcs=True)
    record = next(iter(reader.records))
    if isinstance(record, Chunk):
        return breakup_chunk(record, validate_crc=True)
    return [record]


class RecordScanner:
    """Iterates the records of an MCAP file in file order, stopping at the first damage.

    After iteration: ``clean`` (footer and closing magic found), ``problem`` (why the read
    stopped, '' when clean) and ``readable_bytes`` (end of the last complete record).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.clean = False
        self.problem = ""
        self.readable_bytes = 0
        self.size_bytes = 0

    def records(self) -> Iterator[McapRecord]:
        try:
            with self.path.open("rb") as f:
                self.size_bytes = os.fstat(f.fileno()).st_size
                yield from self._records(f)
        except OSError as err:
            raise BagError(f"{self.path}: cannot read ({err})") from err

    def _records(self, f: io.BufferedReader) -> Iterator[McapRecord]:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            what = ("is empty" if not magic else "ends inside the MCAP magic"
                    if MCAP_MAGIC.startswith(magic) else "does not start with the MCAP magic")
            raise BagError(f"{self.path}: not an MCAP file ({what})")
        self.readable_bytes = f.tell()
        while True:
            offset = f.tell()
            head = f.read(_RECORD_HEADER.size)
            if not head:
                self.problem = f"ends at byte {offset} without a footer"
                return
            if len(head) < _RECORD_HEADER.size:
                self.problem = f"truncated at byte {offset}, inside a record header"
                return
            opcode, length = _RECORD_HEADER.unpack(head)
            name = _opcode_name(opcode)
            if length > self.size_bytes - offset - len(head):
                self.problem = (f"truncated at byte {offset}: a {name} record of {length} "
                                f"bytes runs past the end of the file ({self.size_bytes} bytes)")
                return
            body = f.read(length)
            try:
                records = _parse_record(opcode, head + body)
            except MCAP_ERRORS as err:
                self.problem = f"corrupt {name} record at byte {offset} ({err})"
                return
            self.readable_bytes = f.tell()
            yield from records
            if opcode == Opcode.FOOTER:
                if f.read(len(MCAP_MAGIC)) == MCAP_MAGIC:
                    self.clean = True
                    self.readable_bytes = f.tell()
                else:
                    self.problem = "footer not followed by the closing MCAP magic"
                return


def _topic_info(path: Path, channel: Channel, schemas: dict[int, Schema],
                count: int) -> TopicInfo:
    schema = schemas.get(channel.schema_id)
    try:
        qos = qos_list_from_yaml(channel.metadata.get("offered_qos_profiles", ""))
    except BagError as err:
        raise BagError(f"{path}: channel {channel.topic}: {err}") from err
    return TopicInfo(
        name=channel.topic,
        type=schema.name if schema is not None else "",
        serialization_format=channel.message_encoding,
        offered_qos_profiles=qos,
        type_description_hash=channel.metadata.get("topic_type_hash", ""),
        message_count=count,
    )


def scan_file(path: Path) -> FileScan:
    """Read ``path`` sequentially; BagError only if nothing of it is an MCAP file."""
    scanner = RecordScanner(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    start: int | None = None
    end: int | None = None
    try:
        for record in scanner.records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                counts.setdefault(record.id, 0)
            elif isinstance(record, Message) and record.channel_id in channels:
                counts[record.channel_id] += 1
                start = record.log_time if start is None else min(start, record.log_time)
                end = record.log_time if end is None else max(end, record.log_time)
    except BagError:
        raise
    except MCAP_ERRORS as err:  # a channel or schema record whose fields do not parse
        raise BagError(f"{path}: corrupt MCAP content ({err})") from err
    topics = tuple(_topic_info(path, c, schemas, counts[i]) for i, c in channels.items())
    return FileScan(path=path, size_bytes=scanner.size_bytes,
                    readable_bytes=scanner.readable_bytes, clean=scanner.clean,
                    problem=scanner.problem, topics=topics, message_count=sum(counts.values()),
                    start_ns=start, end_ns=end, schemas=schemas, channels=channels)


def closed_summary(path: Path) -> Summary | None:
    """The summary of a properly closed MCAP with chunk indexes, else None (scan it)."""
    try:
        with path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < len(MCAP_MAGIC) * 2 + _FOOTER.size:
                return None
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise BagError(f"{path}: not an MCAP file (does not start with the MCAP magic)")
            f.seek(-(len(MCAP_MAGIC) + _FOOTER.size), os.SEEK_END)
            tail = f.read()
            opcode, length, *_ = _FOOTER.unpack(tail[:_FOOTER.size])
            if tail[_FOOTER.size:] != MCAP_MAGIC or opcode != Opcode.FOOTER or length != 20:
                return None
            f.seek(0)
            summary = make_reader(f).get_summary()
    except OSError as err:
        raise BagError(f"{path}: cannot read ({err})") from err
    except MCAP_ERRORS:
        return None
    if summary is None or not summary.chunk_indexes or summary.statistics is None:
        return None
    return summary


def summary_topics(path: Path, summary: Summary) -> tuple[TopicInfo, ...]:
    assert summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return tuple(_topic_info(path, c, summary.schemas, counts.get(i, 0))
                 for i, c in summary.channels.items())


class FilePart(NamedTuple):
    """What one storage file contributes to the bag; times in nanoseconds since the epoch."""

    path: Path
    topics: tuple[TopicInfo, ...]
    message_count: int
    start_ns: int | None
    end_ns: int | None


def file_part_from_summary(path: Path, summary: Summary) -> FilePart:
    """The contribution of a closed file, from its summary."""
    stats = summary.statistics
    assert stats is not None
    count = stats.message_count
    return FilePart(path, summary_topics(path, summary), count,
                    stats.message_start_time if count else None,
                    stats.message_end_time if count else None)


def file_part_from_scan(scan: FileScan) -> FilePart:
    """The contribution of a file that was read sequentially."""
    return FilePart(scan.path, scan.topics, scan.message_count, scan.start_ns, scan.end_ns)


def merge_file_metadata(parts: Sequence[FilePart], folder: Path) -> BagMetadata:
    """Metadata of a bag in ``folder`` made of ``parts`` (topics merged, counts summed)."""
    topics: dict[str, TopicInfo] = {}
    for part in parts:
        for t in part.topics:
            known = topics.get(t.name)
            topics[t.name] = t if known is None else replace(
                known, message_count=known.message_count + t.message_count)
    starts = [p.start_ns for p in parts if p.start_ns is not None]
    ends = [p.end_ns for p in parts if p.end_ns is not None]
    start = min(starts) if starts else 0
    end = max(ends) if ends else start
    infos = tuple(FileInfo(path=os.path.relpath(p.path, folder), starting_time_ns=p.start_ns or 0,
                           duration_ns=(p.end_ns or 0) - (p.start_ns or 0),
                           message_count=p.message_count) for p in parts)
    return BagMetadata(starting_time_ns=start, duration_ns=end - start,
                       message_count=sum(p.message_count for p in parts),
                       topics=tuple(topics.values()),
                       relative_file_paths=tuple(i.path for i in infos), files=infos)


def _resolve(path: Path) -> tuple[Path, Path | None, list[Path]]:
    """(folder, metadata.yaml or None, storage files found without metadata)."""
    if not path.exists():
        raise BagError(f"{path}: no such bag (expected a folder with metadata.yaml and .mcap)")
    if path.is_file():
        if path.name == METADATA_FILE:
            return path.parent, path, []
        if path.suffix == ".mcap":
            return path.parent, None, [path]
        raise BagError(f"{path}: not a bag (expected a folder with metadata.yaml and .mcap "
                       f"files, or an .mcap file)")
    meta = path / METADATA_FILE
    if meta.is_file():
        return path, meta, []
    found = sorted(path.glob("*.mcap"))
    if not found:
        raise BagError(f"{path}: not a bag (no {METADATA_FILE} and no .mcap file in it)")
    return path, None, found


class BagReader:
    """A bag opened for reading: a folder (``metadata.yaml`` + MCAP files) or one .mcap file.

    ``metadata`` comes from ``metadata.yaml`` or, when that is missing, from the files;
    ``clean`` is False when something had to be recovered, and ``problems`` says what.
    A bag whose ``metadata.yaml`` disagrees with its damaged files raises BagError.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.folder, meta_path, found = _resolve(self.path)
        self.problems: list[str] = []
        self._scans: dict[Path, FileScan] = {}
        self._summaries: dict[Path, Summary] = {}
        if meta_path is not None:
            self.metadata = self._from_metadata_file(meta_path)
            self.files = tuple(self.folder / p for p in self.metadata.relative_file_paths)
            self.has_metadata_file = True
        else:
            self.files = tuple(found)
            self.metadata = self._from_files()
            self.has_metadata_file = False
            if self.path.suffix != ".mcap":
                self.problems.insert(0, f"{METADATA_FILE} is missing (the recorder did not "
                                        f"finish); metadata read from the MCAP files")
        self.clean = not self.problems

    @property
    def size_bytes(self) -> int:
        """Total size of the storage files."""
        return sum(p.stat().st_size for p in self.files if p.exists())

    def scan(self, path: Path) -> FileScan:
        """The sequential read of one of the bag's files (cached)."""
        if path not in self._scans:
            self._scans[path] = scan_file(path)
        return self._scans[path]

    def _from_metadata_file(self, meta_path: Path) -> BagMetadata:
        metadata = read_metadata(meta_path)
        if metadata.storage_identifier != STORAGE_ID:
            raise BagError(f"{meta_path}: storage {metadata.storage_identifier!r} is not "
                           f"supported (only {STORAGE_ID})")
        if metadata.compression_mode:
            raise BagError(f"{meta_path}: {metadata.compression_mode} compression "
                           f"({metadata.compression_format}) is not supported")
        if not metadata.relative_file_paths:
            raise BagError(f"{meta_path}: lists no storage files")
        listed = {f.path: f.message_count for f in metadata.files}
        for rel in metadata.relative_file_paths:
            path = self.folder / rel
            if not path.is_file():
                raise BagError(f"{path}: listed in {meta_path.name} but missing")
            summary = closed_summary(path)
            if summary is not None:
                self._summaries[path] = summary
                assert summary.statistics is not None
                have = summary.statistics.message_count
            else:
                scan = self.scan(path)
                if not scan.clean:
                    raise BagError(
                        f"{path}: {scan.problem}; {meta_path.name} lists "
                        f"{listed.get(rel, metadata.message_count)} messages, "
                        f"{scan.message_count} are readable (run `topofold bag reindex "
                        f"{self.folder}` to keep the readable part)")
                have = scan.message_count
            want = listed.get(rel, metadata.message_count if len(listed) <= 1 else None)
            if want is not None and have != want:
                raise BagError(f"{path}: holds {have} messages but {meta_path.name} lists "
                               f"{want} (run `topofold bag reindex {self.folder}`)")
        return metadata

    def _from_files(self) -> BagMetadata:
        parts = []
        for path in self.files:
            summary = closed_summary(path)
            if summary is not None:
                self._summaries[path] = summary
                parts.append(file_part_from_summary(path, summary))
                continue
            scan = self.scan(path)
            if not scan.clean:
                self.problems.append(
                    f"{path.name} was not closed cleanly ({scan.problem}); read "
                    f"{scan.readable_bytes} of {scan.size_bytes} bytes, {scan.message_count} "
                    f"messages")
            parts.append(file_part_from_scan(scan))
        return merge_file_metadata(parts, self.folder)

    def messages(self, topics: Iterable[str] | None = None,
                 start_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) logged at or after ``start_ns``, in log-time
        order per file (file order for a recovered file)."""
        wanted = None if topics is None else set(topics)
        for path in self.files:
            if path in self._summaries:
                yield from self._indexed_messages(path, wanted, start_ns)
            else:
                yield from self._scanned_messages(path, wanted, start_ns)

    def _indexed_messages(self, path: Path, wanted: set[str] | None,
                          start_ns: int | None) -> Iterator[BagMessage]:
        try:
            with path.open("rb") as f:
                reader = make_reader(f, validate_crcs=True)
                # The start is filtered here: the name of mcap's argument changed across versions.
                for _, channel, message in reader.iter_messages(
                        topics=None if wanted is None else sorted(wanted), log_time_order=True):
                    if start_ns is None or message.log_time >= start_ns:
                        yield BagMessage(channel.topic, message.log_time, message.publish_time,
                                         bytes(message.data))
        except OSError as err:
            raise BagError(f"{path}: cannot read ({err})") from err
        except UnsupportedCompressionError as err:
            raise BagError(f"{path}: {err} (install the zstandard or lz4 package)") from err
        except MCAP_ERRORS as err:
            raise BagError(f"{path}: corrupt MCAP data ({err})") from err

    def _scanned_messages(self, path: Path, wanted: set[str] | None,
                          start_ns: int | None) -> Iterator[BagMessage]:
        channels: dict[int, Channel] = {}
        for record in RecordScanner(path).records():
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (wanted is not None and channel.topic not in wanted):
                    continue
                if start_ns is not None and record.log_time < start_ns:
                    continue
                yield BagMessage(channel.topic, record.log_time, record.publish_time,
                                 bytes(record.data))
