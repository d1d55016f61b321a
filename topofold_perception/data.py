"""The perception dataset: rendered sim states with their labels, for the keypoint and the
segmentation networks and for the geometric half's evaluation.

``topofold data perception --frames N --seed S --out DIR`` runs seeded episodes on the bench
(``topofold_sim.session.SimSession``): a fling, then up to three scripted lift-and-place folds
(``topofold_sim.scripted``, sleeves first, then the body, with the crease turned and moved a
little). It renders frames of these states (scenario ``kind``):

| kind | state |
| --- | --- |
| ``fling`` / ``sleeve_across`` | the flung jacket (a sleeve laid across the body by the fling) |
| ``arm_in_view`` | mid-fold, the arm over the garment (the tracker's frames) |
| ``sleeve_folded`` / ``body_folded`` | after a fold, the arm back at home, out of view |

Every static state is rendered under three random looks (garment colours and stripes, table colour,
light direction: ``topofold_sim.appearance.sample_appearance``); each episode has its own small
camera jitter (up to 6 % lower, field of view up to 2° narrower, so the garment's scale in the
image varies; a wider view would see the arm's home pose). Splits are by episode: one in ten is
``val``, one in ten ``test``. The test split has held-out garments (``body_width_m`` in the widest
fifth of its range, as the fold dataset) and held-out colours (garment hue in ``HELD_OUT_HUE``);
train and val never see either.

Layout of DIR: ``episodes/ep_SEED.npz`` (``rgb`` [F, H, W, 3] uint8, ``layers`` [F, H, W] uint8
``LAYER_CLASSES`` ids) and ``episodes/ep_SEED.json`` (per frame: kind, split, camera, the look,
and the GarmentTruth payload, whose nodes carry pixel + visible), ``card.json`` and ``CARD.md``.
"""

from __future__ import annotations

import colorsys
import json
import math
import multiprocessing as mp
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from msgs_json import GarmentTruth, decode, encode
from topofold.repro import digest_files, machine_line, machine_record, warn_if_unpinned
from topofold_perception.types import CameraModel, PerceptionFrame

SPLITS = ("train", "val", "test")
HELD_OUT_WIDTH_FRACTION = 0.2  # the widest fifth of body widths: test only
HELD_OUT_HUE = (0.45, 0.55)  # garment hues (HSV, [0, 1)) seen only in the test split (cyans)
LOOKS_PER_STATE = 3
ARM_FRAMES_PER_FOLD = 3
# The camera only ever moves down or narrows its view: a wider view sees the arm's home pose.
CAMERA_HEIGHT_JITTER = 0.06  # relative, downwards
CAMERA_FOV_JITTER_DEG = 2.0  # narrower
SEED_STRIDE = 100_000  # episode seeds: seed * SEED_STRIDE + k


class PerceptionDataError(ValueError):
    """A dataset directory or file that cannot be read as the perception dataset."""


def split_of_episode(k: int) -> str:
    """Episode index k -> split (one in ten val, one in ten test)."""
    return {8: "val", 9: "test"}.get(k % 10, "train")


def frame_from_observation(obs, camera, seed: int, kind: str, split: str = "train"
                           ) -> PerceptionFrame:
    """A labelled frame from a ``topofold_sim.session.Observation``; ``camera`` is a
    :class:`CameraModel` or the sim's ``CameraConfig``."""
    if not isinstance(camera, CameraModel):
        camera = CameraModel.from_sim(camera)
    return PerceptionFrame(rgb=np.ascontiguousarray(obs.frame.rgb, dtype=np.uint8),
                           layers=np.ascontiguousarray(obs.labels.layers, dtype=np.uint8),
                           truth=obs.truth, camera=camera, seed=int(seed), kind=kind,
                           split=split)


def _camera_dict(cam: CameraModel) -> dict:
    return {"width": cam.width, "height": cam.height, "K": np.asarray(cam.K).tolist(),
            "R_cam_table": np.asarray(cam.R_cam_table).tolist(),
            "t_cam_table": np.asarray(cam.t_cam_table).tolist()}


