"""The per-frame node tracker: pyramidal Lucas-Kanade with a forward-backward check.

Every node of the last observed graph is tracked from the previous image to the current one
(``cv2.calcOpticalFlowPyrLK``) and back again; a node whose backward track does not return to
within ``fb_max_px`` of where it started, whose LK status fails, or whose patch no longer looks
like the node's patch when it was last seen and when it was seeded (normalised
cross-correlation, or the mean colour of a flat patch: an occluder moving coherently, like the
arm, passes the forward-backward check), is occluded:
it keeps its last position, is marked not visible, and on the next frames is tracked from the
image it was last seen in, or found again by matching its last-seen patch within
``search_px`` of where it was held (re-acquired when the checks pass again and it lies
within ``max_reacquire_px`` of where it was held). Confidence is
``exp(-fb_error / fb_max_px)`` (0 when occluded). :meth:`NodeTracker.seed` starts over from a new
observed graph (after every extraction).

:func:`tracked_graph` turns tracks plus the observed graph they belong to into an updated
TopoGraph (source ``tracked``): positions from the tracked pixels on the table plane at each
node's observed height, velocities from the last tracked positions, edge lengths and stretches
recomputed (d_ij kept as the largest length seen), outline points and region centres moved with
their nodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from msgs_json import GraphEdge, GraphNode, NodeTrack, NodeTracks, TopoGraph
from topofold_perception.types import REFERENCE_IMAGE_PX, CameraModel, scaled_settings


@dataclass(frozen=True)
class TrackerConfig:
    """Lucas-Kanade and occlusion-check settings, in pixels of an image of ``reference_px`` x
    ``reference_px`` (the sim camera's and the network's input). A camera of another size
    scales the windows and pixel distances (:meth:`for_image`, which :class:`NodeTracker`
    applies); ``reference_px`` 0: no scaling."""

    window_px: int = 21
    pyramid_levels: int = 1  # deeper, the windows at 256 px take in the moving arm
    max_iterations: int = 30
    epsilon_px: float = 0.01
    fb_max_px: float = 1.5  # forward-backward error above which a node is occluded
    min_eigen: float = 1e-4  # LK's minimum eigenvalue threshold (textureless windows fail)
    # Appearance check against the node's patch when it was last seen: an occluder that moves
    # coherently (the arm) passes the forward-backward check and would carry the node away.
    patch_px: int = 21  # side of the compared patch (odd)
    search_px: int = 0  # a lost node is looked for this far around where it was held (0: there;
    # wider finds the arm or a neighbouring fold as often as the node: measured on sim folds)
    min_ncc: float = 0.85  # normalised cross-correlation of a textured patch
    max_colour_diff: float = 15.0  # mean absolute rgb difference (0..255) of a flat patch
    flat_patch_std: float = 3.0  # a reference patch below this grey std counts as flat
    # ... and against the patch when the node was seeded. A flap swept over a node that
    # stays drags its window with it a little on every frame (each frame's patch like the
    # last), away from how the node looked: 0.7 let that through (10 px off on seed 0 with
    # the render cues); 0.9 holds the node instead (docs/results/perception.md, session 19).
    min_seed_ncc: float = 0.9
    max_seed_colour_diff: float = 20.0
    # A lost node found again farther than this from where it was held stays lost (0: no
    # limit). Fabric under an occluder mostly stays where it was (seed 90000's folds: a truth
    # node hidden 2-20 ticks comes back within 4.4 px at p90), while Lucas-Kanade from the
    # image a node was last seen in can land on like fabric a fold's width away (28 px, and
    # held there for a whole fold). 8 px at the sim's 256 px: chosen on folds 90000..90003
    # (docs/results/perception.md, session 27); scaled with the image (reference_px).
    max_reacquire_px: float = 8.0
    reference_px: int = REFERENCE_IMAGE_PX

    def __post_init__(self) -> None:
        for name in ("window_px", "patch_px"):
            if getattr(self, name) < 3 or getattr(self, name) % 2 == 0:
                raise ValueError(f"{name} must be odd and >= 3, got {getattr(self, name)}")
        if not 0 <= self.pyramid_levels <= 6 or self.max_iterations < 1:
            raise ValueError("pyramid_levels must be in 0..6 and max_iterations >= 1")
        if self.search_px < 0 or self.max_reacquire_px < 0:
            raise ValueError(f"search_px and max_reacquire_px must be >= 0, got "
                             f"{self.search_px} and {self.max_reacquire_px}")
        if self.fb_max_px <= 0 or self.epsilon_px <= 0 or self.min_eigen <= 0:
            raise ValueError("fb_max_px, epsilon_px and min_eigen must be > 0")
        if not (-1 <= self.min_ncc <= 1 and -1 <= self.min_seed_ncc <= 1) or \
                self.max_colour_diff <= 0 or self.max_seed_colour_diff <= 0 or \
                self.flat_patch_std < 0:
            raise ValueError("NCC thresholds in [-1, 1], colour differences > 0 and "
                             "flat_patch_std >= 0 needed")
        if self.reference_px < 0:
            raise ValueError(f"reference_px {self.reference_px} must be >= 0 (0: no scaling)")

    def for_image(self, width: int, height: int) -> TrackerConfig:
        """These settings for a ``width`` x ``height`` image: windows (kept odd), the search
        radius and the pixel distances times :func:`pixel_scale` (itself at the reference
        size, or with ``reference_px`` 0)."""
        return scaled_settings(self, width, height, odd=("window_px", "patch_px"),
                               whole=("search_px",),
                               lengths=("fb_max_px", "epsilon_px", "max_reacquire_px"))


def to_gray(image: np.ndarray) -> np.ndarray:
    """[H, W] uint8 grey image of an [H, W, 3] rgb8 or [H, W] mono8 image."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
        raise ValueError(f"expected a non-empty uint8 rgb or mono image, got shape "
                         f"{image.shape} dtype {image.dtype}")
    if image.ndim == 2:
        return image
    if image.shape[2] != 3:
        raise ValueError(f"expected 3 colour channels, got {image.shape[2]}")
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class NodeTracker:
    """Tracks the nodes of the last observed graph from image to image (see module docs)."""

    def __init__(self, camera: CameraModel, cfg: TrackerConfig | None = None) -> None:
        self.camera = camera
        self.cfg = (cfg or TrackerConfig()).for_image(camera.width, camera.height)
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                          self.cfg.max_iterations, self.cfg.epsilon_px)
        self._graph: TopoGraph | None = None
        self._prev: np.ndarray | None = None
        self._ids: list[int] = []
        self._uv = np.zeros((0, 2), np.float32)
        self._visible = np.zeros(0, bool)
        self._confidence = np.zeros(0)
        self._reference: list[np.ndarray] = []
        self._seed_patch: list[np.ndarray] = []
        self._last_seen: list[np.ndarray] = []  # per node, the last image it was visible in

    def _patch(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        w = self.cfg.patch_px
        return cv2.getRectSubPix(rgb, (w, w), (float(uv[0]), float(uv[1]))).astype(np.float32)

    def _reacquire(self, k: int, rgb: np.ndarray) -> np.ndarray | None:
        """Where node k's last-seen patch matches best within ``search_px`` of its held
        position (normalised cross-correlation, subpixel by a parabola), if it matches; a
        flat patch cannot be told from its surroundings and is left to Lucas-Kanade."""
        ref = self._reference[k].mean(axis=2)
        if ref.std() < self.cfg.flat_patch_std:
            return None
        r, half = self.cfg.search_px, self.cfg.patch_px // 2
        centre = self._uv[k]
        side = 2 * (r + half) + 1
        area = cv2.getRectSubPix(rgb, (side, side), (float(centre[0]), float(centre[1])))
        score = cv2.matchTemplate(area.astype(np.float32).mean(axis=2), ref.astype(np.float32),
                                  cv2.TM_CCOEFF_NORMED)
        y, x = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[y, x] < self.cfg.min_ncc:
            return None

        def offset(lo: float, mid: float, hi: float) -> float:
            den = lo - 2 * mid + hi
            return 0.0 if abs(den) < 1e-9 else float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))

        dx = offset(score[y, x - 1], score[y, x], score[y, x + 1]) \
            if 0 < x < score.shape[1] - 1 else 0.0
        dy = offset(score[y - 1, x], score[y, x], score[y + 1, x]) \
            if 0 < y < score.shape[0] - 1 else 0.0
        return (centre + np.array([x + dx - r, y + dy - r])).astype(np.float32)

    def _looks_like_last(self, ks: np.ndarray, patches: np.ndarray) -> np.ndarray:
        """Per node of ``ks``, whether its patch of ``patches`` [K, w, w, 3] shows the node's
        fabric as it was when last seen, and not too unlike it was when seeded (a slow change
        may be the fabric's, a large one is not). [K] bool."""
        c = self.cfg
        last = np.stack([self._reference[k] for k in ks])
        seeded = np.stack([self._seed_patch[k] for k in ks])
        return (self._similar(last, patches, c.min_ncc, c.max_colour_diff)
                & self._similar(seeded, patches, c.min_seed_ncc, c.max_seed_colour_diff))

    def _similar(self, ref: np.ndarray, patch: np.ndarray, min_ncc: float,
                 max_colour_diff: float) -> np.ndarray:
        """[K] bool for patches [K, w, w, 3] against references of the same shape: their
        grey levels' normalised cross-correlation reaches ``min_ncc``, or, where a reference
        is flat (no texture to correlate), their mean colours differ by at most
        ``max_colour_diff``. All K at once (per patch, the small array operations' overhead
        was most of the tracker's time)."""
        ref_grey, now_grey = ref.mean(axis=3), patch.mean(axis=3)
        flat = ref_grey.std(axis=(1, 2)) < self.cfg.flat_patch_std
        colour = np.abs(patch.mean(axis=(1, 2)) - ref.mean(axis=(1, 2))).mean(axis=1) \
            <= max_colour_diff
        a = ref_grey - ref_grey.mean(axis=(1, 2), keepdims=True)
        b = now_grey - now_grey.mean(axis=(1, 2), keepdims=True)
        ncc = (a * b).sum(axis=(1, 2)) / (np.sqrt((a * a).sum(axis=(1, 2))
                                                  * (b * b).sum(axis=(1, 2))) + 1e-6)
        return np.where(flat, colour, ncc >= min_ncc)

    @property
    def graph(self) -> TopoGraph | None:
        """The observed graph the tracks belong to."""
        return self._graph

    def seed(self, graph: TopoGraph, image: np.ndarray) -> None:
        """Start over from ``graph`` (its nodes' pixels) observed in ``image``."""
        gray = to_gray(image)
        if gray.shape != (self.camera.height, self.camera.width):
            raise ValueError(f"image is {gray.shape[1]}x{gray.shape[0]}, the camera "
                             f"{self.camera.width}x{self.camera.height}")
        nodes = [n for n in graph.nodes if n.pixel is not None]
        self._graph = graph
        self._prev = gray
        self._ids = [n.id for n in nodes]
        self._uv = np.array([n.pixel for n in nodes], np.float32).reshape(-1, 2)
        self._visible = np.array([n.visible for n in nodes], bool)
        self._confidence = self._visible.astype(float)
        rgb = _as_rgb(image)
        self._reference = [self._patch(rgb, uv) for uv in self._uv]
        self._seed_patch = list(self._reference)
        self._last_seen = [gray] * len(self._ids)

    def _lk(self, a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray,
                                                                          np.ndarray]:
        c = self.cfg
        out, status, _ = cv2.calcOpticalFlowPyrLK(
            a, b, pts.reshape(-1, 1, 2), None, winSize=(c.window_px, c.window_px),
            maxLevel=c.pyramid_levels, criteria=self._criteria,
            minEigThreshold=c.min_eigen)
        return out.reshape(-1, 2), status.reshape(-1).astype(bool)

    def update(self, image: np.ndarray, stamp_ns: int = 0, seq: int = 0) -> NodeTracks:
        """Track every node into ``image``; tracks of graph ``graph.seq``."""
        if self._graph is None or self._prev is None:
            raise RuntimeError("NodeTracker.update() before seed(): no observed graph yet")
        gray = to_gray(image)
        if gray.shape != self._prev.shape:
            raise ValueError(f"image is {gray.shape[1]}x{gray.shape[0]}, the tracked images "
                             f"{self._prev.shape[1]}x{self._prev.shape[0]}")
        n = len(self._ids)
        if n:
            # a visible node is tracked from the previous image, an occluded one from the
            # image it was last seen in (where it still looks as it should)
            fwd = np.zeros((n, 2), np.float32)
            fb = np.full(n, np.inf)
            ok = np.zeros(n, bool)
            sources: dict[int, tuple[np.ndarray, list[int]]] = {}
            for k in range(n):
                src = self._prev if self._visible[k] else self._last_seen[k]
                sources.setdefault(id(src), (src, []))[1].append(k)
            for src, ks in sources.values():
                f, ok_f = self._lk(src, gray, self._uv[ks])
                back, ok_b = self._lk(gray, src, f)
                fwd[ks], ok[ks] = f, ok_f & ok_b
                fb[ks] = np.linalg.norm(back - self._uv[ks], axis=1)
            h, w = gray.shape
            inside = (fwd[:, 0] >= 0) & (fwd[:, 0] <= w) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h)
            good = ok & inside & (fb <= self.cfg.fb_max_px)
            rgb = _as_rgb(image)
            patches: dict[int, np.ndarray] = {}
            ks = np.nonzero(good)[0]
            for k in ks:
                patches[k] = self._patch(rgb, fwd[k])
            if len(ks):
                good[ks] = self._looks_like_last(ks, np.stack([patches[k] for k in ks]))
            for k in np.nonzero(~good & ~self._visible)[0]:  # lost: look for it nearby
                found = self._reacquire(k, rgb)
                if found is not None:
                    fwd[k], patches[k], fb[k] = found, self._patch(rgb, found), 0.0
                    good[k] = self._looks_like_last(np.array([k]), patches[k][None])[0]
            if self.cfg.max_reacquire_px > 0:
                jump = np.linalg.norm(fwd - self._uv, axis=1)
                good &= self._visible | (jump <= self.cfg.max_reacquire_px)
            self._uv = np.where(good[:, None], fwd, self._uv).astype(np.float32)
            self._visible = good
            self._confidence = np.where(good, np.exp(-fb / self.cfg.fb_max_px), 0.0)
            for k in np.nonzero(good)[0]:
                self._last_seen[k] = gray
                self._reference[k] = patches[k]
        self._prev = gray
        return self.tracks(stamp_ns, seq)

    def tracks(self, stamp_ns: int = 0, seq: int = 0) -> NodeTracks:
        """The current tracks as a NodeTracks message (3D on the table plane at each node's
        observed height)."""
        assert self._graph is not None
        heights = {n.id: n.h for n in self._graph.nodes}
        points = self.camera.pixel_to_table(self._uv.astype(float),
                                            np.array([heights[i] for i in self._ids]))
        out = []
        for k, nid in enumerate(self._ids):
            uv, p = self._uv[k].astype(float), points[k]
            out.append(NodeTrack(node_id=nid, pixel=(float(uv[0]), float(uv[1])),
                                 p=(float(p[0]), float(p[1]), float(p[2])),
                                 visible=bool(self._visible[k]),
                                 confidence=float(np.clip(self._confidence[k], 0.0, 1.0))))
        return NodeTracks(stamp_ns=stamp_ns, frame_id="camera_color_optical", seq=seq,
                          graph_seq=self._graph.seq, tracks=tuple(out))


