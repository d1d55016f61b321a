"""The dynamics cores on hand-made graphs: permutation invariance, the batched-tangent Jacobian
against autograd and finite differences, f_feedback's shapes and symmetry, the fast tensor path
equal to the message path, and the per-frame pipeline (outputs valid, Jacobian only while
grasping, inconsistent inputs and NaNs refused with reasons)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from msgs_json import NodeTrack, NodeTracks, RobotAction
from msgs_json.examples import flat_jacket_graph
from topofold_dynamics.bench import synthetic_graph
from topofold_dynamics.graphs import to_tensors
from topofold_dynamics.model import FeedbackModel, ForwardModel, ModelConfig, deformation_jacobian
from topofold_dynamics.observe import ObservationHistory, Topology, graph_from_estimates
from topofold_dynamics.pipeline import (
    DynamicsPipeline,
    InputError,
    ModelError,
    forward_tensors,
)


def _action(node: int, p=(0.1, 0.05, 0.04), gripper: int = 1) -> RobotAction:
    return RobotAction(stamp_ns=0, frame_id="table", seq=0, p_robot=p, gripper=gripper,
                       grasped_node=node)


def _model(seed: int = 0, **kw) -> ForwardModel:
    torch.manual_seed(seed)
    return ForwardModel(ModelConfig(**kw)).eval()


def test_renumbering_nodes_permutes_the_prediction() -> None:
    g = flat_jacket_graph()
    a = _action(g.nodes[-1].id)
    model = _model()
    rng = np.random.default_rng(0)
    order = rng.permutation(len(g.nodes))
    shuffled = dataclasses.replace(g, nodes=tuple(g.nodes[k] for k in order),
                                   edges=tuple(g.edges[k] for k in
                                               rng.permutation(len(g.edges))))
    with torch.no_grad():
        p = dict(zip([n.id for n in g.nodes], model(to_tensors(g, a)).numpy(), strict=True))
        q = dict(zip([n.id for n in shuffled.nodes], model(to_tensors(shuffled, a)).numpy(),
                     strict=True))
    for nid in p:
        assert np.allclose(p[nid], q[nid], atol=1e-5)


@pytest.mark.parametrize("options", [{}, {"relative": True},
                                     {"relative": True, "gripper_offsets": True},
                                     {"global_region": True}, {"garment_shift": True}])
def test_batched_tangent_jacobian_equals_autograd_and_finite_differences(options) -> None:
    g = flat_jacket_graph()
    t = to_tensors(g, _action(g.nodes[-1].id))
    model = _model(1, steps=4, **options).double()
    t.x, t.robot, t.edge_attr = t.x.double(), t.robot.double(), t.edge_attr.double()
    rows = [0, 2, 5, 7, len(g.nodes) - 1]  # the grasped node's own row too
    pred, jac = model.predict_with_jacobian(t, rows)
    with torch.no_grad():
        assert torch.allclose(pred, model(t), atol=1e-12)
    assert torch.allclose(jac, deformation_jacobian(model, t, rows), atol=1e-12)
    k = int(torch.nonzero(t.grasped)[0])
    num = torch.zeros_like(jac)
    with torch.no_grad():
        for axis in range(3):
            robot = t.robot.clone()
            robot[k, axis] += 1e-6
            up = model(t, robot)[rows].reshape(-1)
            robot[k, axis] -= 2e-6
            num[:, axis] = (up - model(t, robot)[rows].reshape(-1)) / 2e-6
    assert torch.allclose(jac, num, atol=1e-7)
    assert float(jac.abs().max()) > 1e-4  # the grasp moves something
    with pytest.raises(ValueError, match="exactly one grasped node"):
        model.predict_with_jacobian(to_tensors(g, None), rows)


def test_the_global_region_carries_the_grasp_across_the_whole_garment() -> None:
    """With one processor step the grasp on the left cuff (node 11) reaches only its sleeve
    (its region and its neighbour): the body's and the other sleeve's J_f rows are zero. The
    whole-garment region carries it to every node in that one step; it is one more region per
    graph of a batch, after the graphs' own."""
    from topofold_dynamics.graphs import batch, with_global_region

    g = flat_jacket_graph()
    t = to_tensors(g, _action(11))
    rows = list(range(12))
    far = slice(0, 3 * 9)  # nodes 0..8
    _, local = _model(2, steps=1).predict_with_jacobian(t, rows)
    assert float(local[far].abs().max()) == 0.0 and float(local[27:].abs().max()) > 1e-4
    _, whole = _model(2, steps=1, global_region=True).predict_with_jacobian(t, rows)
    per_node = whole.reshape(12, 3, 3).abs().amax(dim=(1, 2))
    assert bool((per_node > 1e-6).all())
    two = with_global_region(batch([t, t]))
    assert two.num_regions == 2 * 3 + 2
    assert sorted(two.member_node[two.member_region == 6].tolist()) == list(range(12))
    assert sorted(two.member_node[two.member_region == 7].tolist()) == list(range(12, 24))