def _camera_from_dict(d: dict) -> CameraModel:
    return CameraModel(width=int(d["width"]), height=int(d["height"]), K=np.asarray(d["K"]),
                       R_cam_table=np.asarray(d["R_cam_table"]),
                       t_cam_table=np.asarray(d["t_cam_table"]))


def _hue(rgb: tuple[float, float, float]) -> float:
    return colorsys.rgb_to_hsv(*rgb)[0]


def _in_held_out_hue(look) -> bool:
    lo, hi = HELD_OUT_HUE
    return any(lo <= _hue(c) < hi for c in (look.body_rgb, look.sleeve_rgb))


def sample_look(rng: np.random.Generator, split: str, cues: bool = False):
    """A random look (``sample_appearance``, with the render cues: trim and occlusion shading,
    when ``cues``) whose garment hue is held out iff ``split`` is test: rejection sampling, so
    the other fields keep their sim distribution."""
    from topofold_sim.appearance import sample_appearance

    lo, hi = HELD_OUT_HUE
    for _ in range(1000):
        look = sample_appearance(rng, cues=cues)
        if split != "test" and not _in_held_out_hue(look):
            return look
        if split == "test" and lo <= _hue(look.body_rgb) < hi:
            if not lo <= _hue(look.sleeve_rgb) < hi:
                look = replace(look, sleeve_rgb=look.body_rgb)  # both parts held out
            return look
    raise PerceptionDataError("no look with the wanted hue in 1000 draws")


def sample_params(rng: np.random.Generator, split: str):
    """Garment parameters; body widths in the widest fifth only for the test split."""
    from topofold_sim.garment import JACKET_RANGES, sample_jacket_params

    lo, hi = JACKET_RANGES["body_width_m"]
    cut = hi - HELD_OUT_WIDTH_FRACTION * (hi - lo)
    width = (cut, hi) if split == "test" else (lo, cut - 1e-6)
    return sample_jacket_params(rng, {"body_width_m": width})


def sample_camera(rng: np.random.Generator):
    """The sim's camera with this episode's height and field-of-view jitter."""
    from topofold_sim.camera import CameraConfig

    base = CameraConfig()
    return replace(base,
                   height_m=base.height_m * (1 - rng.uniform(0, 1) * CAMERA_HEIGHT_JITTER),
                   vertical_fov_deg=base.vertical_fov_deg
                   - rng.uniform(0, 1) * CAMERA_FOV_JITTER_DEG)


@dataclass(frozen=True)
class EpisodeSummary:
    seed: int
    split: str
    frames: int
    kinds: dict[str, int]
    folds: tuple[str, ...]
    body_width_m: float
    wall_s: float
    error: str = ""


def _jitter_fold(step, rng: np.random.Generator):
    """The planned fold with its crease turned by up to ±10° and moved by up to ±2 cm."""
    from topofold_sim.scripted import FoldStep

    th = math.radians(float(rng.uniform(-10, 10)))
    c, s = math.cos(th), math.sin(th)
    d = step.crease_direction
    direction = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])
    normal = np.array([-direction[1], direction[0], 0.0]) / max(np.linalg.norm(direction), 1e-9)
    point = step.crease_point + normal * float(rng.uniform(-0.02, 0.02))
    return FoldStep(step.name, step.grasp_vertex, point, direction)


