"""``topofold bag record``: subscribe raw to topics and write what arrives into a bag.

Status lines on stdout (tests and scripts wait on them):
``Subscribed to topic '/x' (pkg/msg/T)`` once a topic's subscription has matched a publisher,
``Ready: ...`` once every named topic is subscribed (with -a: after the first discovery pass),
``Recorded N messages ...`` after the bag is closed.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

from topofold.bag.errors import BagError
from topofold.bag.metadata import QosProfile
from topofold.bag.recording import RecordConfig, TopicChoice, choose_topics
from topofold.bag.writer import BagWriter, WriterConfig
from topofold.ros.common import RosToolError, matching_qos, resolve_msg_type

NODE_NAME = "topofold_bag_recorder"


class StopFlag:
    """Set by SIGINT or SIGTERM; the tools poll it and finish cleanly."""

    def __init__(self) -> None:
        self.is_set = False

    def __bool__(self) -> bool:
        return self.is_set

    def set(self, signum: int, _frame: FrameType | None) -> None:
        self.is_set = True


@contextmanager
def ros_session() -> Iterator[StopFlag]:
    """rclpy initialised without its signal handlers; SIGINT/SIGTERM set the yielded flag."""
    stop = StopFlag()
    previous = {s: signal.signal(s, stop.set) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield stop
    finally:
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _duration_ns(duration: object) -> int:
    return int(getattr(duration, "nanoseconds", 0))


def qos_from_rclpy(profile: QoSProfile) -> QosProfile:
    """An offered rclpy profile as the bag stores it (policy names, durations in ns)."""
    return QosProfile(
        history=profile.history.name.lower(),
        depth=int(profile.depth),
        reliability=profile.reliability.name.lower(),
        durability=profile.durability.name.lower(),
        deadline_ns=_duration_ns(profile.deadline),
        lifespan_ns=_duration_ns(profile.lifespan),
        liveliness=profile.liveliness.name.lower(),
        liveliness_lease_duration_ns=_duration_ns(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


class BagRecorder(Node):
    """Discovers topics, subscribes raw with a QoS matching their publishers, writes messages."""

    def __init__(self, writer: BagWriter, config: RecordConfig) -> None:
        super().__init__(NODE_NAME, start_parameter_services=False, enable_rosout=False)
        self._writer = writer
        self._config = config
        self._subs: dict[str, Subscription] = {}
        self._types: dict[str, str] = {}
        self._unmatched: set[str] = set()
        self._skipped: set[str] = set()
        self._ready = False
        self._started_s = time.monotonic()
        self._discovery_timer = self.create_timer(config.discovery_period_s, self._on_discovery)

    @property
    def done(self) -> bool:
        """True once --duration or --max-messages is reached."""
        max_messages = self._config.max_messages
        if max_messages is not None and self._writer.message_count >= max_messages:
            return True
        duration = self._config.duration_s
        return duration is not None and time.monotonic() - self._started_s >= duration

    def _on_discovery(self) -> None:
        graph = dict(self.get_topic_names_and_types())
        published = [t for t in graph if self.count_publishers(t) > 0]
        for choice in choose_topics(self._config, graph, published,
                                    [*self._subs, *self._skipped]):
            self._subscribe(choice)
        self._report_matches()
        self._writer.flush_if_due()

    def _subscribe(self, choice: TopicChoice) -> None:
        reason = choice.reason
        infos = self.get_publishers_info_by_topic(choice.name)
        hashes = {str(i.topic_type_hash) for i in infos}
        if not reason:
            try:
                msg_class = resolve_msg_type(choice.msgtype)
                self._writer.add_topic(choice.name, choice.msgtype,
                                       [qos_from_rclpy(i.qos_profile) for i in infos],
                                       type_hash=hashes.pop() if len(hashes) == 1 else None)
            except (RosToolError, BagError) as err:
                reason = str(err)
        if reason:
            if not self._config.all_topics:
                raise RosToolError(f"cannot record {choice.name}: {reason}")
            self._skipped.add(choice.name)
            print(f"Skipping topic '{choice.name}': {reason}", file=sys.stderr, flush=True)
            return
        qos = matching_qos(self, choice.name, depth=self._config.queue_depth)
        self._subs[choice.name] = self.create_subscription(
            msg_class, choice.name, lambda data, topic=choice.name: self._on_message(topic, data),
            qos, raw=True)
        self._types[choice.name] = choice.msgtype
        self._unmatched.add(choice.name)

    def _on_message(self, topic: str, data: bytes) -> None:
        if not self.done:
            self._writer.write(topic, data, time.time_ns())

    def _report_matches(self) -> None:
        for name in sorted(self._unmatched):
            if self._subs[name].get_publisher_count() > 0:
                self._unmatched.discard(name)
                print(f"Subscribed to topic '{name}' ({self._types[name]})", flush=True)
        if self._ready or self._unmatched:
            return
        if self._config.all_topics:
            self._ready = True
            print(f"Ready: recording all topics ({len(self._subs)} so far, "
                  f"looking for new ones every {self._config.discovery_period_s:g} s)",
                  flush=True)
        elif set(self._config.topics) <= set(self._subs):
            self._ready = True
            print(f"Ready: recording {len(self._subs)} topics", flush=True)

    def stop_discovery(self) -> None:
        """No more new topics (before draining)."""
        self.destroy_timer(self._discovery_timer)


def _drain(executor: SingleThreadedExecutor, writer: BagWriter, timeout_s: float) -> None:
    """Take what DDS already received, until a spin brings nothing new or time is up."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        before = writer.message_count
        executor.spin_once(timeout_sec=0.05)
        if writer.message_count == before:
            return


def record(output: Path, config: RecordConfig, writer_config: WriterConfig) -> int:
    """Record until SIGINT/SIGTERM, --duration or --max-messages; returns the exit code."""
    writer = BagWriter(output, writer_config)
    with ros_session() as stop:
        writer.open()
        try:
            recorder = BagRecorder(writer, config)
            executor = SingleThreadedExecutor()
            executor.add_node(recorder)
            wanted = "all topics" if config.all_topics else ", ".join(config.topics)
            print(f"Recording {wanted} to {output}", flush=True)
            try:
                while not stop and not recorder.done:
                    executor.spin_once(timeout_sec=0.1)
                recorder.stop_discovery()
                _drain(executor, writer, config.drain_timeout_s)
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            finally:
                executor.shutdown(timeout_sec=0)
                recorder.destroy_node()
        finally:
            metadata = writer.close()
    print(f"Recorded {metadata.message_count} messages on {len(metadata.topics)} topics "
          f"to {output}", flush=True)
    return 0
