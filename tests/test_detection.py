"""Wound detection: CIELAB detector on rendered phantoms (preview camera and the vision-module
simulator), largest-wound selection, tissue map, inflation, and the ONNX backend on a model the
test builds itself."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from woundscan.core.config import validate
from woundscan.acquisition.station.detection import (ColorDetectorConfig, ColorWoundDetector, DetectionError, DetectorConfig,
                                   OnnxDetectorConfig, OnnxWoundDetector, inflate_mask, learn_prototypes,
                                   make_detector)
from woundscan.core.errors import ConfigError
from woundscan.core.transforms import inv
from woundscan.core.types import VISION_COLOR_1280x720, default_calibration
from woundscan.mocks.phantoms import build_phantom
from woundscan.mocks.phantoms.preview import Lighting, PreviewCamera, view_pose

NAMES = ["seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large", "vinnie-venous-small",
         "vinnie-neuropathic"]
INTR = VISION_COLOR_1280x720.scaled(960, 540)
INTR_SMALL = VISION_COLOR_1280x720.scaled(640, 360)  # where boundary precision does not matter
# neutral; dim and warm (3500 K-like cast) with a side light; bright and cool with hard shadows
LIGHTS = [Lighting(),
          Lighting(gain=0.6, cast=(1.12, 1.0, 0.85), direction=(-0.5, 0.2, -1.0)),
          Lighting(gain=1.3, cast=(0.9, 1.0, 1.12), ambient=0.35)]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


_cams: dict[str, PreviewCamera] = {}


def camera(name: str) -> PreviewCamera:
    if name not in _cams:
        _cams[name] = PreviewCamera(build_phantom(name))
    return _cams[name]


def render(name: str, light: int, distance_m: float = 0.40, tilt_deg: float = 15.0, azimuth_deg: float | None = None,
           intr=INTR):
    cam = camera(name)
    az = 40.0 + 110.0 * light if azimuth_deg is None else azimuth_deg
    T = view_pose(cam.scene, distance_m, np.radians(tilt_deg), np.radians(az))
    return cam.render(T, intr, LIGHTS[light], np.random.default_rng(light))


@pytest.fixture(scope="module")
def detector() -> ColorWoundDetector:
    return ColorWoundDetector()


@pytest.mark.parametrize("name", NAMES)
def test_color_detector_finds_each_phantom_wound_under_lighting_variation(detector, name):
    # neutral light plus one of the two harsh ones, alternating over the phantoms (CPU budget)
    for light in (0, 1 + NAMES.index(name) % 2):
        r = render(name, light)
        truth = (r.label >= 1) & (r.wound_id == 1)
        assert truth.sum() > 300  # the wound is in view
        det = detector.detect(r.rgb)
        assert det.found and det.mask.shape == truth.shape
        assert iou(det.mask, truth) >= 0.8, f"{name} light {light}: IoU {iou(det.mask, truth):.3f}"
        x, y, w, h = det.bbox
        ys, xs = np.nonzero(truth)
        tol = max(6, 0.06 * max(np.ptp(xs), np.ptp(ys)))
        assert abs(x - xs.min()) <= tol and abs(y - ys.min()) <= tol
        assert abs(x + w - 1 - xs.max()) <= tol and abs(y + h - 1 - ys.max()) <= tol
        assert 0.5 < det.confidence <= 1.0


def test_largest_of_several_wounds_is_selected_on_the_venous_leg(detector):
    r = render("vinnie-venous-large", 0, distance_m=0.45, tilt_deg=10.0, azimuth_deg=90.0)
    target = (r.label >= 1) & (r.wound_id == 1)
    neighbour = (r.label >= 1) & (r.wound_id == 2)
    assert target.sum() > 1.5 * neighbour.sum() > 0  # both lesions are in the image
    det = detector.detect(r.rgb)
    assert len(det.candidates) >= 2
    areas = [c.area_px for c in det.candidates]
    assert areas == sorted(areas, reverse=True)
    assert det.selected == 0
    assert iou(det.mask, target) >= 0.8 and not (det.mask & neighbour).any()
    assert iou(det.candidates[1].mask, neighbour) >= 0.6
    # the same image with the large ulcer painted over by skin: the small one is selected
    rgb = r.rgb.copy()
    rgb[inflate_mask(target, 6)] = np.median(r.rgb[(r.label == 0) & ~inflate_mask(target | neighbour, 30)], axis=0)
    det2 = detector.detect(rgb)
    assert iou(det2.mask, neighbour) >= 0.6


def test_tissue_map_follows_the_tissue_labels(detector):
    r = render("seymour-stage4", 0, tilt_deg=5.0)
    det = detector.detect(r.rgb)
    assert det.tissue is not None and det.tissue.dtype == np.uint8 and det.tissue.shape == r.label.shape
    assert not det.tissue[~det.mask].any() or set(np.unique(det.tissue[~det.mask])) <= {0}
    inside = (r.label >= 1) & det.mask
    agree = (det.tissue[inside] == r.label[inside]).mean()
    assert agree > 0.75
    for lab in (1, 2, 3):
        true_px = inside & (r.label == lab)
        assert (det.tissue[true_px] == lab).mean() > 0.5, lab


def test_no_wound_in_a_view_of_plain_skin(detector):
    cam = camera("seymour-dehisced")
    c = np.asarray(cam.scene.start_look_at) + np.array([0.0, 0.22, 0.0])
    T = view_pose(cam.scene, 0.35, 0.0, 0.0, target=c)
    r = cam.render(T, INTR_SMALL, LIGHTS[1], np.random.default_rng(5))
    assert not (r.label >= 1).any()
    det = detector.detect(r.rgb)
    assert not det.found and det.bbox is None and not det.mask.any() and det.candidates == []
    assert det.confidence == 0.0


def test_learned_prototypes_detect_an_unseen_phantom():
    imgs, maps = [], []
    for name in ("seymour-stage3", "vinnie-venous-small"):
        r = render(name, 0, intr=INTR_SMALL)
        lm = np.where(r.label >= 1, r.label, 0).astype(np.int32)
        lm[r.label < 0] = 0
        imgs.append(r.rgb)
        maps.append(lm)
    protos = learn_prototypes(imgs, maps, per_class=3, max_pixels_per_class=5000, seed=0)
    assert {p.label for p in protos} == {0, 1, 2}  # no necrosis in the examples
    det = ColorWoundDetector(ColorDetectorConfig(prototypes=protos, normalize="brightness", min_tissue_fraction=0.0))
    r = render("seymour-stage4", 0)
    truth = (r.label >= 1) & (r.wound_id == 1)
    assert iou(det.detect(r.rgb).mask, truth) >= 0.8


def test_color_detector_on_the_vision_module_simulator(detector):
    from woundscan.mocks.vision_sim import VisionModuleSim, VisionSimConfig
    from woundscan.mocks.world import SimWorld

    calib = default_calibration()
    # the 14 mm neuropathic ulcer is viewed from closer: farther away its glazed, blurred bed mixes
    # into orange that colour classes cannot tell from stained skin (IoU over six light draws when
    # this was written: 0.84-0.90 at 0.30 m, 0.79-0.87 at 0.34 m, 0.70-0.85 at 0.38 m)
    views = (("seymour-stage4", 0.38), ("vinnie-venous-large", 0.38), ("vinnie-neuropathic", 0.30))
    for k, (name, distance) in enumerate(views):
        scene = build_phantom(name)
        world = SimWorld(scene, calib, calib, seed=k)
        T_base_color = view_pose(scene, distance, np.radians(12), np.radians(70 * k))
        world.set_T_base_flange(T_base_color @ inv(calib.T_flange_color))
        frame = VisionModuleSim(world, VisionSimConfig(time_scale=0.0), seed=k).render()
        truth_r = camera(name).render(world.T_base_color_true, frame.color_intrinsics, Lighting(noise_sigma=0.0))
        truth = (truth_r.label >= 1) & (truth_r.wound_id == 1)
        assert truth.sum() > 500
        det = detector.detect(frame.color)
        assert iou(det.mask, truth) >= 0.8, f"{name}: IoU {iou(det.mask, truth):.3f}"


def test_inflate_mask():
    m = np.zeros((101, 101), bool)
    m[50, 50] = True
    for r in (0, 3, 10):
        out = inflate_mask(m, r)
        assert out[50, 50] and out.dtype == bool
        assert abs(out.sum() - max(1.0, np.pi * r * r)) <= 0.15 * np.pi * r * r + 1
        assert not out[50, 50 + r + 1] and (r == 0 or out[50, 50 + r])
    assert inflate_mask(m, 0) is not m
    with pytest.raises(ValueError):
        inflate_mask(m, -1)
    with pytest.raises(ValueError):
        inflate_mask(np.zeros((3, 3, 3), bool), 2)


def test_bad_inputs_and_configs(detector):
    with pytest.raises(ValueError, match="uint8"):
        detector.detect(np.zeros((50, 50, 3), np.float32))
    with pytest.raises(ValueError, match="HxWx3"):
        detector.detect(np.zeros((50, 50), np.uint8))
    with pytest.raises(ConfigError, match="prototypes"):
        validate(ColorDetectorConfig, {"prototypes": [{"name": "g", "label": 1, "lab": [40, 50, 30]},
                                                      {"name": "f", "label": 2, "lab": [80, 0, 45]}]})
    with pytest.raises(ConfigError, match="lab"):
        validate(ColorDetectorConfig, {"prototypes": [{"name": "g", "label": 1, "lab": [140, 50, 30]},
                                                      {"name": "s", "label": 0, "lab": [70, 10, 15]}]})
    with pytest.raises(ConfigError, match="detection: .*backend 'onnx' needs"):
        validate(DetectorConfig, {"backend": "onnx"}, "detection")
    assert isinstance(make_detector(), ColorWoundDetector)
    assert isinstance(make_detector(DetectorConfig()), ColorWoundDetector)


# ---------------------------------------------------------------------------------------------- ONNX


def _red_model(path, *, probs: bool = False, channels_in: int = 3, classes: int = 2, size=(128, 160),
               dynamic: bool = False) -> None:
    """1×1 conv: logit(wound) = 10·(R − (G + B)/2) − 2.5 on RGB/255, then a 0.5× resize."""
    h, w = size
    W = np.zeros((classes, channels_in, 1, 1), np.float32)
    B = np.zeros(classes, np.float32)
    k = classes - 1
    W[k, 0, 0, 0], W[k, 1, 0, 0], W[k, 2, 0, 0] = 10.0, -5.0, -5.0
    B[k] = -2.5
    nodes = [helper.make_node("Conv", ["x", "W", "B"], ["logits_full"]),
             helper.make_node("Resize", ["logits_full", "", "scales"], ["logits"], mode="linear")]
    out_name = "logits"
    if probs:
        nodes.append(helper.make_node("Softmax", ["logits"], ["probs"], axis=1))
        out_name = "probs"
    in_shape = [1, channels_in, "H" if dynamic else h, "W" if dynamic else w]
    graph = helper.make_graph(
        nodes, "red",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, in_shape)],
        [helper.make_tensor_value_info(out_name, TensorProto.FLOAT, [1, classes, None, None])],
        initializer=[helper.make_tensor("W", TensorProto.FLOAT, W.shape, W.ravel()),
                     helper.make_tensor("B", TensorProto.FLOAT, B.shape, B),
                     helper.make_tensor("scales", TensorProto.FLOAT, [4], [1.0, 1.0, 0.5, 0.5])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _disks_image():
    img = np.empty((240, 320, 3), np.uint8)
    img[:] = (214, 176, 150)  # skin
    yy, xx = np.mgrid[:240, :320]
    big = (xx - 100) ** 2 + (yy - 120) ** 2 <= 45 ** 2
    small = (xx - 250) ** 2 + (yy - 70) ** 2 <= 22 ** 2
    img[big | small] = (190, 40, 45)
    return img, big, small


def _cfg(path, **kw):
    return OnnxDetectorConfig(model_path=path, mean=(0, 0, 0), std=(1, 1, 1), **kw)


def test_onnx_detector_marks_red_pixels_and_picks_the_largest(tmp_path):
    p = tmp_path / "red.onnx"
    _red_model(p)
    det = make_detector(validate(DetectorConfig, {"backend": "onnx", "onnx": {
        "model_path": str(p), "mean": [0, 0, 0], "std": [1, 1, 1], "tissue_class_map": {1: 1}}}))
    assert isinstance(det, OnnxWoundDetector)
    img, big, small = _disks_image()
    d = det.detect(img)
    assert d.mask.shape == big.shape
    assert len(d.candidates) == 2 and d.selected == 0
    assert iou(d.mask, big) > 0.9 and iou(d.candidates[1].mask, small) > 0.85
    x, y, w, h = d.bbox
    assert abs(x - 55) <= 4 and abs(y - 75) <= 4 and abs(w - 91) <= 6 and abs(h - 91) <= 6
    assert d.confidence > 0.7
    assert d.tissue is not None and (d.tissue[big & d.mask] == 1).mean() > 0.95
    assert not d.tissue[~inflate_mask(big | small, 3)].any()
    # BGR-trained configuration on the same model sees blue-dominant pixels instead: nothing here
    bgr = OnnxWoundDetector(_cfg(p, channel_order="bgr"))
    assert not bgr.detect(img).found


def test_onnx_probs_output_and_single_channel(tmp_path):
    img, big, _ = _disks_image()
    p = tmp_path / "probs.onnx"
    _red_model(p, probs=True)
    d = OnnxWoundDetector(_cfg(p, output="probs")).detect(img)
    assert iou(d.mask, big) > 0.9
    p1 = tmp_path / "one.onnx"
    _red_model(p1, classes=1)
    d1 = OnnxWoundDetector(_cfg(p1)).detect(img)
    assert iou(d1.mask, big) > 0.9
    pd = tmp_path / "dyn.onnx"
    _red_model(pd, dynamic=True)
    d2 = OnnxWoundDetector(_cfg(pd, input_width=96, input_height=64)).detect(img)
    assert iou(d2.mask, big) > 0.85


def test_onnx_errors_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        OnnxWoundDetector(_cfg(tmp_path / "missing.onnx"))
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x01this is not a protobuf model" * 10)
    with pytest.raises(ConfigError, match="corrupt.onnx: cannot load ONNX model"):
        OnnxWoundDetector(_cfg(bad))
    p4 = tmp_path / "four.onnx"
    _red_model(p4, channels_in=4)
    with pytest.raises(ConfigError, match="4 channels"):
        OnnxWoundDetector(_cfg(p4))
    p = tmp_path / "red.onnx"
    _red_model(p)
    with pytest.raises(ConfigError, match="fixed at 160"):
        OnnxWoundDetector(_cfg(p, input_width=200))
    with pytest.raises(ConfigError, match="wound_class_ids"):
        OnnxWoundDetector(_cfg(p, wound_class_ids=(5,)))
    pd = tmp_path / "dyn.onnx"
    _red_model(pd, dynamic=True)
    with pytest.raises(ConfigError, match="dynamic"):
        OnnxWoundDetector(_cfg(pd))
    # a model whose output has too few classes for the configuration is caught at run time too
    p3 = tmp_path / "three.onnx"
    _red_model(p3, classes=3)
    det = OnnxWoundDetector(_cfg(p3, wound_class_ids=(2,)))
    assert det.detect(_disks_image()[0]).found
    det._session = OnnxWoundDetector(_cfg(p)).__dict__["_session"]  # swap in the 2-class network
    with pytest.raises(DetectionError, match="wound_class_ids"):
        det.detect(_disks_image()[0])
