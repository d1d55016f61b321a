"""The fold dataset generator on one short seeded episode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from msgs_json import GarmentTruth, RobotAction, decode
from topofold_dynamics.data import generate, read_episode, split_of


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("folds")
    return out, generate(out, episodes=1, seed=3, workers=1, max_folds=1, progress=False)


def _its_episode_in_train_and_val(dataset) -> Path:
    """The one-episode dataset's folder, its card rewritten so that the episode is both the
    train and the val split (whichever split it was drawn into)."""
    data, card = dataset
    split = next(k for k, v in card["splits"].items() if v)
    c = json.loads((data / "card.json").read_text())
    c["splits"] = {"train": c["splits"][split], "val": c["splits"][split], "test": []}
    (data / "card.json").write_text(json.dumps(c))
    return data


def test_one_episode_records_graphs_and_actions_at_the_control_rate(dataset) -> None:
    tmp_path, card = dataset
    assert card["episodes"] == 1 and card["transitions"] > 100
    files = sorted((tmp_path / "episodes").glob("*.jsonl.gz"))
    assert len(files) == 1
    ticks = read_episode(files[0])
    assert len(ticks) == card["transitions"] + 1
    graphs = [decode(json.dumps(t["graph"])) for t in ticks]
    actions = [decode(json.dumps(t["action"])) for t in ticks]
    assert all(isinstance(g, GarmentTruth) for g in graphs)
    assert all(isinstance(a, RobotAction) for a in actions)
    stamps = np.array([g.stamp_ns for g in graphs])
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=2)  # every control tick
    closed = [a for a in actions if a.gripper == 1]
    assert closed and all(a.grasped_node is not None for a in closed)
    # The grasped node moves with the gripper while it is held.
    g0 = {n.id: n for n in graphs[0].nodes}
    moved = [np.linalg.norm(np.subtract({n.id: n for n in g.nodes}[a.grasped_node].p,
                                        g0[a.grasped_node].p))
             for g, a in zip(graphs, actions, strict=True) if a.gripper]
    assert max(moved) > 0.05
    text = (tmp_path / "CARD.md").read_text()
    assert text.startswith("# Fold dataset card")
    # which draw and which machine: two draws agree exactly when their digests do
    assert len(card["episodes_digest"]) == 16 and card["episodes_digest"] in text
    assert card["machine"]["openblas_core"] and card["machine"]["openblas_core"] in text


def test_wide_jackets_are_held_out_for_test() -> None:
    assert split_of(1, 0.339) == "test"
    splits = {split_of(s, 0.28) for s in range(200)}
    assert splits == {"train", "val", "test"}


def test_training_lowers_the_loss_and_the_model_beats_zero_motion(dataset, tmp_path) -> None:
    """A tiny seeded training run on the episode (its split is train): the checkpoint loads
    with weights_only=True and its one-step error is below the zero-motion baseline's."""
    from topofold_dynamics.evaluate import evaluate
    from topofold_dynamics.model import ModelConfig
    from topofold_dynamics.train import TrainConfig, train

    data, card = dataset
    split = next(k for k, v in card["splits"].items() if v)
    card_path = data / "card.json"
    c = json.loads(card_path.read_text())
    c["splits"] = {"train": c["splits"][split], "val": c["splits"][split], "test": []}
    card_path.write_text(json.dumps(c))
    result = train(data, tmp_path / "m.pt", ModelConfig(steps=2),
                   TrainConfig(epochs=6, batch_size=32, max_samples_per_split=400),
                   progress=False)
    history = __import__("torch").load(tmp_path / "m.pt", weights_only=True)["history"]
    assert history[-1][0] < history[0][0]
    tables = evaluate(data, {"f": tmp_path / "m.pt"}, "train", 1, (),
                      progress=False).as_json()["tables"]
    one_step = next(v for k, v in tables.items() if k.startswith("one-step"))
    rows = {r["model"]: r for r in one_step}
    assert rows["f"]["rmse_mm"] < rows["zero motion"]["rmse_mm"]
    assert (tmp_path / "m.curve.png").exists() and 100 < result["train_samples"] <= 400