def record_episode(seed: int, k: int, out_dir: Path, max_frames: int = 0,
                   cues: bool = False) -> EpisodeSummary:
    """Episode ``k`` (episode seed ``seed``): fling, folds, frames; writes ep_SEED.npz/json.
    ``max_frames`` > 0 stops the episode early once it has that many frames."""
    from topofold_sim.errors import SimError
    from topofold_sim.scene import SimConfig
    from topofold_sim.scripted import (
        ArmFollower,
        ClothExplodedError,
        ScriptedFoldConfig,
        plan_jacket_folds,
        run_fold,
    )
    from topofold_sim.session import SessionConfig, SimSession

    t0 = time.monotonic()
    split = split_of_episode(k)
    rng = np.random.default_rng([seed, 11])
    params = sample_params(rng, split)
    cam_cfg = sample_camera(rng)
    camera = CameraModel.from_sim(cam_cfg)
    session = SimSession(SessionConfig(sim=SimConfig(camera=cam_cfg)))
    rgbs: list[np.ndarray] = []
    layers: list[np.ndarray] = []
    meta: list[dict] = []
    folds: list[str] = []
    error = ""

    class _FramesFullError(Exception):
        pass

    def capture(kind: str, look=None) -> None:
        if look is not None:
            session.bench.set_appearance(look)
        frame = frame_from_observation(session.observe(render=True), camera, seed, kind, split)
        rgbs.append(frame.rgb)
        layers.append(frame.layers)
        meta.append({"kind": kind, "split": split, "camera": _camera_dict(camera),
                     "look": asdict(look or current_look[0]),
                     "truth": json.loads(encode(frame.truth))})
        if max_frames and len(rgbs) >= max_frames:
            raise _FramesFullError

    try:
        scenario = session.reset(seed, params)
        current_look = [sample_look(rng, split, cues)]
        static = "sleeve_across" if scenario.sleeves_across else "fling"
        for _ in range(LOOKS_PER_STATE):
            current_look[0] = sample_look(rng, split, cues)
            capture(static, current_look[0])
        cfg = ScriptedFoldConfig(speed_m_s=float(rng.uniform(0.10, 0.20)))
        arm_ticks: set[int] = set()
        tick = [0]

        def on_tick() -> None:
            tick[0] += 1
            if tick[0] in arm_ticks:
                capture("arm_in_view")

        follower = ArmFollower(session, cfg, on_tick=on_tick)
        plan = plan_jacket_folds(session)
        n_folds = int(rng.integers(1, len(plan) + 1))
        for step in plan[:n_folds]:
            if step.name == "body":
                step = plan_jacket_folds(session)[-1]  # re-read after the sleeve folds
            step = _jitter_fold(step, rng)
            tick[0] = 0
            arm_ticks = {int(t) for t in rng.integers(40, 260, size=ARM_FRAMES_PER_FOLD)}
            current_look[0] = sample_look(rng, split, cues)
            session.bench.set_appearance(current_look[0])
            run_fold(session, follower, step, cfg)
            folds.append(step.name)
            follower.home()
            kind = "body_folded" if step.name == "body" else "sleeve_folded"
            for _ in range(LOOKS_PER_STATE):
                current_look[0] = sample_look(rng, split, cues)
                capture(kind, current_look[0])
    except _FramesFullError:
        pass
    except (ClothExplodedError, SimError) as err:  # keep the frames before it; the card
        error = str(err)  # lists these episodes
    finally:
        session.close()
    path = out_dir / "episodes" / f"ep_{seed:09d}"
    path.parent.mkdir(parents=True, exist_ok=True)
    if rgbs:
        np.savez_compressed(path.with_suffix(".npz"), rgb=np.stack(rgbs),
                            layers=np.stack(layers))
        path.with_suffix(".json").write_text(json.dumps({"seed": seed, "episode": k,
                                                         "frames": meta}))
    kinds: dict[str, int] = {}
    for m in meta:
        kinds[m["kind"]] = kinds.get(m["kind"], 0) + 1
    return EpisodeSummary(seed=seed, split=split, frames=len(rgbs), kinds=kinds,
                          folds=tuple(folds), body_width_m=params.body_width_m,
                          wall_s=time.monotonic() - t0, error=error)


def _worker(args: tuple[int, int, str, bool]) -> EpisodeSummary:
    import torch

    torch.set_num_threads(1)
    seed, k, out, cues = args
    return record_episode(seed, k, Path(out), cues=cues)


