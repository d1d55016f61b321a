"""``topofold bag play``: republish a bag's raw messages at their recorded timing, or in
lockstep with the nodes (``--lockstep``: see :class:`topofold.bag.playback.PlayConfig`).

Publishers offer the recorded QoS (see :func:`topofold.bag.playback.playback_qos`). Before the
first message the player waits for subscribers to match (bounded), and before it exits it waits
until reliable readers have acknowledged everything, so a listener started first gets every
message in order. Status lines go to stdout.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator

import rclpy
from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from topofold.bag.errors import BagError
from topofold.bag.metadata import QosProfile, TopicInfo
from topofold.bag.playback import PlaybackClock, PlayConfig, playback_qos, seconds_to_ns
from topofold.bag.reader import BagMessage, BagReader
from topofold.ros.bag_record import StopFlag, ros_session
from topofold.ros.common import RosToolError, resolve_msg_type

NODE_NAME = "topofold_bag_player"
# Longest sleep between checks of SIGINT/SIGTERM while waiting for the next message.
_POLL_S = 0.02
# /clock as rclcpp::ClockQoS: best effort, the latest value only.
_CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.BEST_EFFORT)


def qos_to_rclpy(profile: QosProfile) -> QoSProfile:
    """The rclpy profile for a publisher offering ``profile`` (history, depth, reliability,
    durability; other policies left at their defaults)."""
    return QoSProfile(
        history=(HistoryPolicy.KEEP_ALL if profile.history == "keep_all"
                 else HistoryPolicy.KEEP_LAST),
        depth=max(1, profile.depth),
        reliability=(ReliabilityPolicy.BEST_EFFORT if profile.reliability == "best_effort"
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if profile.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE))


def _clock_message(bag_time_ns: int) -> Clock:
    sec, nanosec = divmod(bag_time_ns, 1_000_000_000)
    return Clock(clock=Time(sec=sec, nanosec=nanosec))


class BagPlayer(Node):
    """One raw publisher per played topic (plus /clock with --clock)."""

    def __init__(self, topics: list[TopicInfo], config: PlayConfig) -> None:
        super().__init__(NODE_NAME, start_parameter_services=False, enable_rosout=False)
        self._config = config
        self._reliable: dict[str, bool] = {}
        self._pubs: dict[str, Publisher] = {}
        for topic in topics:
            qos = playback_qos(topic.offered_qos_profiles, config.min_queue_depth)
            try:
                msg_class = resolve_msg_type(topic.type)
            except RosToolError as err:
                raise BagError(f"cannot play {topic.name}: {err} (leave it out with --topics)") \
                    from err
            self._pubs[topic.name] = self.create_publisher(msg_class, topic.name,
                                                           qos_to_rclpy(qos))
            self._reliable[topic.name] = qos.reliability == "reliable"
        self._clock_pub = (self.create_publisher(Clock, "/clock", _CLOCK_QOS)
                           if config.clock_hz > 0 else None)
        self._next_clock_ns = 0
        self._heard: set[int] = set()  # lockstep: stamps heard on the lockstep topic
        # lockstep: the latest message of each republished topic (the waiting frame)
        self._frame: dict[str, BagMessage] = {}
        self.lockstep_waits = self.lockstep_timeouts = 0
        if config.lockstep_topic:
            if config.lockstep_gate not in self._pubs:
                raise BagError(f"--lockstep-gate {config.lockstep_gate} is not a played "
                               f"topic ({', '.join(self._pubs)})")
            self.create_subscription(String, config.lockstep_topic, self._on_answer,
                                     QoSProfile(depth=100,
                                                reliability=ReliabilityPolicy.RELIABLE))

    def _on_answer(self, msg: String) -> None:
        try:
            stamp = json.loads(msg.data)["stamp_ns"]
        except (ValueError, KeyError, TypeError):
            return  # not ours: the wait goes on until a stamped one or the timeout
        self._heard.add(int(stamp))

    def _gate(self, message: BagMessage, stop: StopFlag) -> None:
        """Lockstep: before a message on the gate topic stamped T, wait for T's answer."""
        try:
            stamp = int(json.loads(deserialize_message(message.data, String).data)["stamp_ns"])
        except (ValueError, KeyError, TypeError):
            return
        first = self.lockstep_waits == 0
        self.lockstep_waits += 1
        start = time.monotonic()
        deadline = start + self._config.lockstep_timeout_s
        every = self._config.lockstep_republish_s
        again = 1
        # The first frame waits for one republish at least: a node whose readers matched the
        # player (or the extractor) a moment late then has it too, as under the sim, which
        # republishes its first frame while the node graph comes up
        while (stamp not in self._heard or (first and again == 1 and every > 0)) and not stop:
            if every > 0 and time.monotonic() - start >= again * every:
                again += 1
                for topic in self._config.lockstep_republish:  # the info before the image
                    if topic in self._frame:
                        self._pubs[topic].publish(self._frame[topic].data)
            if time.monotonic() >= deadline:
                self.lockstep_timeouts += 1
                heard = max(self._heard, default=None)
                print(f"warning: nothing stamped {stamp} on {self._config.lockstep_topic} "
                      f"within {self._config.lockstep_timeout_s:g} s (the latest heard: "
                      f"{heard}): playing on", file=sys.stderr, flush=True)
                return
            rclpy.spin_once(self, timeout_sec=_POLL_S)
        self._heard = {s for s in self._heard if s >= stamp}

    def matched(self) -> dict[str, int]:
        """Subscriptions matched per played topic (and /clock with --clock)."""
        pubs = dict(self._pubs)
        if self._clock_pub is not None:
            pubs[self._clock_pub.topic_name] = self._clock_pub
        return {name: pub.get_subscription_count() for name, pub in pubs.items()}

    def wait_for_subscribers(self, stop: StopFlag) -> dict[str, int]:
        """Wait (bounded) for subscribers to match; returns the matched counts.

        With ``wait_for_subscribers`` N > 0 every topic must match N within ``wait_timeout_s``
        (BagError otherwise); with 0, wait at most ``discovery_wait_s`` for the subscribers the
        graph already shows.
        """
        cfg = self._config
        need = cfg.wait_for_subscribers
        strict = need or cfg.wait_for_nodes
        deadline = time.monotonic() + (cfg.wait_timeout_s if strict else cfg.discovery_wait_s)
        while not stop:
            matched = self.matched()
            seen = {t: self.count_subscribers(t) for t in matched}
            absent = self._absent_nodes()
            all_matched = all(matched[t] >= seen[t] for t in matched)
            if need:
                ok = all(n >= need for n in matched.values())
            else:
                ok = any(seen.values()) and all_matched
            if cfg.wait_for_nodes:  # the named nodes are there, and matched
                ok = ok and not absent and all_matched
            if ok:
                if any(matched.values()):
                    time.sleep(cfg.match_settle_s)
                return matched
            if time.monotonic() >= deadline:
                if strict:
                    short = [f"{t} ({n})" for t, n in matched.items() if n < need]
                    short += [f"node {n}" for n in absent]
                    raise BagError(f"not every subscriber matched within "
                                   f"{cfg.wait_timeout_s:g} s: {', '.join(short) or 'matching'}")
                return matched
            if self._config.lockstep_topic:
                rclpy.spin_once(self, timeout_sec=_POLL_S)
            else:
                time.sleep(_POLL_S)
        return self.matched()

    def _absent_nodes(self) -> list[str]:
        """The ``wait_for_nodes`` that subscribe to no played topic yet."""
        subscribed = {i.node_name for t in self._pubs
                      for i in self.get_subscriptions_info_by_topic(t)}
        return [n for n in self._config.wait_for_nodes if n not in subscribed]

    def _sleep_until(self, bag_ns: int, clock: PlaybackClock, stop: StopFlag) -> None:
        """Sleep until the wall time of bag time ``bag_ns``, publishing /clock ticks on the way
        (never ahead of ``bag_ns``: an oversleeping loop must not run the clock past the
        message about to be published)."""
        wall_ns = clock.wall_time_ns(bag_ns)
        period_ns = seconds_to_ns(1.0 / self._config.clock_hz) if self._clock_pub else 0
        while not stop:
            now = time.monotonic_ns()
            if self._clock_pub is not None and now >= self._next_clock_ns:
                self._clock_pub.publish(_clock_message(min(clock.bag_time_ns(now), bag_ns)))
                self._next_clock_ns = now + period_ns
            if now >= wall_ns:
                return
            wake = min(wall_ns, self._next_clock_ns) if self._clock_pub else wall_ns
            time.sleep(min(max(wake - now, 0) / 1e9, _POLL_S))

    def play_once(self, messages: Iterator[BagMessage], stop: StopFlag) -> int:
        """Publish ``messages`` at their timing scaled by the rate; returns how many."""
        count = 0
        clock: PlaybackClock | None = None
        for message in messages:
            if stop:
                break
            if self._config.lockstep_topic:
                if message.topic == self._config.lockstep_gate:
                    self._gate(message, stop)
            else:
                if clock is None:
                    clock = PlaybackClock(message.log_time_ns, time.monotonic_ns(),
                                          self._config.rate)
                    self._next_clock_ns = 0
                self._sleep_until(message.log_time_ns, clock, stop)
            if stop:
                break
            self._pubs[message.topic].publish(message.data)
            if self._config.lockstep_topic and \
                    message.topic in self._config.lockstep_republish:
                self._frame[message.topic] = message
            count += 1
        return count

    def wait_for_acks(self) -> list[str]:
        """Wait for reliable readers to acknowledge; returns the topics that did not in time."""
        deadline = time.monotonic() + self._config.ack_timeout_s
        late = []
        for name, pub in self._pubs.items():
            if not self._reliable[name] or pub.get_subscription_count() == 0:
                continue
            left = max(0.0, deadline - time.monotonic())
            if not pub.wait_for_all_acked(Duration(nanoseconds=seconds_to_ns(left))):
                late.append(name)
        return late


