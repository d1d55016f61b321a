"""Top-down crops (topofold_perception.crop): the garment's box, the resampling both ways,
training crops that keep labels and keypoints together, and two-pass weights at run time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from topofold_perception.crop import (
    CropBox,
    CropConfig,
    box_placement,
    crop_batch,
    crop_labels,
    garment_box,
    paste_scores,
)


def _square_mask(size: int = 64, x0: int = 20, y0: int = 10, w: int = 16, h: int = 8
                 ) -> np.ndarray:
    m = np.zeros((size, size), bool)
    m[y0:y0 + h, x0:x0 + w] = True
    return m


def test_the_box_is_square_around_the_mask_with_its_margin() -> None:
    cfg = CropConfig(margin=0.25, min_side_frac=0.1, min_component_frac=0.05)
    box = garment_box(_square_mask(), cfg)
    assert box.side == pytest.approx(16 * 1.5)  # the larger side, 25 % on each side
    assert box.u0 + box.side / 2 == pytest.approx(28.0)  # centred on the mask's box
    assert box.v0 + box.side / 2 == pytest.approx(14.0)
    # A stray pixel far away does not stretch it; a second real blob does.
    m = _square_mask()
    m[60, 60] = True
    assert garment_box(m, cfg) == box
    m[50:58, 50:58] = True
    assert garment_box(m, cfg).side > box.side
    # Bounds on the side, and nothing to box.
    assert garment_box(_square_mask(w=2, h=2), CropConfig(min_side_frac=0.5)).side == 32
    assert garment_box(np.zeros((64, 64), bool), cfg) is None
    with pytest.raises(ValueError, match="square"):
        garment_box(np.zeros((64, 32), bool), cfg)
    with pytest.raises(ValueError, match="margin"):
        CropConfig(margin=1.5)


def test_a_crop_reads_the_box_and_maps_pixels_both_ways() -> None:
    """A bright pixel in the frame lands where to_crop puts it, the whole box is the
    identity, and labels pasted back from the crop are the frame's labels."""
    x = torch.zeros(1, 3, 64, 64)
    x[0, :, 13, 25] = 1.0  # pixel centre (25.5, 13.5)
    box = CropBox(16.0, 4.0, 32.0)  # a 2x zoom
    c = crop_batch(x, [box])
    u, v = box.to_crop(25.5, 13.5, 64)
    assert (float(u), float(v)) == (19.0, 19.0)
    assert c[0, 0, 18:20, 18:20].min() > 0.2  # bilinear: the pixel covers the 2x2 block
    assert float(c[0, 0].sum()) == pytest.approx(4.0, rel=0.05)
    assert np.allclose(box.to_image(*box.to_crop(25.5, 13.5, 64), 64), (25.5, 13.5))
    assert torch.allclose(crop_batch(x, [CropBox.whole(64)]), x, atol=1e-6)
    labels = torch.zeros(1, 64, 64, dtype=torch.long)
    labels[0, 10:20, 20:36] = 2
    labels[0, 12:16, 24:30] = 4
    cl = crop_labels(labels, [box])
    assert set(cl.unique().tolist()) == {0, 2, 4}
    scores = torch.nn.functional.one_hot(cl, 5).permute(0, 3, 1, 2).float() * 10
    back = paste_scores(scores, [box], 64).argmax(1)
    assert torch.equal(back, labels)
    # Outside the box the pasted scores say background.
    far = CropBox(0.0, 0.0, 16.0)
    assert paste_scores(torch.zeros(1, 5, 16, 16), [far], 64).argmax(1)[0, 40:, 40:].eq(0).all()


def test_heatmap_placement_of_a_box() -> None:
    """Heatmap cell (x, y) of a crop is the image pixel its centre covers."""
    box = CropBox(10.0, 20.0, 128.0)
    place = box_placement(box, 64)  # a 64-cell heatmap of a 128 px box: 2 px a cell
    u, v = place.to_image(0.0, 0.0)
    assert (u, v) == pytest.approx((10.0 + 1.0, 20.0 + 1.0))
    assert place.to_image(63.0, 63.0) == pytest.approx((10.0 + 127.0, 20.0 + 127.0))
    assert place.scaled(2.0, 2.0).to_image(0.0, 0.0) == pytest.approx((22.0, 42.0))