def generate(out_dir: Path, frames: int, seed: int = 0, workers: int = 1,
             progress: bool = True, split: str | None = None, cues: bool = False) -> dict:
    """Episodes k = 0, 1, ... (seeds seed * SEED_STRIDE + k), in order, until ``frames``
    frames; the last episode is cut to make the count exact. Writes the card. ``split``: only
    the episodes k of that split (:func:`split_of_episode`), each the same as in the full
    dataset of this seed."""
    if split is not None and split not in SPLITS:
        raise PerceptionDataError(f"split {split!r}: use one of {SPLITS}")
    from tqdm import tqdm

    if frames < 1:
        raise PerceptionDataError("--frames must be at least 1")
    warn_if_unpinned("topofold data perception")
    episodes_dir = out_dir / "episodes"
    episodes_dir.mkdir(parents=True, exist_ok=True)
    for old in [*episodes_dir.glob("ep_*.npz"), *episodes_dir.glob("ep_*.json")]:
        old.unlink()  # a previous run's episodes would mix with these
    t0 = time.monotonic()
    summaries: list[EpisodeSummary] = []
    total = 0
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no shared sim state
    jobs = ((seed * SEED_STRIDE + k, k, str(out_dir), cues) for k in range(frames * 10)
            if split is None or split_of_episode(k) == split)
    bar = tqdm(total=frames, desc="perception frames", unit="frame", disable=not progress)
    with ctx.Pool(processes=max(1, workers)) as pool:
        for summary in pool.imap(_worker, jobs):  # ordered: the same episodes every run
            summaries.append(summary)
            take = min(summary.frames, frames - total)
            if take < summary.frames:
                _truncate(out_dir, summary.seed, take)
                summaries[-1] = replace(summary, frames=take)
            total += take
            bar.update(take)
            if total >= frames:
                pool.terminate()
                break
    bar.close()
    kept = {f"ep_{s.seed:09d}" for s in summaries}
    for extra in [*episodes_dir.glob("ep_*.npz"), *episodes_dir.glob("ep_*.json")]:
        if extra.stem not in kept:  # finished by a worker after the count was reached
            extra.unlink()
    wall = time.monotonic() - t0
    card = _card(out_dir, frames, seed, workers, summaries, wall, split, cues)
    (out_dir / "card.json").write_text(json.dumps(card, indent=1))
    (out_dir / "CARD.md").write_text(card_markdown(card))
    return card


def _truncate(out_dir: Path, seed: int, keep: int) -> None:
    base = out_dir / "episodes" / f"ep_{seed:09d}"
    meta = json.loads(base.with_suffix(".json").read_text())
    with np.load(base.with_suffix(".npz")) as z:
        rgb, layers = z["rgb"][:keep], z["layers"][:keep]
    np.savez_compressed(base.with_suffix(".npz"), rgb=rgb, layers=layers)
    meta["frames"] = meta["frames"][:keep]
    base.with_suffix(".json").write_text(json.dumps(meta))


