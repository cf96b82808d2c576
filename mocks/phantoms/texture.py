"""Tissue patterns and per-vertex colours of the phantoms (seeded, deterministic).

Colours are the painted-vinyl look of the VATA models under neutral light (sRGB). Shading is not
baked in: the simulated cameras light the scene themselves.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from woundscan.mocks.phantoms.geometry import smooth_noise, smoothstep
from woundscan.mocks.scene import LABEL_FIBRIN, LABEL_GRANULATION, LABEL_NECROSIS

TISSUE_RGB = {
    LABEL_GRANULATION: (178, 40, 50),
    LABEL_FIBRIN: (224, 196, 110),
    LABEL_NECROSIS: (54, 38, 32),
}
SKIN_RGB = {"seymour": (226, 184, 160), "vinnie": (216, 172, 148)}
SHEET_RGB = (186, 206, 222)  # pale blue hospital sheet
PILLOW_RGB = (234, 234, 228)
ERYTHEMA_RGB = (214, 134, 124)  # inflamed periwound skin
HEMOSIDERIN_RGB = (172, 118, 96)  # venous staining of the gaiter area
LIPODERMATOSCLEROSIS_RGB = (160, 96, 80)
CALLUS_RGB = (238, 224, 188)

# (fibrin quantile, necrosis quantile, wall slough) per pattern: fractions of the wound's vertices
PATTERNS = {
    "stage4": dict(fibrin=0.22, necrosis=0.10, wall_slough=True, fibrin_scale=0.012, necrosis_scale=0.025),
    "stage3": dict(fibrin=0.20, necrosis=0.0, wall_slough=False, fibrin_scale=0.008, necrosis_scale=0.02),
    "dehisced": dict(fibrin=0.28, necrosis=0.04, wall_slough=False, fibrin_scale=0.010, necrosis_scale=0.02),
    "venous": dict(fibrin=0.38, necrosis=0.0, wall_slough=False, fibrin_scale=0.008, necrosis_scale=0.02),
    "venous_small": dict(fibrin=0.25, necrosis=0.0, wall_slough=False, fibrin_scale=0.006, necrosis_scale=0.02),
    "neuropathic": dict(fibrin=0.30, necrosis=0.0, wall_slough=True, fibrin_scale=0.004, necrosis_scale=0.02),
}


def assign_tissue(pattern: str, xyz: NDArray, depth: NDArray, is_wall: NDArray, rng: np.random.Generator) -> NDArray:
    """Tissue label (1..3) of each cavity vertex: granulation bed, fibrin/slough patches, a necrotic
    patch on the floor — fractions fixed per pattern, shapes from seeded noise."""
    p = PATTERNS[pattern]
    lab = np.full(len(xyz), LABEL_GRANULATION, dtype=np.int32)
    n1 = smooth_noise(xyz, rng, p["fibrin_scale"])
    n2 = smooth_noise(xyz, rng, p["necrosis_scale"])
    if p["wall_slough"]:
        # slough collects on the upper walls
        rel = depth / max(float(depth.max()), 1e-9)
        n1 = n1 + 0.8 * (is_wall & (rel < 0.45))
    if p["fibrin"] > 0:
        lab[n1 >= np.quantile(n1, 1.0 - p["fibrin"])] = LABEL_FIBRIN
    if p["necrosis"] > 0:
        floor = ~is_wall
        if floor.any():
            q = float(np.clip(1.0 - p["necrosis"] / max(floor.mean(), 1e-9), 0.0, 1.0))
            thr = np.quantile(n2[floor], q)
            lab[floor & (n2 >= thr)] = LABEL_NECROSIS
    return lab


def tint(base: NDArray, target, weight: NDArray) -> NDArray:
    w = np.clip(weight, 0.0, 1.0)[:, None]
    return base * (1 - w) + np.asarray(target, dtype=np.float64)[None, :] * w


def tissue_colors(labels: NDArray, xyz: NDArray, rng: np.random.Generator) -> NDArray:
    out = np.empty((len(labels), 3))
    for lab, rgb in TISSUE_RGB.items():
        out[labels == lab] = rgb
    mottle = smooth_noise(xyz, rng, 0.004)
    out *= (1.0 + 0.07 * mottle)[:, None]
    out += rng.normal(0.0, 4.0, size=out.shape)
    return out


def skin_colors(xyz: NDArray, tone: str, is_body: NDArray, is_pillow: NDArray, rim_dist: NDArray,
                rng: np.random.Generator, *, erythema_m: float = 0.004, staining: float = 0.0) -> NDArray:
    out = np.empty((len(xyz), 3))
    out[:] = SHEET_RGB
    out[is_pillow] = PILLOW_RGB
    skin = np.asarray(SKIN_RGB[tone], dtype=np.float64)
    mottle = smooth_noise(xyz, rng, 0.03)
    out[is_body] = skin[None, :] * (1.0 + 0.045 * mottle[is_body])[:, None]
    if staining > 0:
        stain = smoothstep((smooth_noise(xyz, rng, 0.025) + 0.2) / 1.2) * smoothstep(1.0 - rim_dist / 0.05)
        out[is_body] = tint(out[is_body], HEMOSIDERIN_RGB, staining * stain[is_body])
    if erythema_m > 0:
        ery = 0.55 * smoothstep(1.0 - rim_dist / erythema_m)
        out[is_body] = tint(out[is_body], ERYTHEMA_RGB, ery[is_body])
    # sheet folds/shadows are geometry's job; here only fine speckle
    out += rng.normal(0.0, 3.0, size=out.shape)
    return out


def to_uint8(rgb: NDArray) -> NDArray[np.uint8]:
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