def play(reader: BagReader, config: PlayConfig) -> int:
    """Play the bag; returns the exit code."""
    metadata = reader.metadata
    topics = ([metadata.topic(t) for t in config.topics] if config.topics
              else [t for t in metadata.topics if t.message_count > 0])
    if not topics:
        raise BagError(f"{reader.path}: no messages to play")
    start_ns = metadata.starting_time_ns + seconds_to_ns(config.start_offset_s)
    names = [t.name for t in topics]
    total = sum(t.message_count for t in topics)
    with ros_session() as stop:
        player = BagPlayer(topics, config)
        try:
            matched = player.wait_for_subscribers(stop)
            offset = f" from +{config.start_offset_s:g} s" if config.start_offset_s else ""
            print(f"Playing {len(topics)} topics ({total} messages) of {reader.path}{offset} at "
                  f"rate {config.rate:g}; subscribers: "
                  f"{', '.join(f'{t} {n}' for t, n in matched.items())}", flush=True)
            played = 0
            while not stop:
                this_pass = player.play_once(reader.messages(names, start_ns), stop)
                played += this_pass
                if not config.loop or this_pass == 0:
                    break
            late = player.wait_for_acks()
        finally:
            player.destroy_node()
    if late:
        print(f"warning: not every subscriber acknowledged {', '.join(late)} within "
              f"{config.ack_timeout_s:g} s; it may have missed messages", file=sys.stderr)
    lockstep = (f"; lockstep on {config.lockstep_topic}: {player.lockstep_waits} frames, "
                f"{player.lockstep_timeouts} waits timed out") if config.lockstep_topic else ""
    print(f"Played {played} messages{lockstep}", flush=True)
    return 0