def _card(out_dir: Path, frames: int, seed: int, workers: int,
          summaries: list[EpisodeSummary], wall: float, split: str | None = None,
          cues: bool = False) -> dict:
    from topofold_sim.garment import JACKET_RANGES

    kinds: dict[str, dict[str, int]] = {sp: {} for sp in SPLITS}
    for s in summaries:
        for kind, n in s.kinds.items():
            kinds[s.split][kind] = kinds[s.split].get(kind, 0) + n
    # The counts above are before the last episode's cut; recount frames per split exactly.
    per_split = {sp: sum(s.frames for s in summaries if s.split == sp) for sp in SPLITS}
    return {
        "command": f"topofold data perception --frames {frames} --seed {seed} --out {out_dir}"
                   f" --workers {workers}" + (f" --split {split}" if split else "")
                   + (" --render-cues" if cues else ""),
        "render_cues": cues,
        "frames": sum(s.frames for s in summaries),
        "episodes": len(summaries),
        "frames_per_split": per_split,
        "episodes_per_split": {sp: sum(s.split == sp for s in summaries) for sp in SPLITS},
        "kinds_per_split": kinds,
        "folds": {k: sum(k in s.folds for s in summaries)
                  for k in ("sleeve_left", "sleeve_right", "body")},
        "episodes_with_errors": [[s.seed, s.error] for s in summaries if s.error],
        "image_px": [256, 256],
        "layer_classes": list(_layer_classes()),
        "garment_ranges": {k: list(v) for k, v in JACKET_RANGES.items()},
        "held_out": {
            "body_width_m": f"body_width_m in the widest {HELD_OUT_WIDTH_FRACTION:.0%} of its "
                            "range: test only",
            "garment_hue": f"HSV hue in [{HELD_OUT_HUE[0]}, {HELD_OUT_HUE[1]}): test only"},
        "looks_per_static_state": LOOKS_PER_STATE,
        "arm_frames_per_fold": ARM_FRAMES_PER_FOLD,
        "camera_jitter": {"height_relative": CAMERA_HEIGHT_JITTER,
                          "vertical_fov_deg": CAMERA_FOV_JITTER_DEG},
        "generation_wall_s": wall,
        "frames_per_s": sum(s.frames for s in summaries) / max(wall, 1e-9),
        "workers": workers,
        # the episodes' labels and truth graphs (every position at full precision), and the
        # machine and OpenBLAS kernels that drew them (topofold/repro.py)
        "truth_digest": digest_files(sorted((out_dir / "episodes").glob("ep_*.json"))),
        "machine": machine_record(),
        "episodes_detail": [asdict(s) for s in summaries],
    }


def _layer_classes() -> tuple[str, ...]:
    from topofold_perception.types import LAYER_CLASSES

    return LAYER_CLASSES


def card_markdown(card: dict) -> str:
    fs, es = card["frames_per_split"], card["episodes_per_split"]
    return "\n".join([
        "# Perception dataset card", "",
        f"Made by `{card['command']}` in {card['generation_wall_s']:.0f} s "
        f"({card['frames_per_s']:.2f} frames/s, {card['workers']} worker(s)).", "",
        f"- frames: {card['frames']} from {card['episodes']} seeded episodes; "
        f"train {fs['train']} ({es['train']} episodes), val {fs['val']} ({es['val']}), "
        f"test {fs['test']} ({es['test']})",
        "- scenario kinds per split: " + "; ".join(
            f"{sp}: " + ", ".join(f"{k} {n}" for k, n in sorted(card['kinds_per_split'][sp]
                                                                  .items()))
            for sp in SPLITS),
        f"- folds run: {card['folds']}; episodes cut short by a sim error: "
        f"{len(card['episodes_with_errors'])}",
        f"- images {card['image_px'][0]}x{card['image_px'][1]} RGB; labels: the occlusion-layer "
        f"image ({', '.join(card['layer_classes'])}) and the GarmentTruth graph (nodes with "
        "pixel + visibility), camera intrinsics/extrinsics per frame",
        f"- looks: {card['looks_per_static_state']} random looks per static state (garment "
        "colours, stripes, table colour, light direction"
        + ("; with the render cues: trim bands and seams, occlusion shading"
           if card.get("render_cues") else "") + "); camera jitter per episode: up to "
        f"{card['camera_jitter']['height_relative']:.0%} lower, field of view up to "
        f"{card['camera_jitter']['vertical_fov_deg']}° narrower",
        f"- held out for test: {card['held_out']['body_width_m']}; "
        f"{card['held_out']['garment_hue']}",
        "- garment parameter ranges (m, deg): " + ", ".join(
            f"{k} {v[0]}-{v[1]}" for k, v in card["garment_ranges"].items()),
        f"- truth digest {card.get('truth_digest', 'not recorded')} (the episodes' JSON: "
        "two draws hold the same frames when it agrees)",
        machine_line(card.get("machine")),
        "- layout: episodes/ep_SEED.npz (rgb, layers) + ep_SEED.json (kind, split, camera, look,"
        " truth per frame)", ""])


