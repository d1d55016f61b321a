"""f_forward on hand-made graphs: shapes, the region step, the autograd Jacobian against
finite differences of the model, and a checkpoint that loads with weights_only=True."""

from __future__ import annotations

import numpy as np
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
