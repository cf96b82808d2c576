"""Wound detection on the vision module's RGB image (seed 001 §4; seeds 003/004 for the colour cues).

One interface, ``WoundDetector.detect(rgb) -> Detection``, two backends:

* ``ColorWoundDetector`` — classical CIELAB classification: every pixel goes to the nearest
  tissue-colour prototype (granulation, fibrin, necrosis versus skin, sheet, periwound, …) with
  lightness down-weighted so brightness changes matter less than hue; morphology and OpenCV
  connected components turn the wound pixels into candidate wounds. Prototypes are configured
  (defaults match the bench phantoms' paint) or learned from labelled images (``learn_prototypes``).
* ``OnnxWoundDetector`` — an onnxruntime session on a segmentation network (SegFormer-like:
  N×3×H×W in, N×C×h×w logits or probabilities out), resized in and upsampled out.

Both feed the same post-processing: threshold → opening/closing → hole filling → connected
components → candidates sorted by area; the largest is the selected wound (seed 001: "if multiple
wounds are detected, the subsystem chooses the largest one"). ``inflate_mask`` grows a mask before
it is projected onto the scan (seed 000 §4.2.2).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator, model_validator

from woundscan.core import registry
from woundscan.core.config import StrictModel
from woundscan.core.errors import ConfigError, WoundscanError

log = logging.getLogger(__name__)

# decides whether a candidate region (processing-resolution mask) is kept
CandidateFilter = Callable[[NDArray[np.bool_]], bool]

TISSUE_NONE, TISSUE_GRANULATION, TISSUE_FIBRIN, TISSUE_NECROSIS = 0, 1, 2, 3


class DetectionError(WoundscanError):
    """The detector could not process an image (e.g. a model produced output of the wrong shape)."""


# ----------------------------------------------------------------------------------------------
# results


@dataclass
class WoundCandidate:
    """One connected wound region, full image resolution."""

    mask: NDArray[np.bool_]  # H×W
    area_px: int
    bbox: tuple[int, int, int, int]  # x, y, width, height (pixels)
    centroid_px: tuple[float, float]  # x, y
    score: float  # mean wound probability over the region, 0..1


@dataclass
class Detection:
    """The selected wound (largest candidate) plus every candidate, the tissue map and a confidence.

    ``mask`` is all False and ``bbox`` None when no wound was found.
    """

    mask: NDArray[np.bool_]
    bbox: tuple[int, int, int, int] | None
    candidates: list[WoundCandidate] = field(default_factory=list)  # largest first
    tissue: NDArray[np.uint8] | None = None  # H×W: 0 none, 1 granulation, 2 fibrin, 3 necrosis
    confidence: float = 0.0
    selected: int | None = None  # index into candidates

    @property
    def found(self) -> bool:
        return self.selected is not None


def inflate_mask(mask: NDArray[np.bool_], radius_px: int) -> NDArray[np.bool_]:
    """Dilate a binary mask by a disc of ``radius_px`` (the mask then covers the rim and some skin)."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"inflate_mask: expected an HxW mask, got shape {m.shape}")
    r = int(radius_px)
    if r < 0:
        raise ValueError(f"inflate_mask: radius_px must be >= 0, got {radius_px}")
    if r == 0 or not m.any():
        return m.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(m.astype(np.uint8), k) > 0


# ----------------------------------------------------------------------------------------------
# configuration


class PostprocessConfig(StrictModel):
    """Mask clean-up shared by all backends (radii in pixels of the *processing* resolution)."""

    threshold: float = Field(0.5, gt=0.0, lt=1.0, description="wound probability above which a pixel is wound")
    open_radius_px: int = Field(1, ge=0, le=50, description="opening: removes specks of false wound pixels")
    close_radius_px: int = Field(3, ge=0, le=50, description="closing: bridges gaps (specular spots, slough strands)")
    fill_holes: bool = Field(True, description="a wound region has no holes: fill them (glare, misclassified bed)")
    min_area_fraction: float = Field(2e-4, ge=0.0, le=0.5,
                                     description="candidates smaller than this share of the image are dropped")
    max_candidates: int = Field(16, ge=1, le=1000, description="keep at most this many candidates (largest first)")


