"""``topofold bench ...``: measured benchmarks (tables, or one JSON object with --json)."""

from __future__ import annotations

import argparse

from topofold.measure import add_json_flag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="BENCH", required=True)
    p = verbs.add_parser("sim", help="real-time factor of the simulated bench and its parts")
    p.add_argument("--ticks", type=int, default=60, help="control periods to time")
    p.add_argument("--seed", type=int, default=0)
    add_json_flag(p)


def run(args: argparse.Namespace) -> int:
    if args.verb == "sim":
        from topofold_sim.bench import bench_sim

        bench_sim(args.ticks, args.seed).emit(args.json)
    return 0
