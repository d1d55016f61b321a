"""Contract tests of msgs_json: golden files, round trips, rejections and a fuzz test."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import jsonschema_rs
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from msgs_json import (
    MESSAGE_TYPES,
    DecodeError,
    EncodeError,
    GraphNode,
    Region,
    TopoGraph,
    decode,
    encode,
    to_dict,
)
from msgs_json.codec import schema_documents, schema_file_name
from msgs_json.examples import examples, taut_edge

GOLDEN = Path(__file__).parent / "golden"
EXAMPLES = examples()


def test_every_message_type_has_a_schema_and_an_example() -> None:
    docs = schema_documents()
    for msg_type in MESSAGE_TYPES:
        name = schema_file_name(msg_type)
        assert name in docs, f"no schema file {name}"
        assert docs[name]["properties"]["schema"]["const"] == msg_type.SCHEMA
        assert docs[name]["properties"]["version"]["const"] == msg_type.VERSION
        assert msg_type.SCHEMA.split("/")[-1] in EXAMPLES


@pytest.mark.parametrize("name", sorted(schema_documents()))
def test_schema_documents_are_valid_json_schema(name: str) -> None:
    assert jsonschema_rs.meta.is_valid(schema_documents()[name])


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_golden_file_matches_example(name: str) -> None:
    msg = EXAMPLES[name]
    path = GOLDEN / f"{name}.v{msg.VERSION}.json"
    text = encode(msg, indent=2) + "\n"
    if os.environ.get("TOPOFOLD_REGEN_GOLDEN") == "1":
        path.write_text(text)
    assert path.exists(), f"{path} missing: run with TOPOFOLD_REGEN_GOLDEN=1 once"
    golden = path.read_text()
    assert decode(golden) == msg
    assert golden == text, f"{path.name} drifted from the example; the wire format changed"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip_compact_and_bytes(name: str) -> None:
    msg = EXAMPLES[name]
    assert decode(encode(msg)) == msg
    assert decode(encode(msg).encode("utf-8"), type(msg)) == msg


def test_decode_restricts_to_expected_type() -> None:
    with pytest.raises(DecodeError, match="expected topofold/RobotAction"):
        decode(encode(EXAMPLES["TopoGraph"]), type(EXAMPLES["RobotAction"]))


def _graph_body() -> dict[str, Any]:
    return copy.deepcopy(to_dict(EXAMPLES["TopoGraph"]))


def _bad(mutate) -> str:
    body = _graph_body()
    mutate(body)
    return json.dumps(body)


@pytest.mark.parametrize(
    ("why", "payload", "match"),
    [
        ("not json", "{nodes: 3", "not valid JSON"),
        ("not utf-8", b"\xff\xfe{", "not valid JSON"),
        ("array", "[1, 2]", "expected a JSON object"),
        ("unknown schema", '{"schema": "x/Y", "version": 1}', "unknown schema"),
        ("wrong version", _bad(lambda b: b.update(version=2)), "version 2 is not supported"),
        ("bool version", _bad(lambda b: b.update(version=True)), "not supported"),
        ("missing field", _bad(lambda b: b.pop("edges")), "edges"),
        ("extra field", _bad(lambda b: b.update(colour="red")), "colour"),
        ("NaN", _bad(lambda b: b["nodes"][0].update(h=float("nan"))), "not a finite"),
        ("Infinity", _bad(lambda b: b["nodes"][0]["p"].__setitem__(0, float("inf"))),
         "not a finite"),
        ("overflow", _bad(lambda b: b["nodes"][0].update(h="@")).replace('"@"', "1e400"),
         "overflows"),
        ("short vector", _bad(lambda b: b["nodes"][0].update(p=[0.0, 1.0])), "nodes.0.p"),
        ("bad node type", _bad(lambda b: b["nodes"][0].update(type="button")), "nodes.0.type"),
        ("unknown edge end", _bad(lambda b: b["edges"][0].update(target=99)), "unknown node 99"),
        ("self loop", _bad(lambda b: b["edges"][0].update(target=b["edges"][0]["source"])),
         "self-loop"),
        ("duplicate node", _bad(lambda b: b["nodes"][1].update(id=0)), "not unique"),
        ("membership", _bad(lambda b: b["nodes"][0].update(regions=[1])), "lists regions"),
        ("unknown region member", _bad(lambda b: b["regions"][0]["nodes"].append(42)),
         "unknown node 42"),
        ("stretch", _bad(lambda b: b["edges"][0].update(stretch=2.0)), "stretch"),
        ("zero rest length", _bad(lambda b: b["edges"][0].update(d_ij=0.0)), "d_ij"),
    ],
)
def test_decode_rejects(why: str, payload: str | bytes, match: str) -> None:
    with pytest.raises(DecodeError, match=match):
        decode(payload)


def test_jacobian_and_status_invariants() -> None:
    jac = dataclasses.replace(EXAMPLES["DeformationJacobian"], feature_nodes=(7, 8, 9))
    with pytest.raises(EncodeError, match="rows"):
        encode(jac)
    body = to_dict(EXAMPLES["DeformationJacobian"])
    body["feature_nodes"] = [7, 8, 9]
    with pytest.raises(DecodeError, match="9 expected"):
        decode(json.dumps(body))
    body = to_dict(EXAMPLES["FoldStatus"])
    body["targets"] = []
    with pytest.raises(DecodeError, match="0 targets for 1 feature nodes"):
        decode(json.dumps(body))
    body = to_dict(EXAMPLES["ExtractionStatus"])
    body["outcome"] = "skipped"  # a graph_seq belongs to an extraction alone
    with pytest.raises(DecodeError, match="graph_seq is 0 for outcome 'skipped'"):
        decode(json.dumps(body))
    body["graph_seq"] = None
    assert decode(json.dumps(body)).outcome == "skipped"


def test_encode_refuses_invalid_objects() -> None:
    g = EXAMPLES["TopoGraph"]
    broken = dataclasses.replace(g, edges=(*g.edges, taut_edge(0, 77, (0, 0, 0), (1, 0, 0))))
    with pytest.raises(EncodeError, match="unknown node 77"):
        encode(broken)
    nan_node = dataclasses.replace(g.nodes[0], h=math.nan)
    with pytest.raises(EncodeError, match="Out of range float"):
        encode(dataclasses.replace(g, nodes=(nan_node, *g.nodes[1:])))


def test_truth_area_ratio_and_source() -> None:
    truth = EXAMPLES["GarmentTruth"]
    assert truth.area_ratio == pytest.approx(1.0)
    body = to_dict(truth)
    body["source"] = "observed"
    with pytest.raises(DecodeError):
        decode(json.dumps(body))


# --- an oracle written independently of msgs_json, for the fuzz tests ----------------------


def _oracle_graph_ok(body: dict[str, Any]) -> bool:
    """Independent statement of what a valid graph is (finite numbers, consistent topology)."""

    def finite(x: Any) -> bool:
        if isinstance(x, bool) or x is None or isinstance(x, str):
            return True
        if isinstance(x, int | float):
            return math.isfinite(x)
        if isinstance(x, list):
            return all(finite(v) for v in x)
        if isinstance(x, dict):
            return all(finite(v) for v in x.values())
        return False

    if not finite(body):
        return False
    nodes, edges, regions = body["nodes"], body["edges"], body["regions"]
    ids = [n["id"] for n in nodes]
    rids = [r["id"] for r in regions]
    if len(set(ids)) != len(ids) or len(set(rids)) != len(rids):
        return False
    for e in edges:
        if e["source"] not in ids or e["target"] not in ids or e["source"] == e["target"]:
            return False
        if e["d_ij"] <= 0 or not math.isclose(e["stretch"], e["length"] / e["d_ij"],
                                              rel_tol=1e-6, abs_tol=1e-9):
            return False
    for n in nodes:
        listed = {r["id"] for r in regions if n["id"] in r["nodes"]}
        if set(n["regions"]) != listed or not n["regions"]:
            return False
    return all(m in ids for r in regions for m in r["nodes"])


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 100) | st.floats(allow_nan=True)
    | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                  max_size=4),
    max_leaves=8,
)


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutated_graphs(draw: st.DrawFn) -> str:
    body = _graph_body()
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(body) if p]
        path = draw(st.sampled_from(paths))
        parent = body
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(["replace", "delete", "perturb"]))
        if action == "delete":
            del parent[path[-1]]
        elif action == "perturb" and isinstance(parent[path[-1]], int | float) and \
                not isinstance(parent[path[-1]], bool):
            parent[path[-1]] = parent[path[-1]] + draw(st.sampled_from([-1, 1, 0.5, 1e9]))
        else:
            parent[path[-1]] = draw(json_values)
    return json.dumps(body)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_graphs())
def test_fuzz_mutated_graphs_raise_only_decode_error_and_never_accept_invalid(text: str) -> None:
    try:
        graph = decode(text)
    except DecodeError:
        return
    assert isinstance(graph, TopoGraph)
    assert _oracle_graph_ok(json.loads(text)), f"accepted an invalid graph: {text}"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200) | json_values.map(json.dumps))
def test_fuzz_arbitrary_payloads_raise_only_decode_error(payload: bytes | str) -> None:
    try:
        decode(payload)
    except DecodeError:
        pass


finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)


@st.composite
def valid_graphs(draw: st.DrawFn) -> TopoGraph:
    n = draw(st.integers(2, 12))
    ids = draw(st.lists(st.integers(0, 10_000), min_size=n, max_size=n, unique=True))
    positions = {i: draw(vec3) for i in ids}
    n_regions = draw(st.integers(1, 3))
    region_nodes: list[list[int]] = [[] for _ in range(n_regions)]
    for k, i in enumerate(ids):
        region_nodes[k % n_regions].append(i)
        extra = draw(st.integers(0, n_regions - 1))
        if extra != k % n_regions:
            region_nodes[extra].append(i)
    regions = tuple(Region(id=r, kind=draw(st.sampled_from(["body", "sleeve"])),
                           layer=draw(st.integers(0, 2)), nodes=tuple(m))
                    for r, m in enumerate(region_nodes) if m)
    member = {i: tuple(r.id for r in regions if i in r.nodes) for i in ids}
    nodes = tuple(GraphNode(id=i, type=draw(st.sampled_from(["vertex", "crease", "sleeve"])),
                            p=positions[i], velocity=draw(vec3), h=draw(finite), p_c=draw(vec3),
                            regions=member[i], pixel=draw(st.none() | st.tuples(finite, finite)),
                            visible=draw(st.booleans()))
                  for i in ids)
    pairs = draw(st.lists(st.sampled_from([(a, b) for a in ids for b in ids if a < b]),
                          unique=True, max_size=10))
    edges = []
    for a, b in pairs:
        e = taut_edge(a, b, positions[a], positions[b])
        d = e.length + draw(st.floats(0.001, 1.0))
        edges.append(dataclasses.replace(e, d_ij=d, stretch=e.length / d))
    return TopoGraph(stamp_ns=draw(st.integers(0, 2**62)), frame_id="table",
                     seq=draw(st.integers(0, 2**40)),
                     source=draw(st.sampled_from(["observed", "corrected", "predicted"])),
                     nodes=nodes, edges=tuple(edges), regions=regions)


@settings(max_examples=150, deadline=None)
@given(valid_graphs())
def test_fuzz_valid_graphs_round_trip(graph: TopoGraph) -> None:
    assert decode(encode(graph)) == graph
    assert _oracle_graph_ok(json.loads(encode(graph)))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_a_bundled_schema_stands_alone_and_judges_as_the_schemas_do(name: str) -> None:
    from msgs_json import bundled_schema

    msg = EXAMPLES[name]
    doc = bundled_schema(msg.SCHEMA)
    assert "common.v1.json" not in json.dumps(doc) and jsonschema_rs.meta.is_valid(doc)
    alone = jsonschema_rs.validator_for(doc)  # no registry: every reference is inside
    body = to_dict(msg)
    assert alone.is_valid(body)
    assert not alone.is_valid({**body, "stamp_ns": -1})
    with pytest.raises(DecodeError, match="unknown schema"):
        bundled_schema("topofold/Nothing")


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_check_judges_the_schema_as_decode_does_without_building(name: str) -> None:
    from msgs_json import check

    msg = EXAMPLES[name]
    text = encode(msg)
    assert check(text) is type(msg)
    body = to_dict(msg)
    for bad in ({**body, "version": 99}, {**body, "stamp_ns": -1}, {**body, "schema": "x"}):
        with pytest.raises(DecodeError):
            check(json.dumps(bad))
    with pytest.raises(DecodeError, match="not valid JSON"):
        check("{")