class LabPrototype(StrictModel):
    """A reference colour in CIELAB (L* 0..100, a*, b*) and the tissue class it stands for (0 = not wound)."""

    name: str = Field(..., min_length=1, description="what this colour is (documentation, logs)")
    label: int = Field(..., ge=0, le=3, description="0 not wound, 1 granulation, 2 fibrin, 3 necrosis")
    lab: tuple[float, float, float] = Field(..., description="L*, a*, b*")

    @field_validator("lab")
    @classmethod
    def _lab_range(cls, v):
        L, a, b = v
        if not (0.0 <= L <= 100.0 and -128.0 <= a <= 127.0 and -128.0 <= b <= 127.0):
            raise ValueError(f"L* must be 0..100 and a*, b* -128..127, got {v}")
        return v


def _p(name: str, label: int, L: float, a: float, b: float) -> LabPrototype:
    return LabPrototype(name=name, label=label, lab=(L, a, b))


# The bench phantoms' paint under neutral light at full, 65 % and 40 % shading (sRGB → CIELAB D65),
# plus the usual non-wound things in view: sheet, pillow, inflamed or stained periwound skin,
# callus, glare and the dark background beyond the bed.
DEFAULT_PROTOTYPES: tuple[LabPrototype, ...] = (
    _p("granulation", 1, 40, 55, 29), _p("granulation-shaded", 1, 32, 47, 25), _p("granulation-dark", 1, 25, 40, 22),
    _p("fibrin", 2, 80, -1, 46), _p("fibrin-shaded", 2, 67, -1, 40), _p("fibrin-dark", 2, 55, -0.5, 34),
    _p("necrosis", 3, 17, 6.5, 7), _p("necrosis-dark", 3, 11, 5, 5.5),
    _p("skin", 0, 76, 12, 18), _p("skin-shaded", 0, 63, 10.5, 16), _p("skin-dark", 0, 51, 9, 13.5),
    _p("skin-deep-shadow", 0, 38, 7, 10),
    _p("sheet", 0, 82, -3, -10), _p("sheet-shaded", 0, 62, -3, -8), _p("sheet-dark", 0, 45, -2, -6),
    _p("pillow", 0, 92, -1, 3), _p("pillow-shaded", 0, 70, -1, 2.5),
    _p("erythema", 0, 64, 29, 18), _p("erythema-shaded", 0, 48, 24, 16),
    _p("hemosiderin", 0, 54, 19, 21), _p("hemosiderin-shaded", 0, 40, 15, 17),
    _p("lipodermatosclerosis", 0, 47, 24, 20), _p("lipodermatosclerosis-shaded", 0, 35, 19, 16),
    _p("callus", 0, 89, -1, 19), _p("callus-shaded", 0, 70, -1, 16),
    _p("glare", 0, 97, 0, 0), _p("background", 0, 12, 1, -2),
)