def _episode_files(data_dir: Path) -> list[Path]:
    files = sorted((Path(data_dir) / "episodes").glob("ep_*.json"))
    if not files:
        raise PerceptionDataError(
            f"{data_dir} holds no perception episodes (episodes/ep_*.json); make them with "
            f"`topofold data perception --frames N --out {data_dir}`")
    return files


def read_frames(data_dir: Path, split: str | None = None) -> Iterator[PerceptionFrame]:
    """The frames of ``split`` (all splits if None), in episode and frame order."""
    if split is not None and split not in SPLITS:
        raise PerceptionDataError(f"split {split!r}: use one of {SPLITS}")
    for meta_path in _episode_files(data_dir):
        meta = json.loads(meta_path.read_text())
        frames = [f for f in meta["frames"] if split is None or f["split"] == split]
        if not frames:
            continue
        with np.load(meta_path.with_suffix(".npz")) as z:
            rgb, layers = z["rgb"], z["layers"]
        for i, f in enumerate(meta["frames"]):
            if split is not None and f["split"] != split:
                continue
            yield PerceptionFrame(rgb=rgb[i], layers=layers[i],
                                  truth=decode(json.dumps(f["truth"]), GarmentTruth),
                                  camera=_camera_from_dict(f["camera"]), seed=int(meta["seed"]),
                                  kind=f["kind"], split=f["split"])


@dataclass(frozen=True)
class ArraySplit:
    """One split loaded for training: images and labels as arrays, keypoints as lists.

    ``rgb`` [F, H, W, 3] uint8, ``layers`` [F, H, W] uint8, ``keypoints`` per frame a
    [K, 3] float array (u px, v px, type index into KEYPOINT_TYPES) of the visible nodes,
    ``kinds`` per frame."""

    rgb: np.ndarray
    layers: np.ndarray
    keypoints: list[np.ndarray]
    kinds: list[str]


def load_arrays(data_dir: Path, split: str, size_px: int | None = None,
                limit: int = 0) -> ArraySplit:
    """The frames of ``split`` as arrays, images resized to ``size_px`` (area average) and
    keypoints scaled to match; no schema validation (fast path for training)."""
    import cv2

    from topofold_perception.types import KEYPOINT_TYPES

    rgbs, layers, kps, kinds = [], [], [], []
    type_index = {t: i for i, t in enumerate(KEYPOINT_TYPES)}
    for meta_path in _episode_files(data_dir):
        meta = json.loads(meta_path.read_text())
        if not any(f["split"] == split for f in meta["frames"]):
            continue
        with np.load(meta_path.with_suffix(".npz")) as z:
            rgb_all, layers_all = z["rgb"], z["layers"]
        for i, f in enumerate(meta["frames"]):
            if f["split"] != split:
                continue
            rgb, lab = rgb_all[i], layers_all[i]
            scale = 1.0
            if size_px is not None and size_px != rgb.shape[0]:
                scale = size_px / rgb.shape[0]
                rgb = cv2.resize(rgb, (size_px, size_px), interpolation=cv2.INTER_AREA)
                lab = cv2.resize(lab, (size_px, size_px), interpolation=cv2.INTER_NEAREST)
            pts = [(n["pixel"][0] * scale, n["pixel"][1] * scale, type_index[n["type"]])
                   for n in f["truth"]["nodes"] if n["visible"] and n.get("pixel") is not None]
            rgbs.append(rgb)
            layers.append(lab)
            kps.append(np.asarray(pts, dtype=np.float32).reshape(-1, 3))
            kinds.append(f["kind"])
            if limit and len(rgbs) >= limit:
                break
        if limit and len(rgbs) >= limit:
            break
    if not rgbs:
        raise PerceptionDataError(f"no {split} frames in {data_dir}")
    return ArraySplit(rgb=np.stack(rgbs), layers=np.stack(layers), keypoints=kps, kinds=kinds)