def test_committed_weights_meet_a_floor_on_a_fresh_episode(dataset) -> None:
    """The committed f_forward, its ablation and f_feedback on the freshly generated episode
    (seed 300000, in no dataset the weights saw): floors well under the eval's figures (README),
    so a broken checkpoint, feature or normalisation fails here."""
    from topofold_dynamics.cli import MODELS, WEIGHTS_DIR
    from topofold_dynamics.evaluate import evaluate

    data, _ = dataset
    card = json.loads((data / "card.json").read_text())
    split = next(k for k, v in card["splits"].items() if v)
    models = {name: WEIGHTS_DIR / f"{name}.pt" for name in MODELS}
    tables = evaluate(data, models, split, 1, (), progress=False).as_json()["tables"]
    one = {r["model"]: r for r in next(v for k, v in tables.items() if k.startswith("one-step"))}
    for name in ("forward", "forward_no_regions"):
        assert one[name]["rmse_mm"] < 0.8 * one["zero motion"]["rmse_mm"], one
    roll = {r["model"]: r for r in next(v for k, v in tables.items()
                                        if k.startswith("open-loop"))}
    assert np.isfinite(roll["forward"]["mean_error_mm"])
    # Open loop over the whole fold the model is no better than zero motion yet (README): the
    # floor only says a rollout stays bounded, near that baseline.
    assert roll["forward"]["mean_error_mm"] < 1.5 * roll["zero motion"]["mean_error_mm"], roll
    corr = {r["quantity"]: r for r in next(v for k, v in tables.items()
                                           if k.startswith("corrective"))}
    occluded = corr["occluded node position"]
    assert occluded["after_mm"] < occluded["before_mm"], corr
    jac = next(v for k, v in tables.items() if k.startswith("Jacobian of"))[0]
    # Finite differences of 1e-6 m can straddle a ReLU's kink on one of 20 graphs (seen:
    # 8e-4); the exact comparison is test_autograd_jacobian_equals_finite_differences_of_the_model.
    assert jac["max_abs_vs_autograd"] < 1e-6 and jac["max_abs_vs_finite_diff"] < 1e-2, jac


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_selecting_on_the_validation_rollout_keeps_its_best_epoch(dataset, tmp_path, ema
                                                                  ) -> None:
    """``select="rollout"``: every epoch's open-loop rollout error over the validation folds
    is recorded, the kept weights are those of the lowest, and they give that error again
    (with ``ema``: the averaged weights are the ones judged and kept)."""
    import torch

    from topofold_dynamics.model import ModelConfig
    from topofold_dynamics.train import (
        TrainConfig,
        load_episodes,
        load_model,
        rollout_error_mm,
        train,
    )

    data = _its_episode_in_train_and_val(dataset)
    result = train(data, tmp_path / "m.pt", ModelConfig(steps=1),
                   TrainConfig(epochs=3, patience=3, max_samples_per_split=200,
                               select="rollout", ema=ema), progress=False)
    ckpt = torch.load(tmp_path / "m.pt", weights_only=True)
    assert len(ckpt["val_rollout_mm"]) == 3 and result["select"] == "rollout"
    assert result["best_val"] == pytest.approx(min(ckpt["val_rollout_mm"]))
    again = rollout_error_mm(load_model(tmp_path / "m.pt"), list(load_episodes(data, "val")))
    assert again == pytest.approx(result["best_val"], rel=1e-5)
    with pytest.raises(ValueError, match="'rollout' for f_forward"):
        train(data, tmp_path / "f.pt", ModelConfig(), TrainConfig(select="rollout"),
              progress=False, kind="feedback")


