"""Randomised looks of the bench for perception data: garment colours and texture, table colour,
light direction. Colours come from a seeded generator; the texture is drawn in the canonical
(u, v) square (``garment.texture_coordinates``), so body and sleeves can differ.

The texture carries a jacket's **trim**: a darker band along the hem, the cuffs and the
collar (ribbing) and a seam line along the other outline edges and round the armholes. A
real jacket has them, and they are what shows where one flat layer ends on another of the
same colour (a sleeve laid over the body); without them such a layer's edge has no colour
step at all in the image (see ``topofold_sim.render``). The trim and the occlusion shading
are the **render cues**, off in the default look (``sample_appearance(rng, cues=True)``)."""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from topofold_sim.garment import JacketParams, right_half_outline

TEXTURE_PX = 256


@dataclass(frozen=True)
class Appearance:
    """Colours are RGB in [0, 1]; ``stripe_period_m`` 0 means plain fabric."""

    body_rgb: tuple[float, float, float] = (0.80, 0.22, 0.20)
    sleeve_rgb: tuple[float, float, float] = (0.80, 0.22, 0.20)
    stripe_rgb: tuple[float, float, float] = (0.95, 0.95, 0.90)
    stripe_period_m: float = 0.0
    table_rgb: tuple[float, float, float] = (0.55, 0.45, 0.35)
    light_direction: tuple[float, float, float] = (0.3, 0.4, 1.0)
    # Trim: the band's width (m) along the hem, cuffs and collar and its brightness factor;
    # the seams' brightness factor (lines SEAM_WIDTH_M wide). 1.0 = no trim.
    band_width_m: float = 0.02
    band_shade: float = 1.0
    seam_shade: float = 1.0
    # Ambient occlusion's strength (``render.occlusion``): the most light it takes; 0 = off.
    occlusion: float = 0.0


SEAM_WIDTH_M = 0.01
# Outline segments (garment.right_half_outline) drawn as a band and as a seam; the centre
# line (the front opening) is not drawn: front and back share the texture.
BAND_SEGMENTS = ("hem", "cuff", "neckline")
SEAM_SEGMENTS = ("side", "sleeve_under", "sleeve_top", "shoulder")


DEFAULT_APPEARANCE = Appearance()


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


# The render cues' settings of ``sample_appearance(rng, cues=True)`` other than the trim's
# seeded band width and shades.
CUE_OCCLUSION = 0.45


def sample_appearance(rng: np.random.Generator, cues: bool = False) -> Appearance:
    """A random but always legible look: the garment contrasts with the table. ``cues``:
    with the trim and the occlusion shading (off by default: the committed perception weights
    were trained on frames without them, and the tracker drifts when a lifted hem's band
    sweeps past the nodes, docs/results/perception.md)."""
    hue = float(rng.uniform())
    body = _hsv(hue, rng.uniform(0.4, 0.9), rng.uniform(0.45, 0.9))
    sleeve = body if rng.random() < 0.7 else _hsv(hue + rng.uniform(0.2, 0.8),
                                                    rng.uniform(0.4, 0.9), rng.uniform(0.45, 0.9))
    table = _hsv(hue + 0.5 + rng.uniform(-0.15, 0.15), rng.uniform(0.0, 0.3),
                 rng.uniform(0.25, 0.6))
    period = 0.0 if rng.random() < 0.6 else float(rng.uniform(0.02, 0.06))
    light = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), 1.0)
    look = Appearance(body_rgb=body, sleeve_rgb=sleeve, stripe_rgb=_hsv(hue, 0.1, 0.95),
                      stripe_period_m=period, table_rgb=table, light_direction=light)
    if not cues:
        return look
    # The trim from a generator seeded by the draws above, so that ``rng`` is consumed as
    # without cues (every seeded scenario and dataset episode keeps its garment and states).
    trim = np.random.default_rng([int(hue * 2**32), int(abs(light[0]) * 2**32)])
    return replace(look, band_width_m=float(trim.uniform(0.012, 0.03)),
                   band_shade=float(trim.uniform(0.65, 0.88)),
                   seam_shade=float(trim.uniform(0.55, 0.8)), occlusion=CUE_OCCLUSION)


def texture_image(params: JacketParams, look: Appearance) -> np.ndarray:
    """The garment's texture [TEXTURE_PX, TEXTURE_PX, 3] RGB in [0, 1] over the canonical
    (u, v) square, 1 m wide; row 0 is v = +0.5 (texture coordinate t = 1)."""
    n = TEXTURE_PX
    u = (np.arange(n) + 0.5) / n - 0.5  # metres
    uu, vv = np.meshgrid(u, u[::-1])
    sleeve = np.abs(uu) > params.body_width_m / 2
    img = np.where(sleeve[..., None], np.array(look.sleeve_rgb), np.array(look.body_rgb))
    if look.stripe_period_m > 0:
        stripes = (np.floor(vv / look.stripe_period_m) % 2) == 0
        img = np.where(stripes[..., None], 0.7 * img + 0.3 * np.array(look.stripe_rgb), img)
    if look.band_shade < 1.0 or look.seam_shade < 1.0:
        img = img * trim_factor(params, look)[..., None]
    return np.clip(img, 0.0, 1.0)


def trim_factor(params: JacketParams, look: Appearance) -> np.ndarray:
    """[TEXTURE_PX, TEXTURE_PX] brightness factor of the trim (1 elsewhere): bands along the
    hem, cuffs and collar, seam lines along the sides, sleeves and shoulders and round each
    armhole (armpit to shoulder), both halves."""
    n = TEXTURE_PX
    scale = 16  # cv2's sub-pixel bits: 4, so 16 per texel
    canvas = np.full((n, n), 255, dtype=np.uint8)
    outline = right_half_outline(params)

    def px(point: tuple[float, float], mirror: bool) -> tuple[int, int]:
        u, v = (-point[0] if mirror else point[0]), point[1]
        return (int(round(((u + 0.5) * n - 0.5) * scale)),
                int(round(((0.5 - v) * n - 0.5) * scale)))

    def draw(a: str, b: str, shade: float, width_m: float) -> None:
        value = int(round(255 * np.clip(shade, 0.0, 1.0)))
        thick = max(1, int(round(2 * width_m * n)))  # centred on the edge: half inside
        for mirror in (False, True):
            cv2.line(canvas, px(outline.points[a], mirror), px(outline.points[b], mirror),
                     value, thick, cv2.LINE_AA, shift=4)

    for kind, a, b in outline.segments:
        if kind in BAND_SEGMENTS:
            draw(a, b, look.band_shade, look.band_width_m)
        elif kind in SEAM_SEGMENTS:
            draw(a, b, look.seam_shade, SEAM_WIDTH_M / 2)
    draw("armpit", "shoulder", look.seam_shade, SEAM_WIDTH_M / 2)
    return canvas.astype(np.float64) / 255.0


def garment_texture(params: JacketParams, look: Appearance, path: Path) -> Path:
    """Write the garment's texture PNG (see :func:`texture_image`) and return its path."""
    bgr = (texture_image(params, look)[..., ::-1] * 255).astype(np.uint8)
    cv2.imwrite(str(path), bgr)
    return path
