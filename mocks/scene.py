"""The simulated bench's scene: a labelled, coloured triangle mesh plus its sidecar metadata.

File format (DESIGN.md "Fixed interfaces"): a PLY triangle mesh in metres with per-vertex
``red green blue`` (uchar) and an integer ``label`` (0 skin/background, 1 granulation, 2 fibrin,
3 necrosis; ≥ 1 is wound), and a JSON sidecar with the same stem holding ``T_base_scene``,
``start_look_at``, ``glossy_labels`` and ``ground_truth``.

The loader/writer and validation live here too (see ``load_scene`` / ``save_scene``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.transforms import apply

LABEL_SKIN, LABEL_GRANULATION, LABEL_FIBRIN, LABEL_NECROSIS = 0, 1, 2, 3


@dataclass
class Scene:
    name: str
    vertices: NDArray[np.float64]  # N×3, scene frame, metres
    triangles: NDArray[np.int32]  # M×3
    colors: NDArray[np.uint8]  # N×3 RGB
    labels: NDArray[np.int32]  # N
    T_base_scene: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    start_look_at: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))  # base frame
    glossy_labels: tuple[int, ...] = ()
    ground_truth: dict[str, Any] = field(default_factory=dict)  # perimeter_mm, area_mm2, volume_mm3, ...
    source: str = ""  # "builtin:NAME" or a file path

    def vertices_base(self) -> NDArray[np.float64]:
        return apply(self.T_base_scene, self.vertices)

    def triangle_labels(self) -> NDArray[np.int32]:
        """Per-triangle label: the largest vertex label, so a triangle touching the wound counts as wound."""
        return self.labels[self.triangles].max(axis=1).astype(np.int32)
