"""``topofold bag record | play | info | export | reindex`` — rosbag2 MCAP bags, like
``ros2 bag`` (``export``: the messages as PNG/MP4 and JSON lines).

``info``, ``export`` and ``reindex`` never load rclpy; ``record`` and ``play`` import their
ROS modules only when they run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from topofold.bag.errors import BagError
from topofold.bag.info import format_info
from topofold.bag.playback import DEFAULT_CLOCK_HZ, PlayConfig
from topofold.bag.reader import BagReader
from topofold.bag.recording import RecordConfig, absolute_topic, default_bag_name
from topofold.bag.reindex import reindex
from topofold.bag.writer import WriterConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``bag`` verbs and their options."""
    verbs = parser.add_subparsers(dest="bag_command", metavar="VERB", required=True)

    rec = verbs.add_parser("record", help="record topics into a new bag",
                           description="Record topics into a new bag folder (metadata.yaml + "
                                       "MCAP). Stops on SIGINT/SIGTERM, --duration or "
                                       "--max-messages, and always closes the bag properly.")
    rec.add_argument("topics", nargs="*", metavar="TOPIC", help="topics to record")
    rec.add_argument("-a", "--all", action="store_true", dest="all_topics",
                     help="record every topic, including ones that appear later")
    rec.add_argument("-x", "--exclude", default="", metavar="REGEX",
                     help="do not record topics whose whole name matches REGEX (with -a)")
    rec.add_argument("-o", "--output", type=Path, metavar="BAG",
                     help="bag folder to create (default: rosbag2_YYYY_MM_DD-HH_MM_SS)")
    rec.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    rec.add_argument("--max-messages", type=int, metavar="N", help="stop after N messages")
    writer_defaults = WriterConfig()
    rec.add_argument("--chunk-size", type=int, metavar="BYTES",
                     default=writer_defaults.chunk_size_bytes,
                     help="MCAP chunk size (default %(default)s)")
    rec.add_argument("--flush-interval", type=float, metavar="S",
                     default=writer_defaults.flush_interval_s,
                     help="write the open chunk to disk at least every S seconds, the most a "
                          "killed recorder loses (default %(default)s)")

    play = verbs.add_parser("play", help="republish a bag's messages",
                            description="Republish the recorded messages at their recorded "
                                        "timing, with the recorded QoS.")
    play_defaults = PlayConfig()
    play.add_argument("bag", type=Path, metavar="BAG")
    play.add_argument("-r", "--rate", type=float, default=play_defaults.rate,
                      help="playback speed factor (default %(default)s)")
    play.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0,
                      metavar="HZ", help="publish /clock from bag time at HZ "
                                         f"(default {DEFAULT_CLOCK_HZ:g} when given)")
    play.add_argument("--topics", nargs="+", metavar="T", default=[],
                      help="play only these topics")
    play.add_argument("-l", "--loop", action="store_true", help="play again and again")
    play.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                      help="skip the first S seconds of the bag")
    play.add_argument("--wait-for-subscribers", type=int, metavar="N",
                      default=play_defaults.wait_for_subscribers,
                      help="wait until every topic has N matched subscribers before playing "
                           "(error after --wait-timeout); default: wait at most "
                           "--discovery-wait for the subscribers already known")
    play.add_argument("--wait-for-nodes", default="", metavar="A,B",
                      help="also wait until these nodes (comma-separated) subscribe to a "
                           "played topic and are matched (error after --wait-timeout)")
    play.add_argument("--lockstep", default="", metavar="TOPIC",
                      help="play as fast as the nodes answer: before each message on "
                           "--lockstep-gate (stamped T), wait until a message stamped T is "
                           "heard on TOPIC (e.g. /topofold/graph: a fold run replayed frame "
                           "by frame, each frame's inputs in the run's order)")
    play.add_argument("--lockstep-gate", default=play_defaults.lockstep_gate, metavar="TOPIC",
                      help="the played topic whose messages wait (default %(default)s)")
    play.add_argument("--lockstep-timeout", type=float, metavar="S",
                      default=play_defaults.lockstep_timeout_s,
                      help="the longest wait for one frame (default %(default)s); a wait that "
                           "runs out is counted and the play goes on")
    play.add_argument("--wait-timeout", type=float, metavar="S",
                      default=play_defaults.wait_timeout_s,
                      help="bound of --wait-for-subscribers (default %(default)s)")
    play.add_argument("--discovery-wait", type=float, metavar="S",
                      default=play_defaults.discovery_wait_s,
                      help="without --wait-for-subscribers, wait at most S for known "
                           "subscribers to match (default %(default)s)")

    info = verbs.add_parser("info", help="summarise a bag",
                            description="Print a bag's files, size, duration, times and "
                                        "per-topic counts; reads what it can of a bag that was "
                                        "not closed cleanly.")
    info.add_argument("bag", type=Path, metavar="BAG")

    exp = verbs.add_parser("export", help="write a bag's messages as PNG/MP4 and JSON lines",
                           description="Write a bag's messages as files: each image topic as "
                                       "PNGs (or an MP4 with --video), TopoFold's JSON "
                                       "payloads decoded and validated, and every other "
                                       "message by its fields, one JSON line per message; "
                                       "OUT/export.json says what was written. No ROS "
                                       "installation needed.")
    exp.add_argument("bag", type=Path, metavar="BAG")
    exp.add_argument("-o", "--out", type=Path, required=True, metavar="DIR",
                     help="folder to create (not overwritten)")
    exp.add_argument("--topics", nargs="+", metavar="T", default=[],
                     help="export only these topics (default: all)")
    exp.add_argument("--every", type=int, default=1, metavar="N",
                     help="every N-th message of each topic (default %(default)s)")
    exp.add_argument("--start", type=float, metavar="S", help="from S seconds into the bag")
    exp.add_argument("--end", type=float, metavar="S", help="up to S seconds into the bag")
    exp.add_argument("--video", type=float, default=0.0, metavar="FPS",
                     help="images as one MP4 per topic at FPS instead of PNGs")

    fix = verbs.add_parser("reindex", help="rebuild metadata.yaml of a damaged bag",
                           description="Rewrite metadata.yaml from the files; MCAP files that "
                                       "were not closed are rewritten from their readable part "
                                       "(the original is kept as <file>.orig).")
    fix.add_argument("bag", type=Path, metavar="BAG")