def test_the_moving_average_is_what_is_kept(dataset, tmp_path) -> None:
    """With a decay so slow that the average hardly leaves the initial weights, the kept
    weights are the seeded initial ones (to float precision), while plain training moves
    them: the checkpoint holds the average, not the trained weights."""
    import torch

    from topofold_dynamics.model import ForwardModel, ModelConfig
    from topofold_dynamics.train import TrainConfig, train

    data = _its_episode_in_train_and_val(dataset)
    cfg = ModelConfig(steps=1)
    torch.manual_seed(0)  # train's seed, then the model is built first
    initial = dict(ForwardModel(cfg).named_parameters())

    def kept(ema: float) -> dict:
        train(data, tmp_path / f"m{ema}.pt", cfg,
              TrainConfig(epochs=1, max_samples_per_split=200, ema=ema), progress=False)
        state = torch.load(tmp_path / f"m{ema}.pt", weights_only=True)["state_dict"]
        return {k: state[k] for k in initial}

    def moved(state: dict) -> float:
        return max(float((state[k] - p).abs().max()) for k, p in initial.items())

    assert moved(kept(0.0)) > 1e-3
    assert moved(kept(0.999999)) < 1e-5


def test_a_time_limit_stops_after_the_epoch_that_passes_it_and_keeps_the_best(
        dataset, tmp_path) -> None:
    """A limit every epoch passes: one epoch runs, its weights are written and the result says
    why training stopped; without the limit all epochs run."""
    import torch

    from topofold_dynamics.model import ModelConfig
    from topofold_dynamics.train import TrainConfig, train

    data = _its_episode_in_train_and_val(dataset)
    cfg = TrainConfig(epochs=3, patience=3, max_samples_per_split=200, time_limit_s=1e-9)
    limited = train(data, tmp_path / "t.pt", ModelConfig(steps=1), cfg, progress=False)
    assert (limited["epochs"], limited["stopped"]) == (1, "time limit")
    ckpt = torch.load(tmp_path / "t.pt", weights_only=True)
    assert len(ckpt["history"]) == 1 and ckpt["state_dict"]
    free = train(data, tmp_path / "f.pt", ModelConfig(steps=1),
                 TrainConfig(epochs=3, patience=3, max_samples_per_split=200), progress=False)
    assert (free["epochs"], free["stopped"]) == (3, "all epochs")


def test_a_weights_folder_of_f_forward_alone_takes_the_committed_f_feedback(tmp_path) -> None:
    import shutil

    import torch

    from topofold_dynamics.cli import WEIGHTS_DIR
    from topofold_dynamics.model import FeedbackModel, ForwardModel
    from topofold_dynamics.train import load_models

    with pytest.raises(FileNotFoundError, match="needs forward.pt"):
        load_models(tmp_path)
    shutil.copy(WEIGHTS_DIR / "forward.pt", tmp_path / "forward.pt")
    forward, feedback = load_models(tmp_path)
    assert isinstance(forward, ForwardModel) and isinstance(feedback, FeedbackModel)
    committed = load_models("")[1]
    for k, v in committed.state_dict().items():
        assert torch.equal(v, feedback.state_dict()[k])
    assert load_models(tmp_path, feedback=False)[1] is None



@pytest.mark.parametrize("folder,options", [
    ("weights_pin", {"pin_m": 0.01}),
    ("weights_shift", {"pin_m": 0.01, "garment_shift": True}),
    ("weights_more_data", {"pin_m": 0.0, "garment_shift": False, "regions": True}),
])
def test_the_committed_f_forward_variants_load_as_documented(folder, options) -> None:
    """The variant folders next to the committed weights (their READMEs) load through
    ``load_models`` with the options they were trained with, and their compiled pass is the
    torch modules' on a jacket."""
    import torch

    from msgs_json import RobotAction
    from msgs_json.examples import flat_jacket_graph
    from topofold_dynamics.cli import WEIGHTS_DIR
    from topofold_dynamics.graphs import to_tensors
    from topofold_dynamics.train import load_models

    forward, feedback = load_models(WEIGHTS_DIR.parent / folder)
    assert feedback is not None
    for key, value in options.items():
        assert getattr(forward.cfg, key) == value
    g = flat_jacket_graph()
    t = to_tensors(g, RobotAction(stamp_ns=0, frame_id="table", seq=0, p_robot=(0.1, 0.05, 0.04),
                                  gripper=1, grasped_node=g.nodes[-1].id))
    with torch.no_grad():
        assert torch.allclose(forward.predict(t), forward(t), atol=1e-5)
    _, jac = forward.predict_with_jacobian(t, [0, 5, len(g.nodes) - 1])
    assert bool(torch.isfinite(jac).all())