def _as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image


def tracked_graph(graph: TopoGraph, tracks: NodeTracks, camera: CameraModel,
                  previous: TopoGraph | None = None, seq: int = 0) -> TopoGraph:
    """``graph`` (the observed graph of ``tracks.graph_seq``) moved to the tracked pixels.

    Nodes without a track keep their position and are not visible. Velocities (m/s) come from
    ``previous`` (the last tracked graph, same nodes) and the stamps; zero without one."""
    if tracks.graph_seq != graph.seq:
        raise ValueError(f"tracks of graph {tracks.graph_seq} cannot move graph {graph.seq}")
    by_id = {t.node_id: t for t in tracks.tracks}
    prev = {n.id: n for n in previous.nodes} if previous is not None else {}
    dt = ((tracks.stamp_ns - previous.stamp_ns) * 1e-9) if previous is not None else 0.0
    moved: dict[int, np.ndarray] = {}
    nodes = []
    for n in graph.nodes:
        t = by_id.get(n.id)
        if t is None:
            p, pixel, visible = np.asarray(n.p), n.pixel, False
        else:
            p = camera.pixel_to_table(np.asarray(t.pixel)[None], n.h)[0]
            pixel, visible = t.pixel, t.visible
        moved[n.id] = p - np.asarray(n.p)
        velocity = ((p - np.asarray(prev[n.id].p)) / dt if n.id in prev and dt > 0
                    else np.zeros(3))
        nodes.append((n, p, pixel, visible, velocity))
    region_shift = {r.id: np.mean([moved[i] for i in r.nodes], axis=0) if r.nodes
                    else np.zeros(3) for r in graph.regions}
    out_nodes = []
    for n, p, pixel, visible, velocity in nodes:
        shift = (np.mean([region_shift[r] for r in n.regions], axis=0) if n.regions
                 else moved[n.id])
        out_nodes.append(GraphNode(id=n.id, type=n.type, p=_vec(p), velocity=_vec(velocity),
                                   h=n.h, p_c=_vec(np.asarray(n.p_c) + shift),
                                   regions=n.regions, pixel=pixel, visible=visible))
    pos = {n.id: np.asarray(n.p) for n in out_nodes}
    edges = []
    for e in graph.edges:
        length = float(np.linalg.norm(pos[e.source] - pos[e.target]))
        d_ij = max(e.d_ij, length, 1e-9)
        shift = (moved[e.source] + moved[e.target]) / 2
        edges.append(GraphEdge(source=e.source, target=e.target, length=length,
                               stretch=length / d_ij, d_ij=d_ij,
                               p_ij=_vec(np.asarray(e.p_ij) + shift), r_ij=e.r_ij))
    return TopoGraph(stamp_ns=tracks.stamp_ns, frame_id="table", seq=seq, source="tracked",
                     nodes=tuple(out_nodes), edges=tuple(edges), regions=graph.regions)


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
