"""Simulated bench only: coverage and accuracy of a fused cloud against the phantom's ground truth,
exactly as DESIGN.md "Ground truth and metrics" defines them (woundscan.nbv.metrics does the work)."""

from __future__ import annotations

from typing import Any

import numpy as np

from woundscan.nbv.metrics import GroundTruth, accuracy, coverage


class Evaluator:
    def __init__(self, scene, spacing_m: float = 0.0005, seed: int = 0) -> None:
        self.truth = GroundTruth.from_scene(scene)
        self.samples = self.truth.wound_samples(spacing_m, seed)

    def __call__(self, fused_points: np.ndarray, voi) -> dict[str, Any]:
        cov = coverage(self.samples, fused_points)
        acc = accuracy(fused_points, self.truth, voi)
        return {"coverage@0.5mm": cov.fractions[0], "coverage@1mm": cov.fractions[1],
                "coverage@2mm": cov.fractions[2], **acc.as_dict(),
                "wound_area_mm2": self.truth.wound_area_m2 * 1e6}
