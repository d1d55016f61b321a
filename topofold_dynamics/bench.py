"""``topofold bench dynamics``: time per frame of correct + predict + Jacobian on the CPU, for
graphs of 16, 32, 64 and 128 nodes, against the torch modules and the autograd Jacobian in the
same run.

Graphs are synthetic ladders of quad regions (valid TopoGraphs with vertex, crease and sleeve
nodes, every node in one or two regions, edges along the region contours): the model's cost
depends on the node, edge and membership counts, not on the garment. The committed weights are
used when present (timing does not depend on the weights). Each size: the whole frame through
``DynamicsPipeline.frame`` with tracks (one frame of 30 Hz feedback), with the Jacobian of 8
feature nodes, split into its parts; and, for comparison, predict + Jacobian through the torch
modules (the batched tangents without the compiled pass) and the autograd Jacobian alone.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from msgs_json import GraphEdge, GraphNode, NodeTrack, NodeTracks, Region, RobotAction, TopoGraph
from topofold.measure import Report, percentiles
from topofold_dynamics.graphs import to_tensors
from topofold_dynamics.model import FeedbackModel, ForwardModel, deformation_jacobian
from topofold_dynamics.pipeline import DynamicsPipeline

SIZES = (16, 32, 64, 128)


def synthetic_graph(num_nodes: int, seed: int = 0) -> TopoGraph:
    """A ladder of quads: nodes 2k, 2k+1 are a rung; region k = (2k, 2k+1, 2k+3, 2k+2)."""
    if num_nodes < 4 or num_nodes % 2:
        raise ValueError(f"synthetic graphs need an even node count >= 4, got {num_nodes}")
    rng = np.random.default_rng(seed)
    rungs = num_nodes // 2
    types = ["vertex", "crease", "sleeve"]
    regions = [(2 * k, 2 * k + 1, 2 * k + 3, 2 * k + 2) for k in range(rungs - 1)]
    member: dict[int, list[int]] = {i: [] for i in range(num_nodes)}
    for r, nodes in enumerate(regions):
        for n in nodes:
            member[n].append(r)
    pos = np.array([[0.02 * (i // 2), 0.1 * (i % 2), 0.0] for i in range(num_nodes)])
    pos += rng.normal(0, 0.002, pos.shape) * [1, 1, 0]
    pl = pos.tolist()
    nodes = tuple(GraphNode(id=i, type=types[(i // 2) % 3], p=tuple(pl[i]),
                            velocity=(0.0, 0.0, 0.0), h=0.0, p_c=tuple(pl[i]),
                            regions=tuple(member[i]), pixel=None, visible=True)
                  for i in range(num_nodes))
    pairs = {(2 * k, 2 * k + 1) for k in range(rungs)}
    pairs |= {(i, i + 2) for i in range(num_nodes - 2)}
    edges = []
    for a, b in sorted(pairs):
        length = float(np.linalg.norm(pos[a] - pos[b]))
        mid = ((pos[a] + pos[b]) / 2).tolist()
        edges.append(GraphEdge(source=a, target=b, length=length, stretch=1.0, d_ij=length,
                               p_ij=tuple(mid), r_ij=(0.0, 0.0, 0.0)))
    return TopoGraph(stamp_ns=0, frame_id="table", seq=0, source="observed", nodes=nodes,
                     edges=tuple(edges),
                     regions=tuple(Region(id=r, kind="body", layer=0, nodes=n)
                                   for r, n in enumerate(regions)))


def _models(weights_dir: Path) -> tuple[ForwardModel, FeedbackModel, str]:
    from topofold_dynamics.train import load_model

    fwd, fb = weights_dir / "forward.pt", weights_dir / "feedback.pt"
    if fwd.exists() and fb.exists():
        return load_model(fwd), load_model(fb), "committed weights"
    torch.manual_seed(0)
    return ForwardModel().eval(), FeedbackModel().eval(), "untrained (no committed weights)"


def bench_dynamics(frames: int = 200, weights_dir: Path | None = None,
                   threads: int = 1) -> Report:
    from topofold_dynamics.cli import WEIGHTS_DIR

    torch.set_num_threads(threads)
    forward, feedback, which = _models(weights_dir or WEIGHTS_DIR)
    report = Report(command=f"topofold bench dynamics --frames {frames}")
    report.figure("weights", which)
    report.figure("torch_threads", threads)
    table = report.table("time per frame (ms, CPU): correct + predict + Jacobian of 8 feature "
                         "nodes; the torch modules and the autograd Jacobian alone for comparison",
                         ["nodes", "edges", "frame_p50", "frame_p95", "correct_p50",
                          "predict_jacobian_p50", "messages_p50", "torch_modules_p50",
                          "autograd_jacobian_p50", "speedup_vs_torch", "speedup_vs_autograd"])
    rng = np.random.default_rng(0)
    for n in SIZES:
        graph = synthetic_graph(n)
        pipe = DynamicsPipeline(forward, feedback)
        pipe.on_observed(graph)
        grasp = n - 1
        base = np.array([nd.p for nd in graph.nodes])
        parts: dict[str, list[float]] = {"frame": [], "correct": [], "predict_jacobian": [],
                                         "messages": []}
        for f in range(frames):
            lift = 0.002 * f
            p_robot = base[grasp] + [-0.001 * f, 0.0, lift]
            pipe.on_action(RobotAction(stamp_ns=f, frame_id="table", seq=f,
                                       p_robot=tuple(p_robot), gripper=1, grasped_node=grasp))
            vis = rng.random(n) > 0.2
            tracks = NodeTracks(stamp_ns=f, frame_id="table", seq=f, graph_seq=0, tracks=tuple(
                NodeTrack(node_id=i, pixel=(0.0, 0.0),
                          p=tuple(base[i] + rng.normal(0, 0.001, 3) * [1, 1, 0]),
                          visible=bool(vis[i]), confidence=1.0) for i in range(n)))
            if f == 0:
                from msgs_json import FoldStatus

                pipe.on_status(FoldStatus(
                    stamp_ns=0, frame_id="table", seq=0, fold_index=0, folds_planned=1,
                    fold_kind="body", stage="lift", grasp_node=grasp,
                    feature_nodes=tuple(range(0, 16, 2))[:8], targets=((0.0, 0.0, 0.0),) * 8,
                    control_mode="jacobian", done=False, success=None, max_diameter_m=None,
                    area_ratio=None, message=""))
            t0 = time.perf_counter()
            result = pipe.frame(tracks, stamp_ns=f)
            parts["frame"].append((time.perf_counter() - t0) * 1e3
                                  - result.timings_ms["messages"])
            for k in ("correct", "predict_jacobian", "messages"):
                parts[k].append(result.timings_ms[k])
        g = to_tensors(graph, RobotAction(stamp_ns=0, frame_id="table", seq=0,
                                          p_robot=tuple(base[grasp]), gripper=1,
                                          grasped_node=grasp))
        auto, eager, compiled = [], [], []
        for _ in range(max(10, frames // 10)):
            t0 = time.perf_counter()
            deformation_jacobian(forward, g, list(range(8)))
            t1 = time.perf_counter()
            forward.predict_with_jacobian(g, list(range(8)), compiled=False)
            t2 = time.perf_counter()
            forward.predict_with_jacobian(g, list(range(8)))
            t3 = time.perf_counter()
            auto.append((t1 - t0) * 1e3)
            eager.append((t2 - t1) * 1e3)
            compiled.append((t3 - t2) * 1e3)
        p50 = {k: percentiles(v[5:], k, "ms") for k, v in parts.items()}
        pj = p50["predict_jacobian"]["predict_jacobian_ms_p50"]
        auto50, eager50, comp50 = (float(np.median(x)) for x in (auto, eager, compiled))
        table.add(nodes=n, edges=len(graph.edges), frame_p50=p50["frame"]["frame_ms_p50"],
                  frame_p95=p50["frame"]["frame_ms_p95"],
                  correct_p50=p50["correct"]["correct_ms_p50"], predict_jacobian_p50=pj,
                  messages_p50=p50["messages"]["messages_ms_p50"],
                  torch_modules_p50=eager50, autograd_jacobian_p50=auto50,
                  speedup_vs_torch=eager50 / max(comp50, 1e-9),
                  speedup_vs_autograd=auto50 / max(comp50, 1e-9))
    report.figure("note", "frame = inputs + correct + predict + Jacobian (compute); messages "
                  "= building the published TopoGraph/Jacobian payloads, listed apart; "
                  "torch_modules = predict + Jacobian through the torch modules instead of the "
                  "compiled pass; both speedups against the compiled predict + Jacobian, "
                  "timed interleaved with them on the same graph")
    return report