class ColorDetectorConfig(StrictModel):
    """Classical CIELAB wound detector (seeds 003/004)."""

    prototypes: tuple[LabPrototype, ...] = Field(DEFAULT_PROTOTYPES, min_length=2,
                                                 description="reference colours; at least one wound and one non-wound")
    lightness_weight: float = Field(0.35, ge=0.0, le=2.0,
                                    description="weight of ΔL* against Δa*, Δb* (low: robust to brightness)")
    max_distance: float = Field(40.0, gt=0.0, le=300.0,
                                description="pixels farther than this (weighted ΔE) from every prototype are not wound")
    min_lightness: float = Field(5.0, ge=0.0, le=50.0, description="darker pixels carry no colour: not wound")
    normalize: Literal["none", "brightness", "adaptive"] = Field(
        "adaptive", description="brightness: scale the image so its 90th-percentile luma is brightness_target; "
                                "adaptive: also per-channel gains that map the non-wound pixels onto their "
                                "prototypes (white balance against the known skin, sheet, pillow colours)")
    balance_steps: int = Field(16, ge=1, le=100, description="adaptive white balance: candidate casts per side")
    max_channel_gain: float = Field(1.6, ge=1.0, le=4.0, description="limit of each adaptive channel gain (and 1/x)")
    brightness_target: float = Field(0.80, gt=0.05, le=1.0, description="luma (0..1) the 90th percentile maps to")
    max_gain: float = Field(2.5, ge=1.0, le=10.0, description="limit of the brightness correction")
    process_width: int = Field(960, ge=64, le=8192, description="images are downscaled to this width to classify")
    blur_px: int = Field(3, ge=0, le=31, description="median blur kernel (0 = off; even values are rounded up)")
    glare_rule: bool = Field(
        True, description="wet granulation under a highlight (red + white, dichromatic model) still counts as "
                          "granulation: in linear light a white highlight adds the same to R, G and B, so the "
                          "channel differences keep granulation's signature (R−G large, G−B ≈ 0)")
    glare_min_red_excess: float = Field(0.06, ge=0.0, le=1.0, description="glare rule: linear R−G at least this")
    glare_max_hue_ratio: float = Field(0.04, ge=-1.0, le=1.0,
                                       description="glare rule: (G−B)/(R−G) at most this (erythema ≈ 0.09, "
                                                   "skin ≈ 0.45, granulation ≈ −0.03)")
    glare_min_red_share: float = Field(0.35, ge=0.0, le=1.0,
                                       description="glare rule: (R−G)/R at least this (pinkish skin ≈ 0.3)")
    glare_grow_px: int = Field(8, ge=0, le=100,
                               description="glazed granulation joins the wound up to this far (processing px) "
                                           "from confident wound pixels")
    min_tissue_fraction: float = Field(
        0.15, ge=0.0, le=1.0,
        description="a candidate needs this share of granulation/fibrin pixels: dark blobs alone are shadows, "
                    "not necrosis")
    post: PostprocessConfig = PostprocessConfig()

    @model_validator(mode="after")
    def _both_classes(self) -> "ColorDetectorConfig":
        labels = {p.label for p in self.prototypes}
        if 0 not in labels or not labels - {0}:
            raise ValueError("prototypes need at least one wound (label >= 1) and one non-wound (label 0) colour")
        return self


class OnnxDetectorConfig(StrictModel):
    """A segmentation network run with onnxruntime (SegFormer-like, NCHW float input)."""

    model_path: Path = Field(..., description="the .onnx file")
    input_width: int | None = Field(None, ge=8, le=4096, description="network input width (default: the model's)")
    input_height: int | None = Field(None, ge=8, le=4096, description="network input height (default: the model's)")
    channel_order: Literal["rgb", "bgr"] = Field("rgb", description="channel order the network was trained on")
    scale: float = Field(1.0 / 255.0, gt=0.0, le=1.0, description="pixel values are multiplied by this first")
    mean: tuple[float, float, float] = Field((0.485, 0.456, 0.406), description="subtracted per channel (after scale)")
    std: tuple[float, float, float] = Field((0.229, 0.224, 0.225), description="divides per channel (after mean)")
    output: Literal["logits", "probs"] = Field("logits", description="what the network's output holds")
    output_name: str | None = Field(None, description="output tensor to use (default: the first)")
    wound_class_ids: tuple[int, ...] = Field((1,), min_length=1,
                                             description="classes that count as wound (ignored for 1-channel output)")
    tissue_class_map: dict[int, int] | None = Field(
        None, description="network class → tissue label (1 granulation, 2 fibrin, 3 necrosis) for the tissue map")
    intra_op_threads: int = Field(1, ge=0, le=64, description="onnxruntime intra-op threads (0 = its default)")
    post: PostprocessConfig = PostprocessConfig()

    @field_validator("std")
    @classmethod
    def _std_positive(cls, v):
        if any(s <= 0 for s in v):
            raise ValueError(f"std values must be positive, got {v}")
        return v

    @field_validator("tissue_class_map")
    @classmethod
    def _tissue_labels(cls, v):
        if v is not None and any(not 0 <= t <= 3 for t in v.values()):
            raise ValueError("tissue labels must be 0..3")
        return v


class DetectorConfig(StrictModel):
    """``[detection]``: which backend, and its settings."""

    backend: Literal["color", "onnx"] = Field("color", description="color: CIELAB classifier; onnx: a network")
    color: ColorDetectorConfig = ColorDetectorConfig()
    onnx: OnnxDetectorConfig | None = None

    @model_validator(mode="after")
    def _onnx_needs_settings(self) -> "DetectorConfig":
        if self.backend == "onnx" and self.onnx is None:
            raise ValueError("backend 'onnx' needs a [detection.onnx] section with model_path")
        return self