def _record(args: argparse.Namespace) -> int:
    config = RecordConfig(topics=tuple(absolute_topic(t) for t in args.topics),
                          all_topics=args.all_topics, exclude=args.exclude,
                          duration_s=args.duration,
                          max_messages=args.max_messages)
    writer_config = WriterConfig(chunk_size_bytes=args.chunk_size,
                                 flush_interval_s=args.flush_interval)
    output = args.output or default_bag_name()
    if output.exists():
        raise BagError(f"{output} already exists; not overwriting a bag (choose another name "
                       f"with -o or remove it)")
    from topofold.ros.bag_record import record

    return record(output, config, writer_config)


def _play(args: argparse.Namespace) -> int:
    config = PlayConfig(rate=args.rate, start_offset_s=args.start_offset, loop=args.loop,
                        clock_hz=args.clock,
                        topics=tuple(absolute_topic(t) for t in args.topics),
                        wait_for_subscribers=args.wait_for_subscribers,
                        wait_timeout_s=args.wait_timeout, discovery_wait_s=args.discovery_wait,
                        wait_for_nodes=tuple(n.strip() for n in args.wait_for_nodes.split(",")
                                             if n.strip()),
                        lockstep_topic=absolute_topic(args.lockstep) if args.lockstep else "",
                        lockstep_gate=absolute_topic(args.lockstep_gate),
                        lockstep_timeout_s=args.lockstep_timeout)
    reader = BagReader(args.bag)
    for problem in reader.problems:
        print(f"warning: {problem}")
    from topofold.ros.bag_play import play

    return play(reader, config)


def _info(args: argparse.Namespace) -> int:
    reader = BagReader(args.bag)
    print(format_info(reader.metadata, reader.size_bytes, reader.problems), end="")
    return 0


def _export(args: argparse.Namespace) -> int:
    from topofold.bag.export import ExportConfig, export

    config = ExportConfig(topics=tuple(absolute_topic(t) for t in args.topics),
                          every=args.every, start_s=args.start, end_s=args.end,
                          video_fps=args.video)
    report = export(args.bag, args.out, config)
    for topic, r in report.items():
        skipped = "".join(f"; skipped {n}: {why}" for why, n in r["skipped"].items())
        print(f"{topic}: {r['written']} -> {args.out / r.get('path', '')}{skipped}")
    print(f"Wrote {args.out / 'export.json'}")
    return 0


def _reindex(args: argparse.Namespace) -> int:
    report = reindex(args.bag)
    meta = report.metadata
    for note in report.notes:
        print(note)
    print(f"Wrote {args.bag / 'metadata.yaml'}: {meta.message_count} messages on "
          f"{len(meta.topics)} topics")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run the verb; BagError (a TopofoldError) is reported by the caller as one line."""
    verbs = {"record": _record, "play": _play, "info": _info, "export": _export,
             "reindex": _reindex}
    return verbs[args.bag_command](args)