def test_the_garment_shift_moves_every_node_of_a_garment_alike() -> None:
    """With the per-node decoder silenced, what is left of the displacement is the garment
    shift: one vector for all nodes of a garment, another for the other garment of a batch
    (decoded from each one's mean latent); and a model without velocities ignores them."""
    from topofold_dynamics.graphs import batch

    g = flat_jacket_graph()
    a, b = to_tensors(g, _action(11)), to_tensors(g, _action(3, p=(0.0, -0.1, 0.08)))
    model = _model(3, garment_shift=True)
    last = model.decoder[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        two = batch([a, b])
        step = model(two) - two.positions()
        assert torch.allclose(model.predict(two), model(two), atol=1e-6)
    first, second = step[:12], step[12:]
    assert torch.allclose(first, first[:1].expand(12, 3), atol=1e-7)
    assert torch.allclose(second, second[:1].expand(12, 3), atol=1e-7)
    assert float((first[0] - second[0]).norm()) > 1e-5
    still = _model(3, velocity=False)
    moving = to_tensors(g, _action(11))
    moving.x[:, 3:6] += 0.2
    with torch.no_grad():
        assert torch.equal(still(moving), still(a))
        assert not torch.allclose(_model(3)(moving), _model(3)(a))


def test_the_relative_frame_predicts_the_same_motion_anywhere_on_the_table() -> None:
    """ModelConfig.relative: the graph and the gripper slid across the table move the same
    way (the displacement is unchanged), while the default frame's prediction changes; the
    height is still seen."""
    g = flat_jacket_graph()
    t = to_tensors(g, _action(g.nodes[-1].id), _action(g.nodes[-1].id, p=(0.09, 0.05, 0.04)))

    def moved(shift):
        s = dataclasses.replace(t, x=t.x.clone(), robot=t.robot.clone(),
                                robot_prev=t.robot_prev.clone())
        for x in (s.x[:, 0:3], s.x[:, 10:13]):
            x += torch.tensor(shift)
        on = s.grasped == 1
        s.robot[on] += torch.tensor(shift)
        s.robot_prev[on] += torch.tensor(shift)
        return s

    for relative in (True, False):
        model = _model(7, relative=relative)
        with torch.no_grad():
            here = model(t) - t.positions()
            slid = moved([0.13, -0.21, 0.0])
            there = model(slid) - slid.positions()
            lifted = moved([0.0, 0.0, 0.05])
            up = model(lifted) - lifted.positions()
        assert torch.allclose(here, there, atol=1e-6) == relative
        assert not torch.allclose(here, up, atol=1e-6)


def test_the_relative_frames_statistics_are_of_the_inputs_it_sees() -> None:
    """train.normalisation with a relative model: the dropped x, y (of the nodes and the robot)
    are constant, so they enter as 0; the edges' statistics cover p_j - p_i too; the gripper
    offsets get their own."""
    from topofold_dynamics.train import normalisation

    g = flat_jacket_graph()
    samples = []
    for k, shift in enumerate((0.0, 0.1, -0.2)):
        t = to_tensors(g, _action(g.nodes[-1].id, p=(0.1 + shift, 0.05 * k, 0.04 + 0.01 * k)))
        t.x[:, 0:2] += shift
        t.x[:, 10:12] += shift
        samples.append((t, t.positions() + 0.001 * k))
    plain = normalisation("forward", samples)
    model = _model(0, relative=True, gripper_offsets=True)
    stats = normalisation("forward", samples, model)
    assert float(plain["x"][1][0]) > 0.05 and torch.allclose(stats["x"][1][0:2],
                                                             torch.zeros(2))
    assert stats["e"][0].shape == (11,) and plain["e"][0].shape == (8,)
    assert "robot_all" in stats and "robot_all" not in plain
    model.set_normalisation(stats)
    with torch.no_grad():
        node, _ = model._stack(samples[1][0], samples[1][0].robot, tangents=False)
    assert torch.isfinite(node).all() and float(node[0, :, 0:2].abs().max()) == 0.0


def test_a_pinned_node_moves_with_the_gripper_and_its_jacobian_is_the_identity() -> None:
    """ModelConfig.pin_m: the grasped node within pin_m of the gripper at t takes the gripper's
    step exactly (its J_f rows the identity, equal to autograd and finite differences); one
    farther off, and every node of a model without the pin, comes from the decoder."""
    g = flat_jacket_graph()
    node = g.nodes[-1]
    at = np.asarray(node.p) + [0.004, 0.0, 0.006]  # the gripper 7 mm off the node at t
    t = to_tensors(g, _action(node.id, p=tuple(at + [0.01, -0.02, 0.015])),
                   _action(node.id, p=tuple(at)))
    t.x, t.robot, t.edge_attr = t.x.double(), t.robot.double(), t.edge_attr.double()
    t.robot_prev = t.robot_prev.double()
    k = len(g.nodes) - 1
    pinned = _model(3, pin_m=0.01).double()
    free = _model(3).double()
    with torch.no_grad():
        step = (pinned(t) - t.positions())[k]
        assert torch.allclose(step, torch.tensor([0.01, -0.02, 0.015], dtype=torch.float64))
        assert not torch.allclose((free(t) - t.positions())[k], step, atol=1e-4)
        assert torch.allclose(pinned(t)[:k], free(t)[:k])  # the rest: the same decoder
        assert torch.allclose(pinned.predict(t), pinned(t), atol=1e-9)
    rows = [0, 3, k]
    pred, jac = pinned.predict_with_jacobian(t, rows)
    assert torch.allclose(jac[6:9], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(jac, deformation_jacobian(pinned, t, rows), atol=1e-12)
    far = _model(3, pin_m=0.005).double()  # 7 mm off: not held by a 5 mm pin
    with torch.no_grad():
        assert torch.allclose(far(t), free(t))


def test_feedback_outputs_one_answer_per_edge_and_use_the_history() -> None:
    g = synthetic_graph(16)
    topo = Topology.of(g)
    hist = ObservationHistory(topo, history=3)
    pos = np.array([n.p for n in g.nodes])
    hist.push(pos, np.ones(16, bool))
    vis = np.ones(16, bool)
    vis[3] = False
    hist.push(pos + [0.01, 0, 0], vis)
    assert np.allclose(hist.current[3], pos[3])  # an occluded node keeps its last estimate
    assert hist.age[3] == 1 and hist.age[0] == 0
    torch.manual_seed(0)
    model = FeedbackModel(ModelConfig(history=3)).eval()
    o = hist.tensors(_action(15))
    with torch.no_grad():
        p, d, pij = model(o)
    assert p.shape == (16, 3) and d.shape == (2 * len(g.edges),) and pij.shape == d.shape + (3,)
    assert torch.allclose(d[0::2], d[1::2]) and torch.allclose(pij[0::2], pij[1::2])
    hist.push(pos + [0.03, 0, 0], np.ones(16, bool))
    with torch.no_grad():
        assert not torch.allclose(model(hist.tensors(_action(15)))[0], p)


def test_fast_tensor_path_equals_the_message_path() -> None:
    g = synthetic_graph(32, seed=2)
    topo = Topology.of(g)
    rng = np.random.default_rng(1)
    pos = np.array([n.p for n in g.nodes]) + rng.normal(0, 0.01, (32, 3))
    prev = pos - rng.normal(0, 0.002, (32, 3))
    d = np.array([e.length for e in g.edges]) * 1.1
    i, j = topo.edges.T
    pij = (pos[i] + pos[j]) / 2 + rng.normal(0, 0.01, (len(d), 3))
    a = _action(31)
    fast = forward_tensors(topo, pos, prev, d, pij, a)
    slow = to_tensors(graph_from_estimates(topo, pos, prev, d, pij, "corrected", 0, 0), a)
    assert torch.allclose(fast.x, slow.x, atol=1e-5)
    assert torch.equal(fast.edge_index, slow.edge_index)
    assert torch.allclose(fast.edge_attr, slow.edge_attr, atol=1e-5)
    assert torch.equal(fast.grasped, slow.grasped) and torch.allclose(fast.robot, slow.robot)


def test_compiled_pass_equals_the_torch_modules() -> None:
    """The numba pass (topofold_dynamics.compiled) the node and the evaluation run gives the
    torch modules' numbers: f_forward with and without the region step, on one graph and on a
    batch, with and without tangents, and f_feedback."""
    from topofold_dynamics.graphs import batch

    g = synthetic_graph(24, seed=3)
    t = to_tensors(g, _action(g.nodes[-1].id))
    rows = [0, 4, 9, 23]
    for options in ({}, {"regions": False}, {"relative": True, "gripper_offsets": True},
                    {"global_region": True}, {"garment_shift": True, "pin_m": 0.05}):
        model = _model(4, **options)
        with torch.no_grad():
            assert torch.allclose(model.predict(t), model(t), atol=1e-6)
            two = batch([t, t])
            assert torch.allclose(model.predict(two), model(two), atol=1e-6)
        pred, jac = model.predict_with_jacobian(t, rows)
        pred_t, jac_t = model.predict_with_jacobian(t, rows, compiled=False)
        assert torch.allclose(pred, pred_t, atol=1e-6) and torch.allclose(jac, jac_t, atol=1e-5)
        assert float(jac.abs().max()) > 1e-4
    topo = Topology.of(g)
    hist = ObservationHistory(topo, history=3)
    pos = np.array([n.p for n in g.nodes])
    vis = np.ones(24, bool)
    vis[[2, 7]] = False
    hist.push(pos, np.ones(24, bool))
    hist.push(pos + [0.01, 0.0, 0.0], vis)
    torch.manual_seed(5)
    fb = FeedbackModel(ModelConfig(history=3)).eval()
    o = hist.tensors(_action(g.nodes[-1].id))
    with torch.no_grad():
        for fast, slow in zip(fb.infer(o), fb(o), strict=True):
            assert fast.shape == slow.shape and torch.allclose(fast, slow, atol=1e-6)


def _random_normalisation(model: torch.nn.Module, seed: int) -> None:
    """Random means and scales in every statistics buffer, one feature held constant."""
    gen = torch.Generator().manual_seed(seed)
    stats = {}
    for name, buf in model.named_buffers():
        if name.endswith("_mean"):
            key = name[:-5]
            scale = 0.5 + torch.rand(buf.shape, generator=gen)
            scale[0] = 1e-9  # a feature the training set held constant
            stats[key] = (torch.randn(buf.shape, generator=gen), scale)
    model.set_normalisation(stats)


@pytest.mark.parametrize("options", [{}, {"velocity": False}])
def test_numpy_inputs_of_the_compiled_pass_equal_the_torch_stack(options) -> None:
    """The compiled pass's inputs, made in numpy (``_input_rows``), are ``_stack``'s to the
    bit: the primal rows, the grasped node's tangent rows (every other tangent row of the
    torch stack zero), the edge rows (their tangents zero), with a gripper step."""
    from topofold_dynamics.compiled import CompiledCore

    g = synthetic_graph(24, seed=4)
    grasp = g.nodes[9].id
    t = to_tensors(g, _action(grasp, p=(0.12, 0.03, 0.05)),
                   previous=_action(grasp, p=(0.11, 0.035, 0.04)))
    model = _model(3, **options)
    _random_normalisation(model, 8)
    cc = CompiledCore.for_module(model, model.core, (model.decoder,))
    node, edge, rows = model._input_rows(t, cc, tangents=True)
    with torch.no_grad():
        want_node, want_edge = (x.numpy() for x in model._stack(t, t.robot, tangents=True))
    assert list(rows) == [9]
    assert np.array_equal(node[:24], want_node[0])
    assert np.array_equal(node[24:], want_node[1:, 9])
    assert not want_node[1:, [k for k in range(24) if k != 9]].any()
    assert np.array_equal(edge, want_edge[0]) and not want_edge[1:].any()
    assert np.abs(node[24:]).max() > 0.5  # the tangents are there, not zeros


def test_sparse_tangents_through_the_compiled_core_equal_the_full_stack() -> None:
    """Only the grasped node's tangent rows and no edge tangents enter the compiled encoders;
    the latents equal those of the whole [4, N, ·] stack (zeros included) to float32
    rounding, and a tangent is nonzero beyond the grasped node after the processor."""
    from topofold_dynamics.compiled import CompiledCore, by_tangent

    g = synthetic_graph(32, seed=6)
    t = to_tensors(g, _action(g.nodes[30].id))
    model = _model(2)
    _random_normalisation(model, 3)
    cc = CompiledCore.for_module(model, model.core, (model.decoder,))
    node, edge, rows = model._input_rows(t, cc, tangents=True)
    h, e = cc.run(node, edge, t, stack=4, node_tan_rows=rows, edge_tangents=False)
    with torch.no_grad():
        full_node, full_edge = model._stack(t, t.robot, tangents=True)
    h_full, e_full = cc.run(full_node, full_edge, t)
    assert h.shape == (32 * 4, model.cfg.latent) and e.shape == e_full.shape
    assert np.allclose(h, h_full, atol=1e-5) and np.allclose(e, e_full, atol=1e-5)
    tangents = by_tangent(h, 4)[1:]
    assert (np.abs(tangents).max(axis=(0, 2)) > 1e-6).sum() > 1


def test_compiled_pass_follows_a_training_step() -> None:
    """The compiled snapshot of the weights is rebuilt when a parameter changes."""
    g = synthetic_graph(16)
    t = to_tensors(g, _action(g.nodes[-1].id))
    model = _model(6)
    before = model.predict(t)
    opt = torch.optim.SGD(model.parameters(), lr=0.5)
    model(t).pow(2).sum().backward()
    opt.step()
    with torch.no_grad():
        assert not torch.allclose(model.predict(t), before, atol=1e-6)
        assert torch.allclose(model.predict(t), model(t), atol=1e-6)


def test_topology_region_centres_equal_the_graph_features() -> None:
    """The per-topology matrix gives graphs.region_centres, a node in no region included."""
    from topofold_dynamics.graphs import region_centres

    g = synthetic_graph(16, seed=1)
    topo = Topology.of(g)
    keep = topo.member_node != 5  # node 5 left out of every region
    topo = dataclasses.replace(topo, member_node=topo.member_node[keep],
                               member_region=topo.member_region[keep])
    pos = np.random.default_rng(2).normal(0.0, 0.2, (16, 3))
    want = region_centres(pos, topo.member_node, topo.member_region, len(topo.region_ids))
    assert np.allclose(topo.region_centres(pos), want, atol=1e-12)
    assert np.allclose(topo.region_centres(pos)[5], pos[5])


def _tracks(g, seq: int, graph_seq: int = 0, shift=(0.0, 0.0, 0.0), hidden=()) -> NodeTracks:
    return NodeTracks(stamp_ns=seq, frame_id="table", seq=seq, graph_seq=graph_seq, tracks=tuple(
        NodeTrack(node_id=n.id, pixel=(0.0, 0.0), p=tuple(np.add(n.p, shift)),
                  visible=n.id not in hidden, confidence=1.0) for n in g.nodes))


def test_pipeline_publishes_valid_graphs_and_a_jacobian_only_while_grasping() -> None:
    g = synthetic_graph(16)
    torch.manual_seed(0)
    pipe = DynamicsPipeline(ForwardModel().eval(), FeedbackModel().eval())
    with pytest.raises(InputError, match="no observed graph"):
        pipe.frame(None, 0)
    pipe.on_observed(g)
    out = pipe.frame(_tracks(g, 1), 1)
    assert out.jacobian is None  # the gripper holds nothing
    assert not out.corrected.invariant_errors() and not out.predicted.invariant_errors()
    assert out.corrected.source == "corrected" and out.predicted.source == "predicted"
    pipe.on_action(_action(15, p=tuple(g.nodes[-1].p)))
    out = pipe.frame(_tracks(g, 2, shift=(0.001, 0, 0), hidden=(3,)), 2)
    assert out.jacobian is not None and out.jacobian.grasp_node == 15
    assert len(out.jacobian.jacobian) == 3 * 16 and np.isfinite(out.jacobian.jacobian).all()
    assert not out.corrected.node(3).visible
    with pytest.raises(InputError, match="graph seq 7"):
        pipe.frame(_tracks(g, 3, graph_seq=7), 3)
    bad = dataclasses.replace(_tracks(g, 4), tracks=(NodeTrack(
        node_id=99, pixel=(0.0, 0.0), p=(0.0, 0.0, 0.0), visible=True, confidence=1.0),))
    with pytest.raises(InputError, match="node 99"):
        pipe.frame(bad, 4)
    with pytest.raises(InputError, match="non-finite"):
        pipe.on_action(_action(15, p=(float("nan"), 0.0, 0.0)))


def test_a_nan_from_the_model_is_refused() -> None:
    g = synthetic_graph(16)
    model = ForwardModel().eval()
    with torch.no_grad():
        model.decoder[-1].bias.fill_(float("nan"))
    pipe = DynamicsPipeline(model, None)
    pipe.on_observed(g)
    with pytest.raises(ModelError, match="non-finite"):
        pipe.frame(_tracks(g, 1), 1)


def test_a_re_extraction_of_the_same_topology_takes_the_tracks_of_its_seq() -> None:
    """The extractor found the same graph again (same nodes, edges, regions) with a new seq
    and the tracker re-seeded on it: the tracks of the new seq are taken, the old refused
    (a stale seq here held the arm for ever, seed 5)."""
    g = synthetic_graph(16)
    pipe = DynamicsPipeline(ForwardModel().eval(), FeedbackModel().eval())
    pipe.on_observed(g)
    again = dataclasses.replace(g, seq=g.seq + 5)
    assert pipe.same_topology(again)
    pipe.on_graph_frame(again)
    pipe.frame(_tracks(g, 2, graph_seq=again.seq), 2)
    with pytest.raises(InputError, match=f"graph seq {g.seq}"):
        pipe.frame(_tracks(g, 3, graph_seq=g.seq), 3)


def test_tracks_that_come_before_their_graph_are_held_until_it_comes() -> None:
    """Free-running, the tracker's tracks of a new extraction can reach the node before the
    extraction does: they are held, handed back in stamp order once the graph of their seq
    is in, and let go when their graph never came or when too many wait."""
    from topofold_dynamics.pipeline import EarlyTracks

    g = synthetic_graph(16)
    early = EarlyTracks(max_frames=4)
    assert early.early(_tracks(g, 1, graph_seq=0), None)  # before any graph
    assert early.early(_tracks(g, 1, graph_seq=3), 2)
    assert not early.early(_tracks(g, 1, graph_seq=2), 2)
    assert not early.early(_tracks(g, 1, graph_seq=1), 2)  # older: refused by the pipeline
    for stamp, seq in ((12, 3), (11, 3), (13, 4), (9, 3)):
        assert early.hold(_tracks(g, stamp, graph_seq=seq)) is None
    ready, gone = early.release(3, after_ns=10)
    assert [t.stamp_ns for t in ready] == [11, 12] and gone == 1  # 9 is before the graph
    assert len(early) == 1  # seq 4's stays for its graph
    ready, gone = early.release(5, after_ns=0)  # seq 4 never came: let go
    assert ready == [] and gone == 1 and len(early) == 0
    for stamp in range(6):
        let_go = early.hold(_tracks(g, stamp, graph_seq=7))
        assert (let_go is None) == (stamp < 4)
    assert let_go.stamp_ns == 1 and len(early) == 4
    # The pipeline takes the held tracks once their graph is in.
    pipe = DynamicsPipeline(ForwardModel().eval(), FeedbackModel().eval())
    pipe.on_observed(dataclasses.replace(g, seq=7, stamp_ns=1))
    ready, _ = early.release(7, after_ns=1)
    results = [pipe.frame(t, t.stamp_ns) for t in ready]
    assert [r.corrected.stamp_ns for r in results] == [2, 3, 4, 5]
