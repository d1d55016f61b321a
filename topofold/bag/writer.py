"""Write a rosbag2 bag: ``<bag>/<bag name>_0.mcap`` (profile ros2, CDR) and ``metadata.yaml``.

Messages are stored as the raw CDR bytes received. Chunks are finished when they reach
``chunk_size_bytes`` or are ``flush_interval_s`` old, so a recorder that is killed loses at most
the open chunk; ``metadata.yaml`` is written by :meth:`BagWriter.close` only.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, TypeVar

from mcap.exceptions import McapError
from mcap.writer import CompressionType, Writer

from topofold import __version__
from topofold.bag.errors import BagError
from topofold.bag.metadata import (
    METADATA_FILE,
    SERIALIZATION_FORMAT,
    BagMetadata,
    FileInfo,
    QosProfile,
    TopicInfo,
    qos_list_to_yaml_text,
    write_metadata,
)
from topofold.bag.msgdefs import SCHEMA_ENCODING, message_definition, type_description_hash

_T = TypeVar("_T")

PROFILE = "ros2"
LIBRARY = f"topofold-{__version__}"
# Name and key of the MCAP metadata record in which rosbag2 repeats metadata.yaml.
ROSBAG2_METADATA_RECORD = "rosbag2"
ROSBAG2_METADATA_KEY = "serialized_metadata"


@dataclass(frozen=True)
class WriterConfig:
    """Tunables of :class:`BagWriter`."""

    chunk_size_bytes: int = 512 * 1024
    # A killed recorder loses at most the messages of this many seconds.
    flush_interval_s: float = 1.0
    # MCAP chunk compression ("zstd", as ros2 bag's mcap storage presets, or "none"): a camera
    # that sees a still scene compresses hundreds of times, a moving arm some ten times.
    compression: str = "zstd"

    def __post_init__(self) -> None:
        if self.compression not in ("zstd", "none"):
            raise BagError(f"compression {self.compression!r}: use 'zstd' or 'none'")
        if not 1024 <= self.chunk_size_bytes <= 1 << 30:
            raise BagError(f"chunk_size_bytes {self.chunk_size_bytes} is not in [1 KiB, 1 GiB]")
        if not self.flush_interval_s > 0:
            raise BagError(f"flush_interval_s {self.flush_interval_s} must be positive")


def storage_file_name(bag: Path) -> str:
    """``<bag name>_0.mcap``, the name rosbag2 gives the first storage file."""
    return f"{bag.name}_0.mcap"


@dataclass
class _Topic:
    info: TopicInfo
    channel_id: int
    count: int = 0


class BagWriter:
    """Writes one new bag folder; use as a context manager or call open() and close().

    ``add_topic`` then ``write(topic, cdr_bytes, log_time_ns)`` with times in nanoseconds since
    the epoch. The folder must not exist: a bag is never overwritten.
    """

    def __init__(self, path: Path, config: WriterConfig | None = None,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.config = config or WriterConfig()
        self._monotonic = monotonic
        self._file: BinaryIO | None = None
        self._mcap: Writer | None = None
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._count = 0
        self._unflushed = 0
        self._last_flush_s = 0.0

    @property
    def storage_path(self) -> Path:
        """The MCAP file."""
        return self.path / storage_file_name(self.path)

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    @property
    def topics(self) -> tuple[str, ...]:
        """Names of the topics added so far."""
        return tuple(self._topics)

    def open(self) -> None:
        """Create the folder and start the MCAP file; BagError if the folder exists."""
        if self.path.exists():
            raise BagError(f"{self.path} already exists; not overwriting a bag (choose another "
                           f"name with -o or remove it)")
        try:
            self.path.mkdir(parents=True)
            self._file = self.storage_path.open("xb")
        except OSError as err:
            raise BagError(f"cannot create {self.storage_path}: {err}") from err
        self._mcap = Writer(self._file, chunk_size=self.config.chunk_size_bytes,
                            compression=CompressionType.ZSTD if self.config.compression ==
                            "zstd" else CompressionType.NONE)
        self._guard(lambda: self._mcap.start(profile=PROFILE, library=LIBRARY))
        self._last_flush_s = self._monotonic()

    def add_topic(self, name: str, msgtype: str,
                  offered_qos_profiles: Sequence[QosProfile] = (),
                  type_hash: str | None = None) -> None:
        """Register ``name`` of ``pkg/msg/Type`` (schema: its definition from the typestore).

        ``type_hash`` is the publisher's ``RIHS01_...`` hash; computed when None.
        """
        mcap = self._require_open()
        if name in self._topics:
            known = self._topics[name].info.type
            if known != msgtype:
                raise BagError(f"topic {name} is already recorded as {known}, not {msgtype}")
            return
        if msgtype not in self._schemas:
            definition = message_definition(msgtype)
            self._schemas[msgtype] = self._guard(lambda: mcap.register_schema(
                name=msgtype, encoding=SCHEMA_ENCODING, data=definition.encode("utf-8")))
        type_hash = type_description_hash(msgtype) if type_hash is None else type_hash
        info = TopicInfo(name=name, type=msgtype, serialization_format=SERIALIZATION_FORMAT,
                         offered_qos_profiles=tuple(offered_qos_profiles),
                         type_description_hash=type_hash)
        channel_id = self._guard(lambda: mcap.register_channel(
            topic=name, message_encoding=SERIALIZATION_FORMAT, schema_id=self._schemas[msgtype],
            metadata={"offered_qos_profiles": qos_list_to_yaml_text(info.offered_qos_profiles),
                      "topic_type_hash": type_hash}))
        self._topics[name] = _Topic(info=info, channel_id=channel_id)

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized message; times in nanoseconds since the epoch."""
        mcap = self._require_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise BagError(f"topic {topic} was not added to the bag before writing")
        entry.count += 1
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        self._guard(lambda: mcap.add_message(channel_id=entry.channel_id, log_time=log_time_ns,
                                             data=data, publish_time=publish,
                                             sequence=entry.count))
        self._count += 1
        self._unflushed += 1
        self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns,
                                                                        log_time_ns)
        self._end_ns = log_time_ns if self._end_ns is None else max(self._end_ns, log_time_ns)
        self.flush_if_due()

    def flush_if_due(self) -> bool:
        """Finish the open chunk and flush the file if it is ``flush_interval_s`` old."""
        if self._mcap is None or self._unflushed == 0:
            return False
        if self._monotonic() - self._last_flush_s < self.config.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Finish the open chunk and hand everything written so far to the OS.

        With mcap < 1.6 (no ``Writer.flush``) the open chunk stays in memory until it is full.
        """
        mcap = self._require_open()
        assert self._file is not None
        self._guard(getattr(mcap, "flush", self._file.flush))
        self._unflushed = 0
        self._last_flush_s = self._monotonic()

    def metadata(self) -> BagMetadata:
        """The metadata of what has been written so far."""
        start = self._start_ns or 0
        duration = (self._end_ns - start) if self._end_ns is not None else 0
        name = self.storage_path.name
        topics = tuple(replace(t.info, message_count=t.count) for t in self._topics.values())
        return BagMetadata(starting_time_ns=start, duration_ns=duration,
                           message_count=self._count, topics=topics, relative_file_paths=(name,),
                           files=(FileInfo(path=name, starting_time_ns=start,
                                           duration_ns=duration, message_count=self._count),))

    def close(self) -> BagMetadata:
        """Finish the MCAP (summary, footer) and write ``metadata.yaml``; returns the metadata."""
        mcap = self._require_open()
        metadata = self.metadata()
        self._guard(lambda: mcap.add_metadata(
            ROSBAG2_METADATA_RECORD, {ROSBAG2_METADATA_KEY: metadata.to_serialized_metadata()}))
        self._guard(mcap.finish)
        assert self._file is not None
        try:
            self._file.close()
        except OSError as err:
            raise BagError(f"cannot close {self.storage_path}: {err}") from err
        self._mcap = None
        self._file = None
        write_metadata(self.path / METADATA_FILE, metadata)
        return metadata

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # Keep what was recorded even when the caller failed: close the bag properly.
        if self._mcap is not None:
            self.close()

    def _require_open(self) -> Writer:
        if self._mcap is None:
            raise BagError(f"bag {self.path} is not open for writing")
        return self._mcap

    def _guard(self, action: Callable[[], _T]) -> _T:
        try:
            return action()
        except (OSError, McapError) as err:
            raise BagError(f"cannot write {self.storage_path}: {err}") from err
