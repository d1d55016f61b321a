"""Test peer of the bag tests: ``talk`` publishes known messages, ``listen`` collects them.

talk N: publishes N std_msgs/String on /chatter and N sensor_msgs/Image (64x48 rgb8) on
/camera/image, reliable, after reading ``go`` on stdin and matching a subscriber on each topic;
prints ``done N`` once every message is acknowledged.
listen N: subscribes raw to both topics and /clock, prints ``ready``, then one JSON line per
message (``{"topic": ..., "data": hex}``) once it has N of both topics; exit 1 on timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import String

CHATTER = "/chatter"
IMAGE = "/camera/image"
WIDTH, HEIGHT = 64, 48
TIMEOUT_S = 30.0
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE)


def make_string(i: int) -> String:
    """The i-th /chatter message."""
    return String(data=f"hello {i}")


def make_image(i: int) -> Image:
    """The i-th /camera/image message: a 64x48 rgb8 ramp shifted by i."""
    msg = Image(height=HEIGHT, width=WIDTH, encoding="rgb8", is_bigendian=0, step=WIDTH * 3)
    msg.header.stamp.sec = 1000 + i
    msg.header.stamp.nanosec = 1000 * i
    msg.header.frame_id = "camera_color_optical"
    msg.data = bytes((i + k) % 256 for k in range(WIDTH * HEIGHT * 3))
    return msg


def _wait(predicate, node: Node) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit("timed out")
        rclpy.spin_once(node, timeout_sec=0.02)


def talk(count: int) -> int:
    node = Node("bag_test_talker")
    chatter = node.create_publisher(String, CHATTER, RELIABLE)
    image = node.create_publisher(Image, IMAGE, RELIABLE)
    print("publishers up", flush=True)
    if sys.stdin.readline().strip() != "go":
        return 1
    _wait(lambda: chatter.get_subscription_count() > 0 and image.get_subscription_count() > 0,
          node)
    for i in range(count):
        chatter.publish(make_string(i))
        image.publish(make_image(i))
        time.sleep(0.005)
    acked = all(p.wait_for_all_acked(Duration(seconds=10)) for p in (chatter, image))
    print(f"done {count}" if acked else "not acknowledged", flush=True)
    return 0 if acked else 1


def listen(count: int) -> int:
    node = Node("bag_test_listener")
    got: list[tuple[str, bytes]] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    for topic, msg_type in ((CHATTER, String), (IMAGE, Image)):
        node.create_subscription(msg_type, topic, lambda d, t=topic: got.append((t, d)), qos,
                                 raw=True)
    node.create_subscription(Clock, "/clock", lambda d: got.append(("/clock", d)),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
                             raw=True)
    print("ready", flush=True)

    def complete() -> bool:
        return all(sum(t == topic for t, _ in got) >= count for topic in (CHATTER, IMAGE))

    _wait(complete, node)
    for topic, data in got:
        print(json.dumps({"topic": topic, "data": data.hex()}), flush=True)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=["talk", "listen"])
    parser.add_argument("count", type=int)
    args = parser.parse_args()
    rclpy.init()
    try:
        return talk(args.count) if args.mode == "talk" else listen(args.count)
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
