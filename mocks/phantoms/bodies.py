"""Body heightfields on the mattress (body frame: mattress top z = 0, patient along y, metres).

Shapes are smooth closed-form functions so the skin is smooth at any mesh resolution and the
virtual skin over a wound is simply the same function. Steep flanks are kept finite (a
heightfield cannot be vertical); the underside of a limb is hidden by the bed anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.mocks.phantoms.geometry import radius_profile, smax, smoothstep


def _softplus(x: NDArray, w: float) -> NDArray:
    return w * np.logaddexp(0.0, x / w)


def _rounded_block(x, y, cx, cy, ax, ay, height, edge, power=4.0, below=0.0):
    """A flat-topped block with smooth sides ``edge`` (relative) wide: pillows, the foot.

    ``below`` > 0 lets it sink that far under the mattress outside its footprint, so a smooth
    maximum with other shapes does not leave a plateau where both are zero.
    """
    r = (np.abs((x - cx) / ax) ** power + np.abs((y - cy) / ay) ** power) ** (1.0 / power)
    return height * smoothstep((1.0 - r) / edge) - below * smoothstep((r - 1.0) / 0.5)


@dataclass(frozen=True)
class Bump:
    """A Gaussian bump on the skin (hip, buttock, calf muscle, a raised lesion)."""

    x: float
    y: float
    sx: float
    sy: float
    amp: float

    def __call__(self, x, y):
        return self.amp * np.exp(-0.5 * (((x - self.x) / self.sx) ** 2 + ((y - self.y) / self.sy) ** 2))


@dataclass(frozen=True)
class Torso:
    """A lower torso lying on the mattress (Seymour II): superelliptic cross-section along y."""

    x0: float
    y0: float
    half_width: float = 0.19
    height: float = 0.185
    power: float = 2.1
    y_lo: float = -0.32
    y_hi: float = 0.30
    flank_u: float = 0.9  # beyond |u| = flank_u the flank continues straight (finite slope)
    bumps: tuple[Bump, ...] = ()

    def body(self, x, y):
        u = np.abs((x - self.x0) / self.half_width)
        p = self.power
        um = self.flank_u
        core = (1.0 - np.minimum(u, um) ** p) ** (1.0 / p)
        # value and slope of the profile at um, for the straight continuation
        fm = (1.0 - um ** p) ** (1.0 / p)
        dfm = -um ** (p - 1) * (1.0 - um ** p) ** (1.0 / p - 1.0)
        prof = np.where(u <= um, core, fm + dfm * (u - um))
        dy = y - self.y0
        # rounded ends (waist, thighs) rather than a cut-off block
        ends = smoothstep((self.y_hi - dy) / 0.12) * smoothstep((dy - self.y_lo) / 0.12)
        z = self.height * prof * (0.35 + 0.65 * ends ** 0.5)
        z = z - 2.5 * (_softplus(dy - self.y_hi, 0.03) + _softplus(self.y_lo - dy, 0.03))
        for b in self.bumps:
            z = z + b(x, y)
        return z

    def __call__(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return smax(np.zeros_like(x), self.body(x, y), 0.02)

    def is_body(self, x, y):
        return self.body(np.asarray(x, float), np.asarray(y, float)) > 0.004

    def is_pillow(self, x, y):
        return np.zeros(np.shape(x), dtype=bool)


@dataclass(frozen=True)
class Leg:
    """A lower leg (Vinnie) lying on a pillow: tapered, its axis bowed and raised under the knee,
    circular cross-section on top (the curvature the scanner must cope with) and a toes-up foot."""

    x0: float
    y_ankle: float  # the leg runs from the ankle (foot end, smaller y) towards +y
    axis_height: float = 0.085
    bow_m: float = 0.012  # lateral bow of the axis over the leg's length
    knee_lift_m: float = 0.015
    flank_deg: float = 68.0
    pillow_height: float = 0.04
    bumps: tuple[Bump, ...] = ()

    def _radius(self, y):
        rel = y - self.y_ankle
        return radius_profile([-0.02, 0.0, 0.06, 0.16, 0.26, 0.36, 0.44, 0.55],
                              [0.036, 0.036, 0.040, 0.052, 0.057, 0.050, 0.050, 0.062])(rel)

    def _axis(self, y):
        rel = y - self.y_ankle
        x = self.x0 + self.bow_m * ((rel - 0.25) / 0.25) ** 2
        z = self.axis_height + self.knee_lift_m * np.exp(-0.5 * ((rel - 0.42) / 0.1) ** 2)
        return x, z

    def pillow(self, x, y):
        return _rounded_block(x, y, self.x0, self.y_ankle + 0.22, 0.17, 0.34, self.pillow_height, 0.35)

    def body(self, x, y):
        R = self._radius(y)
        xa, za = self._axis(y)
        t = np.abs(x - xa) / R
        sm = np.sin(np.radians(self.flank_deg))
        cm, tm = np.cos(np.radians(self.flank_deg)), np.tan(np.radians(self.flank_deg))
        g = np.where(t <= sm, np.sqrt(np.clip(1.0 - np.minimum(t, sm) ** 2, 0.0, 1.0)), cm - tm * (t - sm))
        z = za + R * g
        rel = y - self.y_ankle
        z = z - 2.5 * (_softplus(-0.05 - rel, 0.02) + _softplus(rel - 0.62, 0.03))
        # the foot, toes up: a rounded block at the distal end (an obstacle for the arm, as in reality)
        foot = _rounded_block(x, y, self.x0, self.y_ankle - 0.05, 0.048, 0.05, 0.165, 0.45, below=0.1)
        z = smax(z, foot, 0.02)
        for b in self.bumps:
            z = z + b(x, y)
        return z

    def __call__(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return smax(self.pillow(x, y), self.body(x, y), 0.012)

    def is_body(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        return self.body(x, y) > self.pillow(x, y) + 0.003

    def is_pillow(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        return (self.pillow(x, y) > 0.002) & ~self.is_body(x, y)


@dataclass(frozen=True)
class RingBump:
    """A raised ring (callus around a neuropathic ulcer): Gaussian in the distance from a centre."""

    x: float
    y: float
    radius: float
    width: float
    amp: float

    def __call__(self, x, y):
        r = np.hypot(x - self.x, y - self.y)
        return self.amp * np.exp(-0.5 * ((r - self.radius) / self.width) ** 2)
