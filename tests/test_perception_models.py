"""The learned half of perception: peak decoding on synthetic heatmaps, the dataset's frame
functions, the network's shapes and checkpoint, and the committed weights on fresh sim frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from topofold_perception.peaks import (
    PeakConfig,
    decode_peaks,
    to_heatmap_pixels,
    to_image_pixels,
)


def gaussian_map(shape: tuple[int, int], peaks: list[tuple[float, float, float]],
                 sigma: float = 1.0) -> np.ndarray:
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    out = np.zeros(shape)
    for x, y, a in peaks:
        out = np.maximum(out, a * np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * sigma**2)))
    return out


# Floors for the committed weights on two fresh frames (measured there: F1@8px vertex 0.73,
# sleeve 0.69, mean IoU 0.67 since the sim's self-collision fix (81c0d44); with the 3 cm pinch
# before it 0.67, 0.46; with the one-vertex pinch 0.79, 0.67; a random network scores ~0): they
# catch a broken checkpoint, decoder or pixel convention, not the goals (README, Perception,
# Measured). Creases are not
# floored: the network's crease F1@8px is 0.08 over the test split, and the one crease the
# sleeve fold now leaves in the truth graph is missed.
FLOOR_F1_8PX = 0.3
FLOOR_MEAN_IOU = 0.5


# --- peak decoding -----------------------------------------------------------------------


def test_peaks_are_found_exactly_strongest_first() -> None:
    truth = [(10, 12, 0.9), (40, 30, 0.7), (25, 50, 0.5)]
    found = decode_peaks(gaussian_map((64, 64), truth), PeakConfig(threshold=0.3, refine=False))
    assert [(p.x, p.y) for p in found] == [(10, 12), (40, 30), (25, 50)]
    assert [round(p.value, 6) for p in found] == [0.9, 0.7, 0.5]


def test_threshold_keeps_only_peaks_above_it() -> None:
    heat = gaussian_map((32, 32), [(5, 5, 0.8), (20, 20, 0.29)])
    found = decode_peaks(heat, PeakConfig(threshold=0.3))
    assert len(found) == 1 and abs(found[0].x - 5) < 1e-9
    assert decode_peaks(heat, PeakConfig(threshold=0.25))[1].value == pytest.approx(0.29, abs=1e-4)
    assert decode_peaks(np.full((8, 8), 0.3), PeakConfig(threshold=0.3)) == []


def test_the_mask_is_the_papers_exponential() -> None:
    """One delta peak: the residual after one subtraction is -h_max exp(-k_h d) elsewhere, so a
    second value placed anywhere survives iff it exceeds threshold + h_max exp(-k_h d)."""
    cfg = PeakConfig(threshold=0.2, k_h=0.5, refine=False)
    for d, second in ((4, 0.2 + np.exp(-2.0) + 0.01), (4, 0.2 + np.exp(-2.0) - 0.01)):
        heat = np.zeros((16, 16))
        heat[8, 4] = 1.0
        heat[8, 4 + d] = second
        found = decode_peaks(heat, cfg)
        assert len(found) == (2 if second > 0.2 + np.exp(-2.0) else 1)
        if len(found) == 2:
            assert found[1].value == pytest.approx(second - np.exp(-0.5 * d))


def test_suppression_radius_follows_k_h() -> None:
    """Two equal peaks 3 px apart: a sharp mask (large k_h) keeps both, a wide one (small
    k_h) suppresses the second; a single broad peak never splits into two."""
    heat = gaussian_map((32, 32), [(12, 16, 1.0), (15, 16, 1.0)], sigma=1.0)
    assert len(decode_peaks(heat, PeakConfig(threshold=0.3, k_h=1.0))) == 2
    assert len(decode_peaks(heat, PeakConfig(threshold=0.3, k_h=0.1))) == 1
    broad = gaussian_map((32, 32), [(16, 16, 1.0)], sigma=1.0)
    assert len(decode_peaks(broad, PeakConfig(threshold=0.3, k_h=0.6))) == 1


def test_refinement_gives_sub_pixel_positions() -> None:
    heat = gaussian_map((32, 32), [(10.3, 20.6, 1.0)])
    p = decode_peaks(heat, PeakConfig(refine=True))[0]
    assert abs(p.x - 10.3) < 0.25 and abs(p.y - 20.6) < 0.25
    q = decode_peaks(heat, PeakConfig(refine=False))[0]
    assert (q.x, q.y) == (10, 21)


def test_dark_finds_a_gaussian_peak_s_centre_where_the_centroid_is_pulled_to_its_cell(
        ) -> None:
    # a peak's log is a quadratic, so DARK's Taylor step lands on the centre; the 3x3
    # centroid of a sigma-2 peak (the training targets' width) stays near the grid cell
    for x, y in [(10.3, 20.6), (31.45, 8.2), (17.0, 17.0), (44.8, 40.35)]:
        heat = gaussian_map((64, 64), [(x, y, 0.9)], sigma=2.0)
        dark = decode_peaks(heat, PeakConfig(subpixel="dark"))[0]
        centroid = decode_peaks(heat, PeakConfig(subpixel="centroid"))[0]
        assert np.hypot(dark.x - x, dark.y - y) < 1e-6
        cell = np.hypot(round(x) - x, round(y) - y)
        assert np.hypot(centroid.x - x, centroid.y - y) >= 0.5 * cell
        # a Gaussian blurred by a Gaussian is a Gaussian with the same centre
        blurred = decode_peaks(heat, PeakConfig(subpixel="dark", blur_px=1.0))[0]
        assert np.hypot(blurred.x - x, blurred.y - y) < 0.05
        # the blur moves where a peak is, never which peaks are found or their values
        assert blurred.value == dark.value == centroid.value


def test_dark_falls_back_to_the_centroid_without_a_maximum() -> None:
    from topofold_perception.peaks import _centroid, _taylor

    # a saddle in the log heatmap (a ridge along one diagonal meeting one along the other):
    # the expansion has no maximum
    heat = np.array([[0.85, 0.8, 0.01], [0.8, 0.9, 0.7], [0.01, 0.6, 0.85]])
    assert _taylor(np.log(heat), heat, 1, 1) == _centroid(heat, 1, 1) != (1.0, 1.0)
    ridge = gaussian_map((16, 16), [(5.3, 0.0, 0.9)], sigma=2.0)  # on the border row
    q = decode_peaks(ridge, PeakConfig(subpixel="dark"))[0]
    assert (q.x, q.y) == pytest.approx(
        tuple(getattr(decode_peaks(ridge, PeakConfig(subpixel="centroid"))[0], k)
              for k in "xy"))
    # a step never leaves the peak's cell neighbourhood, whatever the heatmap
    noisy = np.random.default_rng(0).random((32, 32))
    cells = decode_peaks(noisy, PeakConfig(threshold=0.5, k_h=0.5, refine=False))
    found = decode_peaks(noisy, PeakConfig(threshold=0.5, k_h=0.5, subpixel="dark"))
    assert len(found) == len(cells) > 3
    for peak, cell in zip(found, cells, strict=True):
        assert abs(peak.x - cell.x) <= 1.0 and abs(peak.y - cell.y) <= 1.0
    assert any((peak.x, peak.y) != (cell.x, cell.y) for peak, cell in zip(found, cells,
                                                                          strict=True))


def test_peak_config_and_input_are_checked() -> None:
    with pytest.raises(ValueError, match="threshold"):
        PeakConfig(threshold=1.5)
    with pytest.raises(ValueError, match="k_h"):
        PeakConfig(k_h=0.0)
    with pytest.raises(ValueError, match="subpixel 'quadratic'"):
        PeakConfig(subpixel="quadratic")
    with pytest.raises(ValueError, match="blur_px"):
        PeakConfig(blur_px=-1.0)
    with pytest.raises(ValueError, match="2-D"):
        decode_peaks(np.zeros((3, 4, 4)))


def test_heatmap_and_image_pixels_are_inverse() -> None:
    u, v = to_image_pixels(3.0, 7.5, 4.0)
    assert (u, v) == (14.0, 32.0)
    x, y = to_heatmap_pixels(np.array(u), np.array(v), 4.0)
    assert (float(x), float(y)) == (3.0, 7.5)


# --- the network ---------------------------------------------------------------------------


def test_network_shapes_and_weights_only_checkpoint(tmp_path: Path) -> None:
    from topofold_perception.models import (
        ModelConfig,
        PerceptionNet,
        checkpoint,
        from_checkpoint,
    )

    torch.manual_seed(0)
    cfg = ModelConfig(image_px=64, width=32, depth=1, heads=2)
    net = PerceptionNet(cfg).eval()
    x = torch.rand(2, 3, 64, 64)
    heat, layers = net(x)
    assert heat.shape == (2, 3, 16, 16) and layers.shape == (2, 5, 16, 16)
    torch.save(checkpoint(net, {"note": "test"}), tmp_path / "m.pt")
    back = from_checkpoint(torch.load(tmp_path / "m.pt", weights_only=True))
    assert back.cfg == cfg
    with torch.no_grad():
        assert torch.allclose(back(x)[0], heat, atol=1e-5)
    with pytest.raises(ValueError, match="image_px"):
        ModelConfig(image_px=100)


def test_finer_heatmaps_warm_start_from_a_stride_4_checkpoint(tmp_path: Path) -> None:
    """heatmap_stride 2 doubles the heatmap's resolution; it loads every weight of a stride-4
    checkpoint (the layer head's output is then the same), a checkpoint of another width
    does not fit."""
    from dataclasses import replace

    from topofold_perception.models import (
        ModelConfig,
        PerceptionNet,
        checkpoint,
        from_checkpoint,
    )

    torch.manual_seed(0)
    cfg4 = ModelConfig(image_px=64, width=32, depth=1, heads=2)
    net4 = PerceptionNet(cfg4).eval()
    ckpt = checkpoint(net4)
    net2 = from_checkpoint(ckpt, replace(cfg4, heatmap_stride=2))
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        heat, layers = net2(x)
        assert heat.shape == (1, 3, 32, 32) and layers.shape == (1, 5, 16, 16)
        assert torch.allclose(layers, net4(x)[1], atol=1e-6)
    assert from_checkpoint(checkpoint(net2)).cfg.heatmap_stride == 2
    # More transformer blocks and residual head blocks start as the identity.
    deeper = from_checkpoint(ckpt, replace(cfg4, depth=3, head_blocks=1))
    with torch.no_grad():
        for a, b in zip(deeper(x), net4(x), strict=True):
            assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="do not fit"):
        from_checkpoint(ckpt, replace(cfg4, width=48, heads=2))
    with pytest.raises(ValueError, match="heatmap_stride"):
        ModelConfig(heatmap_stride=3)


def test_test_time_flips_make_the_prediction_mirror_equivariant(tmp_path: Path) -> None:
    """"none" is the network's own output; averaged over the image and its mirror ("flip")
    the prediction of a mirrored image is the mirrored prediction, exactly (over both flips
    for "flip4"); the choice is stored with the weights and used by the Perceiver."""
    from topofold_perception.infer import Perceiver
    from topofold_perception.models import (
        ModelConfig,
        PerceptionNet,
        checkpoint,
        predict_averaged,
    )

    torch.manual_seed(0)
    net = PerceptionNet(ModelConfig(image_px=64, width=32, depth=1, heads=2)).eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        heat, logits = net(x)
        h0, l0 = predict_averaged(net, x, "none")
        assert torch.allclose(h0, torch.sigmoid(heat), atol=1e-6)
        assert torch.equal(l0.argmax(1), logits.argmax(1))
        plain = predict_averaged(net, x.flip(3), "none")[0].flip(3)
        assert not torch.allclose(plain, h0, atol=1e-3)  # the network alone is not symmetric
        for tta, dims in (("flip", [(3,)]), ("flip4", [(3,), (2,), (2, 3)])):
            h, lp = predict_averaged(net, x, tta)
            for d in dims:
                hm, lm = predict_averaged(net, x.flip(d), tta)
                assert torch.allclose(hm.flip(d), h, atol=1e-6)
                assert torch.allclose(lm.flip(d), lp, atol=1e-5)
    with pytest.raises(ValueError, match="test-time augmentation"):
        predict_averaged(net, x, "rot90")
    (tmp_path / "w").mkdir()
    torch.save(checkpoint(net, {"tta": "flip"}), tmp_path / "w" / "perception.pt")
    assert Perceiver.load(tmp_path / "w").tta == "flip"
    assert Perceiver.load(tmp_path / "w", tta="none").tta == "none"
    out = Perceiver.load(tmp_path / "w").run(np.zeros((64, 64, 3), np.uint8))
    assert out.heatmaps.shape == (3, 16, 16) and out.segmentation.shape == (64, 64)


def test_rotation_moves_keypoints_with_the_image() -> None:
    """A turn by 90 degrees and a zoom: the labelled pixel lands under its moved keypoint,
    and a keypoint turned out of the image is dropped."""
    from topofold_perception.train import rotate_and_scale

    rgb = np.zeros((32, 32, 3), np.uint8)
    layers = np.zeros((32, 32), np.uint8)
    layers[5, 20] = 3
    rgb[5, 20] = 255
    kps = np.array([[20.5, 5.5, 1], [0.2, 0.2, 0]], np.float32)  # the pixel's centre, a corner
    for angle, scale in ((90.0, 1.0), (-90.0, 1.0), (0.0, 1.0)):
        r, lab, moved = rotate_and_scale(rgb, layers, kps, angle, scale)
        u, v = moved[0, :2]
        assert lab[int(v), int(u)] == 3 and r[int(v), int(u)].max() > 200, (angle, u, v)
    _, lab, moved = rotate_and_scale(rgb, layers, kps, 0.0, 1.5)
    assert len(moved) == 1 and lab[int(moved[0, 1]), int(moved[0, 0])] == 3
    assert moved[0, 2] == 1


def test_focal_loss_rewards_the_right_peak_and_weighs_types_alike() -> None:
    from topofold_perception.train import focal_heatmap_loss, heatmap_targets

    kps = [np.array([[18.0, 18.0, 0], [42.0, 10.0, 2]], np.float32)]
    target = torch.from_numpy(heatmap_targets(kps, 16, 4.0, 1.5, peak_cells=True))
    assert target[0, 0, 4, 4] == 1.0 and target[0, 2, 2, 10] == 1.0 and target[0, 1].max() == 0
    w = torch.ones(3)
    good = torch.where(target >= 1, 6.0, -6.0)
    shifted = torch.roll(good, shifts=3, dims=-1)
    assert focal_heatmap_loss(good, target, 2.0, 4.0, w) < 0.05
    assert focal_heatmap_loss(shifted, target, 2.0, 4.0, w) > 1.0
    # Per-type normalisation: missing one of one type's peaks costs what it costs for another.
    miss_vertex, miss_sleeve = good.clone(), good.clone()
    miss_vertex[0, 0, 4, 4] = -6.0
    miss_sleeve[0, 2, 2, 10] = -6.0
    assert torch.isclose(focal_heatmap_loss(miss_vertex, target, 2.0, 4.0, w),
                         focal_heatmap_loss(miss_sleeve, target, 2.0, 4.0, w))



def test_crease_frames_are_drawn_by_their_weight() -> None:
    from topofold_perception.train import TrainConfig, frame_sampling

    crease = np.array([[10.0, 10.0, 1]], np.float32)
    plain = np.array([[10.0, 10.0, 0], [20.0, 20.0, 2]], np.float32)
    empty = np.zeros((0, 3), np.float32)
    kps = [crease, plain, empty, plain]
    assert frame_sampling(kps, 1.0) is None  # uniform: the draw of older runs, unchanged
    p = frame_sampling(kps, 4.0)
    assert np.allclose(p, [4 / 7, 1 / 7, 1 / 7, 1 / 7])
    draws = np.random.default_rng(0).choice(len(kps), 20000, p=p)
    assert abs((draws == 0).mean() - 4 / 7) < 0.02
    with pytest.raises(ValueError, match="no training frame shows a crease"):
        frame_sampling([plain, empty], 4.0)
    with pytest.raises(ValueError, match="crease_frame_weight"):
        TrainConfig(crease_frame_weight=0.5)

def test_per_type_decoders_are_stored_and_used(tmp_path: Path) -> None:
    from dataclasses import asdict

    from topofold_perception.infer import Perceiver
    from topofold_perception.models import ModelConfig, PerceptionNet, checkpoint
    from topofold_perception.peaks import PeakConfig

    net = PerceptionNet(ModelConfig(image_px=64, width=32, depth=1, heads=2))
    by_type = {"vertex": PeakConfig(0.5, 0.3), "crease": PeakConfig(0.1, 0.8),
               "sleeve": PeakConfig(0.2, 0.5)}
    torch.save(checkpoint(net, {"peaks": asdict(PeakConfig(0.4, 0.2)),
                                "peaks_by_type": {k: asdict(v) for k, v in by_type.items()}}),
               tmp_path / "perception.pt")
    assert Perceiver.load(tmp_path).peaks_by_type == by_type
    torch.save(checkpoint(net, {"peaks": asdict(PeakConfig(0.4, 0.2))}),
               tmp_path / "perception.pt")  # an older checkpoint: one decoder for all
    assert set(Perceiver.load(tmp_path).peaks_by_type.values()) == {PeakConfig(0.4, 0.2)}
    with pytest.raises(ValueError, match="crease"):
        Perceiver(net, {"vertex": PeakConfig(), "sleeve": PeakConfig()})


def test_decoder_options_without_tune_decoder_only_are_refused(tmp_path: Path) -> None:
    """--tta and --decoder-objective choose the decoder of existing weights; given to a
    training run they would be ignored, so the command says what to add instead."""
    from topofold.cli import main

    for extra in (["--tta", "flip"], ["--decoder-objective", "extraction"]):
        with pytest.raises(SystemExit, match="--tune-decoder-only"):
            main(["train", "perception", "--data", str(tmp_path), "--out", str(tmp_path / "w"),
                  *extra])


def test_bad_images_are_rejected_with_a_reason() -> None:
    from topofold_perception.infer import PerceptionInputError, check_image

    with pytest.raises(PerceptionInputError, match="RGB"):
        check_image(np.zeros((32, 32), np.uint8))
    with pytest.raises(PerceptionInputError, match="uint8"):
        check_image(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(PerceptionInputError, match="too small"):
        check_image(np.zeros((0, 0, 3), np.uint8))


# --- the dataset -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from topofold_perception.data import record_episode

    out = tmp_path_factory.mktemp("perception")
    record_episode(seed=3, k=0, out_dir=out, max_frames=2)  # the fling under two looks
    record_episode(seed=4, k=9, out_dir=out, max_frames=1)  # a test-split episode
    record_episode(seed=5, k=8, out_dir=out, max_frames=1)  # a val-split episode
    return out


def test_decoder_is_tuned_again_on_val_without_touching_the_network(tiny_dataset: Path,
                                                                    tmp_path: Path) -> None:
    from topofold_perception.infer import Perceiver
    from topofold_perception.models import ModelConfig, PerceptionNet, checkpoint
    from topofold_perception.train import retune_decoder

    torch.manual_seed(0)
    net = PerceptionNet(ModelConfig(image_px=64, width=32, depth=1, heads=2))
    torch.save(checkpoint(net, {"summary": {"command": "a training run"}}),
               tmp_path / "perception.pt")
    decoder = retune_decoder(tmp_path / "perception.pt", tiny_dataset, tmp_path / "out")
    assert decoder["val_frames"] == 1
    ckpt = torch.load(tmp_path / "out" / "perception.pt", weights_only=True)
    assert ckpt["extra"]["summary"]["command"] == "a training run"
    assert ckpt["extra"]["summary"]["decoder"]["val_frames"] == 1
    for name, value in net.state_dict().items():
        assert torch.equal(ckpt["state_dict"][name], value), name
    assert set(Perceiver.load(tmp_path / "out").peaks_by_type) == {"vertex", "crease", "sleeve"}


def test_dataset_frames_round_trip(tiny_dataset: Path) -> None:
    from topofold_perception.data import load_arrays, read_frames
    from topofold_perception.types import LAYER_CLASSES

    train = list(read_frames(tiny_dataset, "train"))
    test = list(read_frames(tiny_dataset, "test"))
    assert len(train) == 2 and len(test) == 1 and test[0].split == "test"
    f = train[0]
    assert f.rgb.shape == (256, 256, 3) and f.rgb.dtype == np.uint8
    assert f.layers.shape == (256, 256) and f.layers.max() < len(LAYER_CLASSES)
    assert f.kind in ("fling", "sleeve_across") and f.seed == 3
    assert not np.array_equal(train[0].rgb, train[1].rgb)  # two looks of one state
    assert np.array_equal(train[0].layers, train[1].layers)
    kps = f.truth_keypoints()
    assert len(kps) >= 10
    # The nodes' pixels are the camera's projection of their positions.
    for n in f.truth.nodes:
        if n.visible:
            uv = f.camera.project(np.array([n.p]))[0]
            assert np.allclose(uv, n.pixel, atol=1e-6)
    arrays = load_arrays(tiny_dataset, "train", size_px=128)
    assert arrays.rgb.shape == (2, 128, 128, 3)
    assert np.allclose(arrays.keypoints[0][:, :2] * 2, [(k.u, k.v) for k in kps])


def test_held_out_looks_and_garments() -> None:
    from topofold_perception.data import (
        HELD_OUT_HUE,
        _hue,
        sample_look,
        sample_params,
    )

    rng = np.random.default_rng(0)
    for _ in range(20):
        assert HELD_OUT_HUE[0] <= _hue(sample_look(rng, "test").body_rgb) < HELD_OUT_HUE[1]
        look = sample_look(rng, "train")
        assert not any(HELD_OUT_HUE[0] <= _hue(c) < HELD_OUT_HUE[1]
                       for c in (look.body_rgb, look.sleeve_rgb))
        assert sample_params(rng, "test").body_width_m > sample_params(rng, "train").body_width_m


# --- the committed weights -----------------------------------------------------------------


@pytest.fixture(scope="module")
def perceiver():
    from topofold_perception.infer import Perceiver

    torch.set_num_threads(1)
    return Perceiver.load()


@pytest.fixture(scope="module")
def fresh_frames() -> list:
    """Frames rendered now from a seed the dataset never used: the fling, and the garment
    after its first scripted fold (creases), the arm at home."""
    from topofold_perception.data import frame_from_observation
    from topofold_sim.scripted import ArmFollower, ScriptedFoldConfig, plan_jacket_folds, run_fold
    from topofold_sim.session import SimSession

    seed = 777_001
    session = SimSession()
    try:
        session.reset(seed)
        cam = session.cfg.sim.camera
        frames = [frame_from_observation(session.observe(), cam, seed, "fling", "test")]
        cfg = ScriptedFoldConfig()
        follower = ArmFollower(session, cfg)
        run_fold(session, follower, plan_jacket_folds(session)[0], cfg)
        follower.home()
        frames.append(frame_from_observation(session.observe(), cam, seed, "folded", "test"))
    finally:
        session.close()
    return frames


def test_perceiver_output_contract(perceiver, fresh_frames) -> None:
    from msgs_json import Keypoint

    frame = fresh_frames[0]
    out = perceiver.run(frame.rgb)
    assert out.segmentation.shape == (256, 256) and out.segmentation.dtype == np.uint8
    side = 256 // perceiver.model.cfg.heatmap_stride
    assert out.heatmaps.shape == (3, side, side) and out.heatmaps.dtype == np.float32
    assert all(isinstance(k, Keypoint) and 0 <= k.score <= 1 for k in out.keypoints)
    assert {"network", "peaks", "total"} <= set(out.timings_ms)
    # Half the size in: the same garment, keypoints in the smaller image's pixels.
    small = perceiver.run(frame.rgb[::2, ::2].copy())
    assert small.segmentation.shape == (128, 128)
    assert all(0 <= k.u <= 128 and 0 <= k.v <= 128 for k in small.keypoints)


def test_committed_weights_meet_a_floor_on_fresh_frames(perceiver, fresh_frames) -> None:
    """Floors well under the eval's figures (docs/perception_*.png, the model card), so a
    broken checkpoint, decoder or pixel convention fails here."""
    from topofold_perception.evaluate import KeypointScore, SegmentationScore
    from topofold_perception.types import KEYPOINT_TYPES

    ks, ss = KeypointScore(), SegmentationScore()
    for frame in fresh_frames:
        out = perceiver.run(frame.rgb)
        pred = {t: np.array([(k.u, k.v) for k in out.keypoints if k.type == t]) for t in
                KEYPOINT_TYPES}
        truth = {t: np.array([(k.u, k.v) for k in frame.truth_keypoints() if k.type == t])
                 for t in KEYPOINT_TYPES}
        ks.add(pred, truth)
        ss.add(out.segmentation, frame.layers)
    # The fling and a sleeve fold have vertex and sleeve nodes (creases come with the body fold).
    assert ks.n_truth["vertex"] > 0 and ks.n_truth["sleeve"] > 0, ks.n_truth
    f1 = {t: ks.prf(t, 8.0)[2] for t in ("vertex", "sleeve")}
    assert min(f1.values()) >= FLOOR_F1_8PX, f1
    assert ss.mean_iou() >= FLOOR_MEAN_IOU, ss.iou()
