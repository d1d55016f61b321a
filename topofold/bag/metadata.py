"""``metadata.yaml`` of a rosbag2 bag, format version 9 as Jazzy's rosbag2 writes it.

Times are nanoseconds (since the Unix epoch for ``*_time_ns``); QoS policies are the rmw names
(``keep_last``, ``reliable``, ``transient_local``, ...) that version 9 stores as strings.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from topofold.bag.errors import BagError

METADATA_FILE = "metadata.yaml"
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
STORAGE_ID = "mcap"
SERIALIZATION_FORMAT = "cdr"

# RMW_DURATION_INFINITE, as rmw reports an unset deadline/lifespan/lease duration.
INFINITE_NS = 2**63 - 1
_NS_PER_S = 1_000_000_000

# Version <= 8 bags store the policies as rmw enum integers.
_HISTORY = ("system_default", "keep_last", "keep_all", "unknown")
_RELIABILITY = ("system_default", "reliable", "best_effort", "unknown", "best_available")
_DURABILITY = ("system_default", "transient_local", "volatile", "unknown", "best_available")
_LIVELINESS = ("system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown",
               "best_available")


def _policy(value: Any, names: tuple[str, ...], what: str) -> str:
    if isinstance(value, bool):
        raise BagError(f"QoS {what} {value!r} is not a policy name")
    if isinstance(value, int):
        return names[value] if 0 <= value < len(names) else "unknown"
    if isinstance(value, str) and value.lower() in names:
        return value.lower()
    raise BagError(f"QoS {what} {value!r} is not one of {', '.join(names)}")


def _time_to_yaml(ns: int) -> dict[str, int]:
    return {"sec": ns // _NS_PER_S, "nsec": ns % _NS_PER_S}


def _time_from_yaml(node: Any, what: str) -> int:
    try:
        ns = int(node["sec"]) * _NS_PER_S + int(node["nsec"])
    except (KeyError, TypeError, ValueError) as err:
        raise BagError(f"QoS {what} {node!r} is not {{sec, nsec}}") from err
    # Foxy-era rmw "infinite" values all mean RMW_DURATION_INFINITE.
    return INFINITE_NS if ns >= 0x7FFFFFFF * _NS_PER_S else ns


@dataclass(frozen=True)
class QosProfile:
    """One offered QoS profile; durations in nanoseconds (``INFINITE_NS`` = unset)."""

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for value, names, what in ((self.history, _HISTORY, "history"),
                                   (self.reliability, _RELIABILITY, "reliability"),
                                   (self.durability, _DURABILITY, "durability"),
                                   (self.liveliness, _LIVELINESS, "liveliness")):
            if value not in names:
                raise BagError(f"QoS {what} {value!r} is not one of {', '.join(names)}")
        if self.depth < 0:
            raise BagError(f"QoS depth {self.depth} is negative")

    def to_yaml(self) -> dict[str, Any]:
        """The version-9 mapping, keys in rosbag2's order."""
        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": _time_to_yaml(self.deadline_ns),
            "lifespan": _time_to_yaml(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": _time_to_yaml(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }

    @classmethod
    def from_yaml(cls, node: Any) -> QosProfile:
        """Parse a version 8 (enum integers) or 9 (names) mapping."""
        if not isinstance(node, Mapping):
            raise BagError(f"QoS profile {node!r} is not a mapping")
        try:
            return cls(
                history=_policy(node["history"], _HISTORY, "history"),
                depth=int(node["depth"]),
                reliability=_policy(node["reliability"], _RELIABILITY, "reliability"),
                durability=_policy(node["durability"], _DURABILITY, "durability"),
                deadline_ns=_time_from_yaml(node["deadline"], "deadline"),
                lifespan_ns=_time_from_yaml(node["lifespan"], "lifespan"),
                liveliness=_policy(node["liveliness"], _LIVELINESS, "liveliness"),
                liveliness_lease_duration_ns=_time_from_yaml(
                    node["liveliness_lease_duration"], "liveliness_lease_duration"),
                avoid_ros_namespace_conventions=bool(node["avoid_ros_namespace_conventions"]),
            )
        except KeyError as err:
            raise BagError(f"QoS profile lacks {err}") from err
        except (TypeError, ValueError) as err:
            raise BagError(f"QoS profile {dict(node)!r} is malformed: {err}") from err


def qos_list_to_yaml_text(profiles: Sequence[QosProfile]) -> str:
    """The profiles as one YAML string (the MCAP channel's ``offered_qos_profiles``)."""
    if not profiles:
        return ""
    return _dump([p.to_yaml() for p in profiles])


def qos_list_from_yaml(node: Any) -> tuple[QosProfile, ...]:
    """Profiles from a YAML sequence, or from a string holding one (version <= 8, channels)."""
    if isinstance(node, str):
        if not node.strip():
            return ()
        try:
            node = yaml.safe_load(node)
        except yaml.YAMLError as err:
            raise BagError(f"offered_qos_profiles is not YAML: {err}") from err
    if node is None:
        return ()
    if not isinstance(node, list):
        raise BagError(f"offered_qos_profiles {node!r} is not a list")
    return tuple(QosProfile.from_yaml(item) for item in node)


@dataclass(frozen=True)
class TopicInfo:
    """A recorded topic: its name, type (``pkg/msg/Type``), offered QoS and message count."""

    name: str
    type: str
    serialization_format: str = SERIALIZATION_FORMAT
    offered_qos_profiles: tuple[QosProfile, ...] = ()
    type_description_hash: str = ""
    message_count: int = 0


@dataclass(frozen=True)
class FileInfo:
    """One storage file of the bag; times in nanoseconds (start: since the epoch)."""

    path: str
    starting_time_ns: int
    duration_ns: int
    message_count: int


@dataclass(frozen=True)
class BagMetadata:
    """The content of ``metadata.yaml``; times in nanoseconds (start: since the epoch)."""

    starting_time_ns: int
    duration_ns: int
    message_count: int
    topics: tuple[TopicInfo, ...]
    relative_file_paths: tuple[str, ...]
    files: tuple[FileInfo, ...]
    version: int = METADATA_VERSION
    storage_identifier: str = STORAGE_ID
    compression_format: str = ""
    compression_mode: str = ""
    custom_data: Mapping[str, str] | None = None
    ros_distro: str = ROS_DISTRO

    @property
    def end_time_ns(self) -> int:
        """Time of the last message, nanoseconds since the epoch."""
        return self.starting_time_ns + self.duration_ns

    def topic(self, name: str) -> TopicInfo:
        """The topic called ``name``; BagError if the bag has none."""
        for topic in self.topics:
            if topic.name == name:
                return topic
        raise BagError(f"topic {name} is not in the bag "
                       f"(it has {', '.join(t.name for t in self.topics) or 'no topics'})")

    def to_mapping(self) -> dict[str, Any]:
        """The inner mapping of ``rosbag2_bagfile_information``, keys in rosbag2's order."""
        return {
            "version": self.version,
            "storage_identifier": self.storage_identifier,
            "duration": {"nanoseconds": self.duration_ns},
            "starting_time": {"nanoseconds_since_epoch": self.starting_time_ns},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.type,
                        "serialization_format": t.serialization_format,
                        "offered_qos_profiles": [q.to_yaml() for q in t.offered_qos_profiles],
                        "type_description_hash": t.type_description_hash,
                    },
                    "message_count": t.message_count,
                }
                for t in self.topics
            ],
            "compression_format": self.compression_format,
            "compression_mode": self.compression_mode,
            "relative_file_paths": list(self.relative_file_paths),
            "files": [
                {
                    "path": f.path,
                    "starting_time": {"nanoseconds_since_epoch": f.starting_time_ns},
                    "duration": {"nanoseconds": f.duration_ns},
                    "message_count": f.message_count,
                }
                for f in self.files
            ],
            "custom_data": dict(self.custom_data) if self.custom_data else None,
            "ros_distro": self.ros_distro,
        }

    def to_yaml(self) -> str:
        """The text of ``metadata.yaml``."""
        return _dump({"rosbag2_bagfile_information": self.to_mapping()})

    def to_serialized_metadata(self) -> str:
        """The YAML rosbag2 stores in the MCAP ``rosbag2`` metadata record (no outer key)."""
        return _dump(self.to_mapping())

    @classmethod
    def from_mapping(cls, info: Any) -> BagMetadata:
        """Parse the inner mapping (versions 4 to 9); BagError on anything malformed."""
        if not isinstance(info, Mapping):
            raise BagError("rosbag2_bagfile_information is not a mapping")
        try:
            version = int(info["version"])
            if not 4 <= version <= METADATA_VERSION:
                raise BagError(f"metadata version {version} is not supported (4 to "
                               f"{METADATA_VERSION})")
            topics = tuple(
                TopicInfo(
                    name=str(t["topic_metadata"]["name"]),
                    type=str(t["topic_metadata"]["type"]),
                    serialization_format=str(t["topic_metadata"]["serialization_format"]),
                    offered_qos_profiles=qos_list_from_yaml(
                        t["topic_metadata"].get("offered_qos_profiles")),
                    type_description_hash=str(
                        t["topic_metadata"].get("type_description_hash") or ""),
                    message_count=int(t["message_count"]),
                )
                for t in info["topics_with_message_count"] or ()
            )
            files = tuple(
                FileInfo(
                    path=str(f["path"]),
                    starting_time_ns=int(f["starting_time"]["nanoseconds_since_epoch"]),
                    duration_ns=int(f["duration"]["nanoseconds"]),
                    message_count=int(f["message_count"]),
                )
                for f in info.get("files") or ()
            )
            custom = info.get("custom_data")
            return cls(
                version=version,
                storage_identifier=str(info["storage_identifier"]),
                duration_ns=int(info["duration"]["nanoseconds"]),
                starting_time_ns=int(info["starting_time"]["nanoseconds_since_epoch"]),
                message_count=int(info["message_count"]),
                topics=topics,
                compression_format=str(info.get("compression_format") or ""),
                compression_mode=str(info.get("compression_mode") or ""),
                relative_file_paths=tuple(str(p) for p in info["relative_file_paths"]),
                files=files,
                custom_data={str(k): str(v) for k, v in custom.items()} if custom else None,
                ros_distro=str(info.get("ros_distro") or ""),
            )
        except KeyError as err:
            raise BagError(f"lacks the field {err}") from err
        except (TypeError, ValueError, AttributeError) as err:
            raise BagError(f"has a malformed field ({err})") from err


