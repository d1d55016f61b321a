"""Randomised looks of the bench for perception data: garment colours and texture, table colour,
light direction. Colours come from a seeded generator; the texture is drawn in the canonical
(u, v) square (``garment.texture_coordinates``), so body and sleeves can differ."""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from topofold_sim.garment import JacketParams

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


DEFAULT_APPEARANCE = Appearance()


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


def sample_appearance(rng: np.random.Generator) -> Appearance:
    """A random but always legible look: the garment contrasts with the table."""
    hue = float(rng.uniform())
    body = _hsv(hue, rng.uniform(0.4, 0.9), rng.uniform(0.45, 0.9))
    sleeve = body if rng.random() < 0.7 else _hsv(hue + rng.uniform(0.2, 0.8),
                                                    rng.uniform(0.4, 0.9), rng.uniform(0.45, 0.9))
    table = _hsv(hue + 0.5 + rng.uniform(-0.15, 0.15), rng.uniform(0.0, 0.3),
                 rng.uniform(0.25, 0.6))
    period = 0.0 if rng.random() < 0.6 else float(rng.uniform(0.02, 0.06))
    light = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), 1.0)
    return Appearance(body_rgb=body, sleeve_rgb=sleeve, stripe_rgb=_hsv(hue, 0.1, 0.95),
                      stripe_period_m=period, table_rgb=table, light_direction=light)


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
    return np.clip(img, 0.0, 1.0)


def garment_texture(params: JacketParams, look: Appearance, path: Path) -> Path:
    """Write the garment's texture PNG (see :func:`texture_image`) and return its path."""
    bgr = (texture_image(params, look)[..., ::-1] * 255).astype(np.uint8)
    cv2.imwrite(str(path), bgr)
    return path