# ----------------------------------------------------------------------------------------------
# detectors


def _check_rgb(rgb: NDArray) -> NDArray[np.uint8]:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"detect: expected an HxWx3 uint8 RGB image, got {a.dtype} {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"detect: image too small ({a.shape[1]}x{a.shape[0]})")
    return np.ascontiguousarray(a)


def _disc(r: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


class WoundDetector(ABC):
    """``detect(rgb)`` validates, runs the backend's ``_segment`` and the shared post-processing."""

    post: PostprocessConfig

    def detect(self, rgb: NDArray[np.uint8]) -> Detection:
        img = _check_rgb(rgb)
        prob, tissue, keep = self._segment(img)
        return self._postprocess(prob, tissue, keep, img.shape[:2])

    @abstractmethod
    def _segment(self, rgb: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.uint8] | None,
                                                        CandidateFilter | None]:
        """(wound probability h×w float32, tissue map h×w uint8 or None, optional per-region filter)."""

    def _postprocess(self, prob: NDArray[np.float32], tissue: NDArray[np.uint8] | None,
                     keep: CandidateFilter | None, shape: tuple[int, int]) -> Detection:
        H, W = shape
        c = self.post
        h, w = prob.shape
        m = (prob > c.threshold).astype(np.uint8)
        if c.open_radius_px:
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disc(c.open_radius_px))
        if c.close_radius_px:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disc(c.close_radius_px))
        if c.fill_holes and m.any():
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            m = np.zeros_like(m)
            cv2.drawContours(m, contours, -1, 1, thickness=cv2.FILLED)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        min_area = c.min_area_fraction * h * w
        regions = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= max(min_area, 1)]
        if keep is not None:
            regions = [i for i in regions if keep(lab == i)]
        regions.sort(key=lambda i: -stats[i, cv2.CC_STAT_AREA])
        regions = regions[: c.max_candidates]

        scale = (H != h) or (W != w)
        full_prob = cv2.resize(prob, (W, H), interpolation=cv2.INTER_LINEAR) if scale else prob
        candidates: list[WoundCandidate] = []
        union = np.zeros((H, W), dtype=bool)
        for i in regions:
            small = (lab == i).astype(np.float32)
            full = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR) > 0.5 if scale else small > 0.5
            area = int(full.sum())
            if area == 0:
                continue
            x, y, bw, bh = cv2.boundingRect(full.astype(np.uint8))
            ys, xs = np.nonzero(full)
            candidates.append(WoundCandidate(full, area, (int(x), int(y), int(bw), int(bh)),
                                             (float(xs.mean()), float(ys.mean())), float(full_prob[full].mean())))
            union |= full
        candidates.sort(key=lambda k: -k.area_px)
        tissue_full = None
        if tissue is not None:
            tissue_full = cv2.resize(tissue, (W, H), interpolation=cv2.INTER_NEAREST) if scale else tissue.copy()
            tissue_full[~union] = TISSUE_NONE
        if not candidates:
            return Detection(np.zeros((H, W), dtype=bool), None, [], tissue_full, 0.0, None)
        best = candidates[0]
        return Detection(best.mask.copy(), best.bbox, candidates, tissue_full, best.score, 0)


