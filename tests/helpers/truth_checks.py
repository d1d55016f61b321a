"""Checks every ground-truth graph must pass, flat or folded (shared by the sim tests)."""

from __future__ import annotations

import numpy as np


def truth_problems(graph, layers: np.ndarray, members_of_regions: list[np.ndarray] | None = None,
                   num_vertices: int | None = None) -> list[str]:
    """What is wrong with a GarmentTruth and its label image (empty when nothing is)."""
    problems = []
    adjacency: dict[int, set[int]] = {n.id: set() for n in graph.nodes}
    for e in graph.edges:
        adjacency[e.source].add(e.target)
        adjacency[e.target].add(e.source)
    seen, todo = set(), [graph.nodes[0].id]
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo.extend(adjacency[n] - seen)
    if seen != set(adjacency):
        problems.append(f"graph not connected: {sorted(set(adjacency) - seen)} unreachable")
    for e in graph.edges:
        if e.d_ij + 1e-9 < e.length:
            problems.append(f"edge {e.source}-{e.target}: d_ij {e.d_ij} < length {e.length}")
    in_regions = {nid for r in graph.regions for nid in r.nodes}
    if in_regions != set(adjacency):
        problems.append(f"nodes in no region: {sorted(set(adjacency) - in_regions)}")
    if members_of_regions is not None and num_vertices is not None:
        covered = np.zeros(num_vertices, dtype=bool)
        for m in members_of_regions:
            covered[m] = True
        if not covered.all():
            problems.append(f"{int((~covered).sum())} cloth vertices in no region")
    for n in graph.nodes:
        if n.visible:
            u, v = int(n.pixel[0]), int(n.pixel[1])
            if not (layers[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] != 0).any():
                problems.append(f"node {n.id} visible at {n.pixel} off the cloth")
    return problems
