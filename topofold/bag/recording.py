"""What ``topofold bag record`` decides without ROS: its options and which topics to record."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from topofold.bag.errors import BagError


@dataclass(frozen=True)
class RecordConfig:
    """Tunables of the recorder; times in seconds."""

    topics: tuple[str, ...] = ()  # absolute names; empty with all_topics
    all_topics: bool = False
    exclude: str = ""  # a regular expression: matching topics are not recorded (ros2's -x)
    duration_s: float | None = None  # stop after this long (None: until SIGINT/SIGTERM)
    max_messages: int | None = None  # stop after this many messages in all
    # How often the ROS graph is searched for new topics (and the open chunk checked for age).
    discovery_period_s: float = 0.2
    # Subscription history: messages DDS holds for us while the writer is busy.
    queue_depth: int = 100
    # On stop, keep taking what DDS has already received for at most this long.
    drain_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if self.all_topics == bool(self.topics):
            raise BagError("name the topics to record, or give -a to record all topics")
        for topic in self.topics:
            if not topic.startswith("/") or "//" in topic or topic.endswith("/") and topic != "/":
                raise BagError(f"topic {topic!r} is not an absolute topic name like /chatter")
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and self.duration_s > 0):
            raise BagError(f"duration {self.duration_s} s must be positive")
        if self.max_messages is not None and self.max_messages < 1:
            raise BagError(f"max messages {self.max_messages} must be >= 1")
        if not self.discovery_period_s > 0 or not self.drain_timeout_s >= 0:
            raise BagError("discovery_period_s must be > 0 and drain_timeout_s >= 0")
        if self.exclude:
            try:
                re.compile(self.exclude)
            except re.error as err:
                raise BagError(f"--exclude {self.exclude!r} is not a regular expression: "
                               f"{err}") from err
        if self.queue_depth < 1:
            raise BagError(f"queue_depth {self.queue_depth} must be >= 1")


def absolute_topic(name: str) -> str:
    """``chatter`` -> ``/chatter`` (names given on the command line are relative to /)."""
    return name if name.startswith("/") else "/" + name


def default_bag_name(now_s: float | None = None) -> Path:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS`` in local time, as ``ros2 bag record`` names bags."""
    return Path(time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S", time.localtime(now_s)))


def is_hidden(topic: str) -> bool:
    """Hidden topics have a name part starting with ``_`` (not recorded by -a)."""
    return any(part.startswith("_") for part in topic.split("/"))


@dataclass(frozen=True)
class TopicChoice:
    """A topic to subscribe now, or one that cannot be recorded and why."""

    name: str
    msgtype: str
    reason: str = ""  # non-empty: skip it


def choose_topics(config: RecordConfig, graph: Mapping[str, Sequence[str]],
                  with_publishers: Iterable[str], already: Iterable[str]) -> list[TopicChoice]:
    """The topics of ``graph`` (name -> types) to start recording now.

    Only topics that have a publisher are chosen (their QoS and type are known then);
    ``already`` subscribed ones are left out.
    """
    done = set(already)
    published = set(with_publishers)
    wanted = set(config.topics)
    choices = []
    for name, types in sorted(graph.items()):
        if name in done or name not in published:
            continue
        if config.all_topics and is_hidden(name):
            continue
        if config.exclude and re.fullmatch(config.exclude, name):
            continue
        if not config.all_topics and name not in wanted:
            continue
        if len(types) != 1:
            choices.append(TopicChoice(name, "", f"it is published with several types "
                                                 f"({', '.join(types)})"))
            continue
        choices.append(TopicChoice(name, types[0]))
    return choices