def rgb_to_lab(rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
    """uint8 sRGB → float32 CIELAB (L* 0..100), OpenCV's D65 conversion."""
    return cv2.cvtColor(rgb.astype(np.float32) / np.float32(255.0), cv2.COLOR_RGB2Lab)


class ColorWoundDetector(WoundDetector):
    """Nearest-prototype CIELAB classification; see the module docstring."""

    # colours are classified through a 64³ RGB lookup table (4-DN bins, ≲ 1.5 ΔE): the per-pixel
    # work is then one gather, whatever the number of prototypes
    _LUT_BITS = 6

    def __init__(self, config: ColorDetectorConfig | None = None) -> None:
        self.config = config or ColorDetectorConfig()
        self.post = self.config.post
        protos = self.config.prototypes
        self._lab = np.array([p.lab for p in protos], dtype=np.float32)
        self._label = np.array([p.label for p in protos], dtype=np.uint8)
        self._wsq = np.array([self.config.lightness_weight ** 2, 1.0, 1.0], dtype=np.float32)
        self._proto_rgb = cv2.cvtColor(self._lab.reshape(-1, 1, 3), cv2.COLOR_Lab2RGB).reshape(-1, 3) * 255.0
        n = 1 << self._LUT_BITS
        step = 256 // n
        centres = (np.arange(n, dtype=np.float32) * step + (step - 1) / 2.0)
        R, G, B = np.meshgrid(centres, centres, centres, indexing="ij")
        rgb = np.stack([R.ravel(), G.ravel(), B.ravel()], axis=1)
        lab = cv2.cvtColor((rgb / 255.0).astype(np.float32).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3)
        nearest, d2 = self._nearest(lab)
        self._lut_cls, self._lut_prob = self._classify_lab(lab, nearest, d2)
        if self.config.glare_rule:
            c = rgb / 255.0
            linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
            rg = linear[:, 0] - linear[:, 1]
            gb = linear[:, 1] - linear[:, 2]
            signature = (rg > self.config.glare_min_red_excess) & (gb <= self.config.glare_max_hue_ratio * rg) & \
                (self._lut_cls == 0)
            glare = signature & (rg > self.config.glare_min_red_share * linear[:, 0])
            self._lut_cls[glare] = TISSUE_GRANULATION
            self._lut_prob[glare] = np.maximum(self._lut_prob[glare], 0.75)
            # strongly glazed granulation loses its red share; it is accepted only where it touches
            # confident wound pixels (hysteresis, see _segment)
            self._lut_weak = signature & ~glare
        else:
            self._lut_weak = np.zeros(len(rgb), bool)
        # distance of each colour to its nearest prototype, for the white balance search
        self._lut_dist = np.sqrt(d2[np.arange(len(lab)), nearest]).astype(np.float32)

    def _lut_index(self, img: NDArray[np.uint8]) -> NDArray[np.intp]:
        s = 8 - self._LUT_BITS
        x = img.reshape(-1, 3) >> s
        return (x[:, 0].astype(np.intp) << (2 * self._LUT_BITS)) | (x[:, 1].astype(np.intp) << self._LUT_BITS) | x[:, 2]

    def _classify_lab(self, lab: NDArray[np.float32], nearest: NDArray[np.intp],
                      d2: NDArray[np.float32]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        wound = self._label >= 1
        dw = np.sqrt(d2[:, wound].min(axis=1))
        d0 = np.sqrt(d2[:, ~wound].min(axis=1))
        cls = self._label[nearest].copy()
        # a colour far from everything, or too dark to have a colour, is not evidence of a wound
        unknown = (np.minimum(dw, d0) > self.config.max_distance) | (lab[:, 0] < self.config.min_lightness)
        cls[unknown] = 0
        prob = (d0 / np.maximum(d0 + dw, 1e-6)).astype(np.float32)
        prob[unknown] = 0.0
        return cls, prob

    def _prepare(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        c = self.config
        img = rgb
        if img.shape[1] > c.process_width:
            s = c.process_width / img.shape[1]
            img = cv2.resize(img, (c.process_width, max(8, int(round(img.shape[0] * s)))), interpolation=cv2.INTER_AREA)
        if c.blur_px:
            img = cv2.medianBlur(img, c.blur_px | 1)
        if c.normalize == "none":
            return img
        gain = 1.0
        luma = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        p90 = float(np.percentile(luma, 90)) / 255.0
        if p90 > 1e-3:
            gain = float(np.clip(c.brightness_target / p90, 1.0 / c.max_gain, c.max_gain))
        gains = np.full(3, gain, np.float32)
        if c.normalize == "adaptive":
            gains *= self.white_balance_gains(img, gain)
        log.debug("colour detector: brightness gain %.2f, channel gains %s", gain, np.round(gains / gain, 3).tolist())
        return np.clip(img.astype(np.float32) * gains[None, None, :], 0, 255).astype(np.uint8)

    def _nearest(self, lab: NDArray[np.float32]) -> tuple[NDArray[np.intp], NDArray[np.float32]]:
        d2 = np.empty((len(lab), len(self._lab)), dtype=np.float32)
        for j, proto in enumerate(self._lab):  # one prototype at a time: no N×P×3 temporary
            diff = lab - proto
            d2[:, j] = (diff * diff) @ self._wsq
        return np.argmin(d2, axis=1), d2

    def white_balance_gains(self, img: NDArray[np.uint8], brightness_gain: float = 1.0) -> NDArray[np.float32]:
        """Per-channel gains (G = 1) undoing the light's colour cast, for ``img`` after ``brightness_gain``.

        Illuminant casts lie along the warm–cool (blackbody) direction, so candidate casts
        (1 + k, 1, 1 − k) are searched and the one under which the image's colours are best
        explained by the prototypes (mean distance to the nearest, truncated) wins. The bench shows
        mostly known materials, so this does not assume a grey world; clipped pixels are ignored.
        """
        c = self.config
        s = 160.0 / img.shape[1]
        small = cv2.resize(img, (160, max(8, int(round(img.shape[0] * s)))), interpolation=cv2.INTER_AREA)
        small = small.reshape(-1, 3)
        small = small[small.max(axis=1) < 250].astype(np.float32) * np.float32(brightness_gain)
        if len(small) < 50:
            return np.ones(3, np.float32)
        kmax = min(0.4, 1.0 - 1.0 / c.max_channel_gain)
        best, best_cost, best_k = np.ones(3, np.float32), np.inf, 0.0
        for k in np.linspace(-kmax, kmax, 2 * c.balance_steps + 1):
            g = np.array([1.0 / (1.0 + k), 1.0, 1.0 / (1.0 - k)], np.float32)
            x = np.clip(small * g, 0, 255).astype(np.uint8)
            cost = float(np.minimum(self._lut_dist[self._lut_index(x)], 25.0).mean())
            if cost < best_cost - 1e-6 or (abs(cost - best_cost) <= 1e-6 and abs(k) < abs(best_k)):
                best, best_cost, best_k = g, cost, k
        return best

    def classify(self, rgb: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """Per-pixel (class 0..3, wound probability) at the processing resolution."""
        cls, prob, _ = self._classify(rgb)
        return cls, prob

    def _classify(self, rgb):
        img = self._prepare(_check_rgb(rgb))
        idx = self._lut_index(img)
        h, w = img.shape[:2]
        cls, prob = self._lut_cls[idx].reshape(h, w), self._lut_prob[idx].reshape(h, w).copy()
        weak = self._lut_weak[idx].reshape(h, w)
        if weak.any() and self.config.glare_grow_px > 0:
            # geodesic dilation of the confident pixels through glazed ones, a bounded distance
            strong = prob > self.post.threshold
            allowed = (strong | weak).astype(np.uint8)
            m = strong.astype(np.uint8)
            k = np.ones((3, 3), np.uint8)
            for _ in range(self.config.glare_grow_px):
                nxt = cv2.dilate(m, k) & allowed
                if np.array_equal(nxt, m):
                    break
                m = nxt
            grow = weak & (m > 0)
            cls = cls.copy()
            cls[grow] = TISSUE_GRANULATION
            prob[grow] = np.maximum(prob[grow], 0.75)
        return cls, prob, weak

    def _segment(self, rgb):
        cls, prob = self.classify(rgb)
        tissue = np.where(cls >= 1, cls, 0).astype(np.uint8)
        frac = self.config.min_tissue_fraction

        def keep(region: NDArray[np.bool_]) -> bool:
            t = cls[region]
            wound = np.count_nonzero(t >= 1)
            return wound > 0 and np.count_nonzero((t == TISSUE_GRANULATION) | (t == TISSUE_FIBRIN)) >= frac * wound

        return prob, tissue, keep


def learn_prototypes(images: list[NDArray[np.uint8]], label_maps: list[NDArray], per_class: int = 3,
                     max_pixels_per_class: int = 20000, seed: int = 0,
                     names: dict[int, str] | None = None) -> tuple[LabPrototype, ...]:
    """Prototypes from labelled example images: k-means (scikit-learn) of each class's CIELAB pixels.

    ``label_maps`` are H×W with 0 non-wound, 1..3 tissue, anything else (e.g. 255, −1) ignored.
    """
    from sklearn.cluster import KMeans

    if len(images) != len(label_maps) or not images:
        raise ValueError("learn_prototypes: need the same non-zero number of images and label maps")
    rng = np.random.default_rng(seed)
    per: dict[int, list[NDArray]] = {0: [], 1: [], 2: [], 3: []}
    for img, lm in zip(images, label_maps):
        img = _check_rgb(img)
        lm = np.asarray(lm)
        if lm.shape != img.shape[:2]:
            raise ValueError(f"learn_prototypes: label map {lm.shape} does not match image {img.shape[:2]}")
        lab = rgb_to_lab(img).reshape(-1, 3)
        flat = lm.reshape(-1)
        for k in per:
            per[k].append(lab[flat == k])
    names = names or {0: "not-wound", 1: "granulation", 2: "fibrin", 3: "necrosis"}
    out: list[LabPrototype] = []
    for k, chunks in per.items():
        pix = np.concatenate(chunks) if chunks else np.zeros((0, 3), np.float32)
        if len(pix) < per_class:
            continue
        if len(pix) > max_pixels_per_class:
            pix = pix[rng.choice(len(pix), max_pixels_per_class, replace=False)]
        n_clusters = per_class * (3 if k == 0 else 1)  # the background is the most varied class
        n_clusters = min(n_clusters, len(pix))
        km = KMeans(n_clusters=n_clusters, n_init=2, random_state=seed).fit(pix)
        for j, c in enumerate(km.cluster_centers_):
            L, a, b = (float(np.clip(c[0], 0, 100)), float(np.clip(c[1], -128, 127)), float(np.clip(c[2], -128, 127)))
            out.append(LabPrototype(name=f"{names.get(k, k)}-{j}", label=k, lab=(L, a, b)))
    if not any(p.label == 0 for p in out) or not any(p.label >= 1 for p in out):
        raise ValueError("learn_prototypes: the examples must contain both wound and non-wound pixels")
    return tuple(out)


class OnnxWoundDetector(WoundDetector):
    """Segmentation network via onnxruntime; see the module docstring."""

    def __init__(self, config: OnnxDetectorConfig) -> None:
        import onnxruntime as ort

        self.config = config
        self.post = config.post
        path = Path(config.model_path)
        if not path.is_file():
            raise ConfigError(f"{path}: ONNX model file does not exist")
        opts = ort.SessionOptions()
        if config.intra_op_threads:
            opts.intra_op_num_threads = config.intra_op_threads
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types (InvalidProtobuf, Fail, …)
            raise ConfigError(f"{path}: cannot load ONNX model: {type(e).__name__}: {str(e).strip()[:300]}") from e
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise ConfigError(f"{path}: expected a model with one image input, it has {len(inputs)}")
        inp = inputs[0]
        self._input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise ConfigError(f"{path}: input {inp.name!r} must be N×3×H×W, model declares {shape}")
        if isinstance(shape[1], int) and shape[1] != 3:
            raise ConfigError(f"{path}: input {inp.name!r} has {shape[1]} channels, expected 3 (RGB)")
        if "float" not in inp.type:
            raise ConfigError(f"{path}: input {inp.name!r} must be a float tensor, model declares {inp.type}")
        self._input_dtype = np.float16 if "float16" in inp.type else np.float32

        def size(dim, configured, what):
            if isinstance(dim, int) and dim > 0:
                if configured is not None and configured != dim:
                    raise ConfigError(f"{path}: configured input_{what} = {configured} but the model's input is "
                                      f"fixed at {dim}")
                return dim
            if configured is None:
                raise ConfigError(f"{path}: the model's input {what} is dynamic; set input_{what}")
            return configured

        self._in_h = size(shape[2], config.input_height, "height")
        self._in_w = size(shape[3], config.input_width, "width")
        outs = self._session.get_outputs()
        names = [o.name for o in outs]
        if config.output_name is not None and config.output_name not in names:
            raise ConfigError(f"{path}: no output named {config.output_name!r} (outputs: {names})")
        self._output_name = config.output_name or names[0]
        oshape = next(o.shape for o in outs if o.name == self._output_name)
        if len(oshape) != 4:
            raise ConfigError(f"{path}: output {self._output_name!r} must be N×C×h×w, model declares {oshape}")
        if isinstance(oshape[1], int):
            self._check_classes(oshape[1], str(path))
        self._mean = np.asarray(config.mean, np.float32).reshape(1, 3, 1, 1)
        self._std = np.asarray(config.std, np.float32).reshape(1, 3, 1, 1)

    def _check_classes(self, n_classes: int, where: str) -> None:
        c = self.config
        if n_classes < 1:
            raise ConfigError(f"{where}: output has {n_classes} classes")
        if n_classes > 1 and max(c.wound_class_ids) >= n_classes:
            raise ConfigError(f"{where}: wound_class_ids {list(c.wound_class_ids)} but the model has {n_classes} classes")
        if c.tissue_class_map and n_classes > 1 and max(c.tissue_class_map) >= n_classes:
            raise ConfigError(f"{where}: tissue_class_map names classes the model does not have ({n_classes})")

    def _segment(self, rgb):
        c = self.config
        img = rgb if c.channel_order == "rgb" else rgb[:, :, ::-1]
        img = cv2.resize(img, (self._in_w, self._in_h), interpolation=cv2.INTER_AREA
                         if img.shape[1] > self._in_w else cv2.INTER_LINEAR)
        x = img.astype(np.float32).transpose(2, 0, 1)[None] * np.float32(c.scale)
        x = ((x - self._mean) / self._std).astype(self._input_dtype)
        try:
            out = self._session.run([self._output_name], {self._input_name: x})[0]
        except Exception as e:
            raise DetectionError(f"wound detector ({c.model_path.name}): inference failed: {e}") from e
        out = np.asarray(out, dtype=np.float32)
        if out.ndim != 4 or out.shape[0] != 1:
            raise DetectionError(f"wound detector ({c.model_path.name}): output shape {out.shape}, expected 1×C×h×w")
        try:
            self._check_classes(out.shape[1], f"wound detector ({c.model_path.name})")
        except ConfigError as e:
            raise DetectionError(str(e)) from None
        scores = out[0]
        if scores.shape[0] == 1:
            prob = 1.0 / (1.0 + np.exp(-scores[0])) if c.output == "logits" else scores[0]
            cls = None
        else:
            if c.output == "logits":
                e = np.exp(scores - scores.max(axis=0, keepdims=True))
                probs = e / e.sum(axis=0, keepdims=True)
            else:
                probs = scores
            prob = probs[list(c.wound_class_ids)].sum(axis=0)
            cls = np.argmax(probs, axis=0)
        prob = np.clip(prob, 0.0, 1.0).astype(np.float32)
        # back to the image's aspect at the network's resolution; post-processing upsamples
        tissue = None
        if c.tissue_class_map and cls is not None:
            lut = np.zeros(max(scores.shape[0], max(c.tissue_class_map) + 1), np.uint8)
            for k, t in c.tissue_class_map.items():
                lut[k] = t
            tissue = lut[cls]
        return prob, tissue, None


def make_detector(config: DetectorConfig | ColorDetectorConfig | OnnxDetectorConfig | None = None) -> WoundDetector:
    """The configured backend (a ``DetectorConfig`` section, or one backend's config directly)."""
    if config is None:
        config = DetectorConfig()
    if isinstance(config, ColorDetectorConfig):
        return ColorWoundDetector(config)
    if isinstance(config, OnnxDetectorConfig):
        return OnnxWoundDetector(config)
    if isinstance(config, DetectorConfig):
        section = config.onnx if config.backend == "onnx" else config.color  # the validator ensures onnx is set
        return registry.load("detector", config.backend)(section)
    raise TypeError(f"make_detector: unsupported config type {type(config).__name__}")


__all__ = ["Detection", "WoundCandidate", "WoundDetector", "ColorWoundDetector", "OnnxWoundDetector",
           "DetectorConfig", "ColorDetectorConfig", "OnnxDetectorConfig", "PostprocessConfig", "LabPrototype",
           "DEFAULT_PROTOTYPES", "DetectionError", "inflate_mask", "make_detector", "learn_prototypes", "rgb_to_lab",
           "TISSUE_NONE", "TISSUE_GRANULATION", "TISSUE_FIBRIN", "TISSUE_NECROSIS"]