def read_metadata(path: Path) -> BagMetadata:
    """Parse ``path`` (a ``metadata.yaml``); BagError naming the file on any problem."""
    try:
        text = path.read_text("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise BagError(f"{path}: cannot read ({err})") from err
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        where = getattr(err, "problem_mark", None)
        line = f" at line {where.line + 1}" if where is not None else ""
        raise BagError(f"{path}: not valid YAML{line}") from err
    if not isinstance(doc, Mapping) or "rosbag2_bagfile_information" not in doc:
        raise BagError(f"{path}: not rosbag2 metadata (no rosbag2_bagfile_information)")
    try:
        return BagMetadata.from_mapping(doc["rosbag2_bagfile_information"])
    except BagError as err:
        raise BagError(f"{path}: {err}") from err


def write_metadata(path: Path, metadata: BagMetadata) -> None:
    """Write ``path`` atomically (a reader never sees a half-written file)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(metadata.to_yaml(), "utf-8")
        tmp.replace(path)
    except OSError as err:
        raise BagError(f"{path}: cannot write ({err})") from err


class _RosbagDumper(yaml.SafeDumper):
    """Block style as yaml-cpp emits it: sequences indented under their key, null as ``~``."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        super().increase_indent(flow, False)


def _represent_none(dumper: yaml.SafeDumper, _: None) -> yaml.ScalarNode:
    return dumper.represent_scalar("tag:yaml.org,2002:null", "~")


def _represent_str(dumper: yaml.SafeDumper, value: str) -> yaml.ScalarNode:
    return dumper.represent_scalar("tag:yaml.org,2002:str", value,
                                   style='"' if value == "" else None)


_RosbagDumper.add_representer(type(None), _represent_none)
_RosbagDumper.add_representer(str, _represent_str)


def _dump(data: Any) -> str:
    return yaml.dump(data, Dumper=_RosbagDumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=1_000_000)
