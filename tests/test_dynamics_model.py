"""f_forward on hand-made graphs: shapes, the region step, the autograd Jacobian against
finite differences of the model, and a checkpoint that loads with weights_only=True."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from msgs_json import RobotAction
from msgs_json.examples import flat_jacket_graph
from topofold_dynamics.graphs import batch, to_tensors
from topofold_dynamics.model import ForwardModel, ModelConfig, deformation_jacobian


def _graph_and_action():
    g = flat_jacket_graph()
    node = g.nodes[-1].id
    a = RobotAction(stamp_ns=0, frame_id="table", seq=0, p_robot=(0.1, 0.05, 0.04), gripper=1,
                    grasped_node=node)
    return g, a


def test_tensors_and_batches_keep_indices_consistent() -> None:
    g, a = _graph_and_action()
    t = to_tensors(g, a)
    assert t.x.shape == (len(g.nodes), 13) and t.edge_index.shape == (2, 2 * len(g.edges))
    assert int(t.grasped.sum()) == 1 and torch.allclose(t.robot[t.grasped == 1],
                                                        torch.tensor([[0.1, 0.05, 0.04]]))
    b = batch([t, t])
    assert b.num_nodes == 2 * t.num_nodes and b.num_regions == 2 * t.num_regions
    assert int(b.edge_index.max()) < b.num_nodes and int(b.member_node.max()) < b.num_nodes


def test_region_step_changes_the_prediction_and_batching_does_not() -> None:
    torch.manual_seed(0)
    g, a = _graph_and_action()
    t = to_tensors(g, a)
    with_r = ForwardModel(ModelConfig(regions=True))
    without = ForwardModel(ModelConfig(regions=False))
    without.load_state_dict(with_r.state_dict())
    assert not torch.allclose(with_r(t), without(t))
    both = with_r(batch([t, t]))
    assert torch.allclose(both[:t.num_nodes], with_r(t), atol=1e-6)


def test_autograd_jacobian_equals_finite_differences_of_the_model() -> None:
    torch.manual_seed(1)
    g, a = _graph_and_action()
    t = to_tensors(g, a)
    model = ForwardModel(ModelConfig()).double()
    t.x, t.robot, t.edge_attr = t.x.double(), t.robot.double(), t.edge_attr.double()
    rows = [0, 3, 5]
    jac = deformation_jacobian(model, t, rows)
    assert jac.shape == (9, 3)
    k = int(torch.nonzero(t.grasped)[0])
    num = torch.zeros(9, 3, dtype=torch.float64)
    for axis in range(3):
        for sign in (1.0, -1.0):
            robot = t.robot.clone()
            robot[k, axis] += sign * 1e-6
            num[:, axis] += sign * model(t, robot)[rows].reshape(-1) / 2e-6
    assert torch.allclose(jac, num, atol=1e-7)


def test_checkpoint_round_trip_with_weights_only(tmp_path) -> None:
    model = ForwardModel(ModelConfig(steps=2))
    model.set_normalisation({"dp": (torch.full((3,), 0.1), torch.full((3,), 0.01))})
    path = tmp_path / "m.pt"
    torch.save({"state_dict": model.state_dict(), "model_config": model.cfg.as_dict()}, path)
    ckpt = torch.load(path, weights_only=True)
    again = ForwardModel(ModelConfig(**ckpt["model_config"]))
    again.load_state_dict(ckpt["state_dict"])
    g, a = _graph_and_action()
    t = to_tensors(g, a)
    assert torch.allclose(again(t), model(t)) and float(again.dp_scale[0]) == np.float32(0.01)


def test_renumbering_the_nodes_permutes_the_prediction() -> None:
    """The same garment with its nodes listed in another order (ids kept): every node gets the
    same prediction (the model is permutation-equivariant), and the Jacobian rows follow."""
    import dataclasses

    torch.manual_seed(2)
    g, a = _graph_and_action()
    rng = np.random.default_rng(0)
    order = rng.permutation(len(g.nodes))
    shuffled = dataclasses.replace(g, nodes=tuple(g.nodes[i] for i in order))
    model = ForwardModel(ModelConfig()).double()
    t, s = to_tensors(g, a), to_tensors(shuffled, a)
    for x in (t, s):
        x.x, x.robot, x.edge_attr = x.x.double(), x.robot.double(), x.edge_attr.double()
    assert [s.node_ids[k] for k in range(len(order))] == [t.node_ids[i] for i in order]
    p_t, p_s = model(t), model(s)
    assert torch.allclose(p_s, p_t[torch.as_tensor(order)], atol=1e-10)
    _, j_t = model.predict_with_jacobian(t, list(range(len(order))))
    _, j_s = model.predict_with_jacobian(s, list(range(len(order))))
    rows = torch.as_tensor(np.stack([3 * order + c for c in range(3)], axis=1).reshape(-1))
    assert torch.allclose(j_s, j_t[rows], atol=1e-10)


def test_moving_a_node_to_another_region_changes_the_prediction() -> None:
    """Region membership is an input: the same positions and edges with one node moved from
    its region to another give another prediction (and without the region step, the same)."""
    import dataclasses

    torch.manual_seed(3)
    g, a = _graph_and_action()
    first, second = g.regions[0], g.regions[1]
    node = next(n for n in first.nodes if n not in second.nodes)
    regions = list(g.regions)
    regions[0] = dataclasses.replace(first, nodes=tuple(n for n in first.nodes if n != node))
    regions[1] = dataclasses.replace(second, nodes=(*second.nodes, node))
    moved = dataclasses.replace(g, regions=tuple(regions))
    with_r = ForwardModel(ModelConfig(regions=True))
    without = ForwardModel(ModelConfig(regions=False))
    t, m = to_tensors(g, a), to_tensors(moved, a)
    m.x[:, 10:13] = t.x[:, 10:13]  # the same region-centre features: only membership differs
    assert not torch.allclose(with_r(t), with_r(m), atol=1e-6)
    assert torch.allclose(without(t), without(m), atol=1e-6)


def test_the_sim_jacobian_agreement_reads_direction_gain_and_only_moving_nodes() -> None:
    """``column_agreement``: twice the sim's response is the same direction at gain 2 and
    relative error 1; the opposite sign reads cosine -1; a node the grasp does not move is left
    out (here it would spoil the cosines); nothing moving gives no probe."""
    from topofold_dynamics.evaluate import column_agreement

    rng = np.random.default_rng(0)
    sim = np.vstack([rng.normal(size=(6, 3)), np.zeros((3, 3))])  # 3 nodes, the last still
    model = 2.0 * sim
    model[6:] = rng.normal(size=(3, 3))  # the still node: anything
    twice = column_agreement(model, sim)
    assert twice["nodes"] == 2
    assert [twice[k] for k in ("cos_x", "cos_y", "cos_z")] == pytest.approx([1.0] * 3)
    assert (twice["gain"], twice["rel_error"]) == (pytest.approx(2.0), pytest.approx(1.0))
    opposite = column_agreement(-sim, sim)
    assert [opposite[k] for k in ("cos_x", "cos_y", "cos_z")] == pytest.approx([-1.0] * 3)
    assert column_agreement(model, np.zeros((9, 3))) is None
