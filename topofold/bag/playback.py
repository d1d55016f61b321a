"""What ``topofold bag play`` decides without ROS: its options, timing and publisher QoS."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from topofold.bag.errors import BagError
from topofold.bag.metadata import QosProfile

_NS_PER_S = 1_000_000_000
# rosbag2 publishes /clock at 40 Hz when --clock is given without a rate.
DEFAULT_CLOCK_HZ = 40.0


@dataclass(frozen=True)
class PlayConfig:
    """Tunables of the player; times in seconds of wall time unless named otherwise."""

    rate: float = 1.0
    start_offset_s: float = 0.0
    loop: bool = False
    clock_hz: float = 0.0  # 0: do not publish /clock
    topics: tuple[str, ...] = ()  # empty: every topic of the bag
    # Before the first message, wait until every publisher (/clock too) has matched this many
    # subscribers (error after wait_timeout_s); with 0, wait at most discovery_wait_s for the
    # subscribers the ROS graph already shows.
    wait_for_subscribers: int = 0
    wait_timeout_s: float = 10.0
    discovery_wait_s: float = 1.0
    # After a publisher matches a reader, the reader may not have matched the publisher yet;
    # a volatile reader misses what is sent in that gap.
    match_settle_s: float = 0.1
    # Reliable publishers wait this long for every reader to acknowledge before exiting.
    ack_timeout_s: float = 5.0
    # History kept per publisher, so bursts (high --rate) are not overwritten before readers
    # acknowledge them; the recorded depth is used when larger.
    min_queue_depth: int = 100
    # Before the first message, also wait (wait_timeout_s) until each of these nodes
    # subscribes to a played topic and every subscription the graph shows is matched.
    wait_for_nodes: tuple[str, ...] = ()
    # Lockstep: play as fast as the nodes answer, not at the recorded timing; before a
    # message on lockstep_gate (a JSON payload with stamp_ns T), wait (at most
    # lockstep_timeout_s) until a JSON message stamped T is heard on lockstep_topic. Replaying
    # a fold run this way gives each frame t the inputs of the run in its order: the
    # controller's action of tick t is played once the replayed graph of frame t is out.
    lockstep_topic: str = ""
    lockstep_gate: str = "/topofold/action"
    lockstep_timeout_s: float = 10.0
    # While a gate waits, the latest message on each of these topics (the waiting frame) is
    # published again this often, as the sim republishes a waiting frame (a node that was not
    # ready misses none; the nodes skip a frame they already have)
    lockstep_republish: tuple[str, ...] = ("/camera/color/camera_info",
                                           "/camera/color/image_raw")
    lockstep_republish_s: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise BagError(f"rate {self.rate} must be a positive number")
        if not (math.isfinite(self.start_offset_s) and self.start_offset_s >= 0):
            raise BagError(f"start offset {self.start_offset_s} s must be >= 0")
        if not (math.isfinite(self.clock_hz) and self.clock_hz >= 0):
            raise BagError(f"clock rate {self.clock_hz} Hz must be >= 0")
        if self.wait_for_subscribers < 0:
            raise BagError(f"wait for {self.wait_for_subscribers} subscribers: must be >= 0")
        for name in ("wait_timeout_s", "discovery_wait_s", "match_settle_s", "ack_timeout_s",
                     "lockstep_timeout_s", "lockstep_republish_s"):
            if not getattr(self, name) >= 0:
                raise BagError(f"{name} {getattr(self, name)} must be >= 0")
        if self.min_queue_depth < 1:
            raise BagError(f"min_queue_depth {self.min_queue_depth} must be >= 1")
        if self.lockstep_topic and self.loop:
            raise BagError("--lockstep plays a run once: it cannot --loop")


@dataclass(frozen=True)
class PlaybackClock:
    """Maps bag time to wall time: bag time ``b`` plays at ``wall_start + (b - bag_start) / rate``.

    All times in nanoseconds (bag time as recorded, wall time of the clock the player sleeps on).
    """

    bag_start_ns: int
    wall_start_ns: int
    rate: float

    def wall_time_ns(self, bag_time_ns: int) -> int:
        """When to publish a message logged at ``bag_time_ns``."""
        return self.wall_start_ns + round((bag_time_ns - self.bag_start_ns) / self.rate)

    def bag_time_ns(self, wall_time_ns: int) -> int:
        """The bag time being played at ``wall_time_ns`` (what /clock says)."""
        return self.bag_start_ns + round((wall_time_ns - self.wall_start_ns) * self.rate)


def seconds_to_ns(seconds: float) -> int:
    """Seconds as integer nanoseconds."""
    return round(seconds * _NS_PER_S)


def playback_qos(recorded: Sequence[QosProfile], min_depth: int) -> QosProfile:
    """The QoS to offer for a topic recorded with ``recorded`` publisher profiles.

    Reliable / transient-local only if every recorded publisher was; KEEP_LAST with at least
    ``min_depth``. Nothing recorded: reliable, volatile, KEEP_LAST.
    """
    known = [q for q in recorded if q.reliability in ("reliable", "best_effort")]
    reliable = not known or all(q.reliability == "reliable" for q in known)
    latched = bool(recorded) and all(q.durability == "transient_local" for q in recorded)
    depths = [q.depth for q in recorded if q.history == "keep_last"]
    return QosProfile(history="keep_last", depth=max([min_depth, *depths]),
                      reliability="reliable" if reliable else "best_effort",
                      durability="transient_local" if latched else "volatile")