def test_training_crops_keep_labels_and_keypoints_together() -> None:
    """A cropped training frame still has each keypoint on the labelled pixel it marked,
    keypoints outside the crop are dropped, and without crops the stream is as before."""
    from topofold_perception.train import TrainConfig, augment

    size = 64
    rgb = np.full((1, size, size, 3), 40, np.uint8)
    layers = np.zeros((1, size, size), np.uint8)
    layers[0, 20:36, 24:44] = 2
    layers[0, 22, 26] = 3
    rgb[0, 20:36, 24:44] = 200
    kps = [np.array([[26.5, 22.5, 1], [2.5, 60.5, 0]], np.float32)]
    cfg = TrainConfig(crop=True, crop_prob=1.0, crop_shift=0.0, crop_scale=0.0)
    x, lab, out = augment(rgb, layers, kps, np.random.default_rng(0), crop=cfg)
    assert x.shape == (1, 3, size, size) and lab.shape == (1, size, size)
    assert len(out[0]) == 1 and out[0][0, 2] == 1  # the far vertex is outside the box
    u, v = out[0][0, :2]
    assert lab[0, int(v), int(u)] == 3
    assert (lab[0] > 0).float().mean() > 0.3  # the garment fills the crop now
    plain = augment(rgb, layers, kps, np.random.default_rng(0))
    again = augment(rgb, layers, kps, np.random.default_rng(0),
                    crop=TrainConfig(crop=False))
    assert torch.equal(plain[0], again[0]) and np.array_equal(plain[2][0], again[2][0])
    with pytest.raises(ValueError, match="crop_prob"):
        TrainConfig(crop_prob=1.5)


class _BrightGarment(torch.nn.Module):
    """A stand-in network: "body_0" wherever the image is bright, background elsewhere, and
    a vertex heatmap that fires on red pixels (both at a quarter of the input's size)."""

    def __init__(self, image_px: int) -> None:
        super().__init__()
        from topofold_perception.models import ModelConfig

        self.cfg = ModelConfig(image_px=image_px, width=32, depth=1, heads=2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pool = torch.nn.functional.avg_pool2d
        bright = pool(x.mean(1, keepdim=True), 4)
        red = torch.nn.functional.max_pool2d(x[:, :1] - x[:, 1:2], 4)
        low = torch.full_like(bright, -20.0)
        seg = torch.cat([(0.5 - bright) * 40, low, (bright - 0.5) * 40, low, low], 1)
        heat = torch.cat([red * 40 - 20, low, low], 1)
        return heat, seg


def test_crop_weights_run_in_two_passes(tmp_path: Path) -> None:
    """Run top-down, the first pass's garment gives the box and the second pass reads it at
    twice the frame's resolution: the keypoint comes back in the frame's pixels, closer
    than one whole-frame heatmap cell, and the layers are background outside the box."""
    from topofold_perception.infer import Perceiver
    from topofold_perception.models import checkpoint
    from topofold_perception.peaks import PeakConfig

    rgb = np.zeros((64, 64, 3), np.uint8)
    rgb[20:44, 16:40] = 200  # a 24 px garment: the box is 24 * 1.16 ~ 28 px, a 2.3x zoom
    rgb[25, 21] = (255, 0, 0)  # a vertex at pixel centre (21.5, 25.5)
    net = _BrightGarment(64)
    one = PeakConfig(threshold=0.5, k_h=0.1)  # one peak: the red pixel spreads in the zoom
    plain = Perceiver(net, one).run(rgb)
    top_down = Perceiver(net, one, crop=CropConfig()).run(rgb)
    assert plain.heatmap_placement.u0 == 0 and plain.heatmap_placement.su == 4
    place = top_down.heatmap_placement
    assert 1.5 < place.su < 2.0  # the box: the first pass's mask (~24 px) and its margin
    assert place.u0 + 8 * place.su == pytest.approx(28.0, abs=1.0)  # centred on the garment
    assert place.v0 + 8 * place.su == pytest.approx(32.0, abs=1.0)
    for out, cell in ((plain, 4.0), (top_down, place.su)):
        (k,) = [k for k in out.keypoints if k.type == "vertex"]
        assert abs(k.u - 21.5) <= cell / 2 + 0.5 and abs(k.v - 25.5) <= cell / 2 + 0.5
    # The layers too are read finer: the garment's area comes out nearer its 24 x 24 px.
    errors = [abs(int((o.segmentation == 2).sum()) - 24 * 24) for o in (plain, top_down)]
    assert errors[1] < errors[0] <= 0.2 * 24 * 24, errors
    assert top_down.segmentation[:8].max() == 0 and top_down.segmentation[:, 50:].max() == 0
    # Stored with the weights, the crop is what the Perceiver loads.
    from topofold_perception.models import ModelConfig, PerceptionNet

    (tmp_path / "w").mkdir()
    small = PerceptionNet(ModelConfig(image_px=64, width=32, depth=1, heads=2))
    torch.save(checkpoint(small, {"crop": CropConfig(margin=0.1).as_dict()}),
               tmp_path / "w" / "perception.pt")
    assert Perceiver.load(tmp_path / "w").crop == CropConfig(margin=0.1)
    assert Perceiver.load(tmp_path / "w").run(rgb).segmentation.shape == (64, 64)
