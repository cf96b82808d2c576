"""Point classes (seed 001, section 5, "point cloud analysis").

Two kinds of evidence, computed in two places:

* **Edge points** come from one view's depth image: a pixel whose 3×3 neighbourhood holds a depth
  jump steeper than the scanner can measure a continuous surface (``depth_edges``). The seed adds
  edges to catch *self-occlusion* and *reflective surfaces seen at a low angle*; both show up in a
  structured-light grid either as a jump (the occluder's rim and the far surface beside it) or as
  a hole of unmeasured pixels (camera or projector shadow, glossy dropout). So a pixel next to an
  unmeasured region is an edge too, unless the region is explained away: too small to matter (a
  few dropped pixels are sensor noise) or the valid pixel sits at the limit of the scanner's
  working range (then its neighbour is most likely just out of range, not hidden).
* **Core / outlier / frontier** come from the fused model: core points have at least
  ``core_min_neighbors`` model points within ``radius_m``, outliers fewer; frontier points are
  non-edge points with both core and outlier points in their neighbourhood — the border of
  under-sampled surface (a hole's rim, a grazing-angle strip). Counting is vectorised (one
  ``cKDTree.query_pairs`` for every neighbour pair, then bincounts per class), which is what the
  seed means by "simplified to be easily parallelisable".

The model (``woundscan.nbv.model``) samples the fused surface on a ``point_voxel_m`` grid (one point per
occupied voxel), so densities do not grow with the number of overlapping views and the default
threshold is a fraction of what a fully sampled surface gives: ``π r² / v²`` voxels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import cKDTree

from woundscan.core.config import StrictModel
from woundscan.core.types import PHOXI_M_RANGE_M
from woundscan.nbv.types import PointClass


class ClassifyConfig(StrictModel):
    """Thresholds of the point classes. Defaults suit the PhoXi M at 0.5–0.8 m, full or half resolution
    (0.35 / 0.7 mm pixel footprint at 0.65 m) with the model sampled at 1 mm."""

    # --- edges (per view, depth image) ---
    edge_jump_px: float = Field(8.0, ge=1.0, le=100.0,
                                description="a depth jump to a 3×3 neighbour larger than this many pixel "
                                            "footprints (z / f, ×√2 on diagonals) is a discontinuity; 8 ≈ a "
                                            "surface steeper than 83° to the ray, which the scanner does not measure")
    edge_min_jump_m: float = Field(0.002, ge=0.0, le=0.05,
                                   description="never call a jump smaller than this an edge (noise floor)")
    edge_min_hole_px: int = Field(6, ge=1, le=100000,
                                  description="unmeasured regions smaller than this (8-connected pixels) are dropouts, "
                                              "not shadows or occlusions")
    edge_range_m: tuple[float, float] = Field(PHOXI_M_RANGE_M,
                                              description="scanner working range; a valid pixel within "
                                                          "edge_range_margin_m of either limit does not make "
                                                          "edges next to unmeasured pixels (they are out of range)")
    edge_range_margin_m: float = Field(0.02, ge=0.0, le=0.5)
    # --- density classes (fused model) ---
    radius_m: float = Field(0.003, gt=0.0, le=0.05, description="neighbourhood radius for point density")
    point_voxel_m: float = Field(0.001, ge=0.0002, le=0.01,
                                 description="spacing the model samples the fused surface at (one point per voxel)")
    core_fraction: float = Field(0.7, gt=0.0, le=1.0,
                                 description="core needs this share of the π r²/v² points a fully sampled flat "
                                             "patch gives; the rim of a hole has about half a disc (a little more "
                                             "on a small round hole), a full patch never less than ~0.85")
    core_min_neighbors: int | None = Field(None, ge=1, le=100000,
                                           description="explicit neighbour count for core (overrides core_fraction)")
    frontier_min_each: int = Field(1, ge=1, le=1000,
                                   description="a frontier point has at least this many core and this many outlier "
                                               "neighbours")
    workers: int = Field(-1, ge=-1, le=64, description="cKDTree ball-query threads of density_counts (-1 = all "
                                                     "cores; counts do not depend on it); classify_points "
                                                     "counts neighbour pairs on one thread")

    def min_neighbors(self) -> int:
        if self.core_min_neighbors is not None:
            return int(self.core_min_neighbors)
        return max(1, int(math.ceil(self.core_fraction * math.pi * self.radius_m ** 2 / self.point_voxel_m ** 2)))


_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def estimate_focal_px(points_grid: NDArray[np.floating]) -> float:
    """Horizontal focal length (pixels) of an organised cloud, from col = fx·x/z + cx over valid pixels.

    For views whose intrinsics are not at hand (e.g. synthetic ViewData); exact for a pinhole grid.
    """
    p = np.asarray(points_grid)
    valid = np.isfinite(p[..., 2]) & (p[..., 2] > 0)
    rows, cols = np.nonzero(valid)
    if len(cols) < 2:
        raise ValueError("estimate_focal_px: need at least two valid pixels")
    a = p[rows, cols, 0].astype(np.float64) / p[rows, cols, 2]
    if np.ptp(a) <= 0:
        raise ValueError("estimate_focal_px: valid pixels span no horizontal angle")
    fx, _ = np.polyfit(a, cols.astype(np.float64), 1)
    return float(abs(fx))


def depth_edges(points_grid: NDArray[np.floating], fx: float | None = None,
                cfg: ClassifyConfig | None = None) -> NDArray[np.bool_]:
    """H×W edge mask of an organised scan (H×W×3 scanner-frame points, NaN where unmeasured).

    A valid pixel is an edge when a 3×3 neighbour is valid and its depth differs by more than the
    discontinuity threshold, or when a neighbour is unmeasured because of occlusion, shadow or
    gloss (see the module docstring for how out-of-range and dropout pixels are told apart).
    """
    cfg = cfg or ClassifyConfig()
    p = np.asarray(points_grid)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"depth_edges: expected an HxWx3 organised cloud, got shape {p.shape}")
    z = p[..., 2].astype(np.float32)
    valid = np.isfinite(z) & (z > 0)
    h, w = z.shape
    if not valid.any():
        return np.zeros((h, w), dtype=bool)
    f = float(fx) if fx is not None else estimate_focal_px(p)
    zz = np.where(valid, z, np.nan).astype(np.float32)
    pad_z = np.pad(zz, 1, constant_values=np.nan)
    footprint = np.where(valid, z / f, 0.0).astype(np.float32)

    jump = np.zeros((h, w), dtype=bool)
    for dr, dc in _NEIGHBOURS:
        nb = pad_z[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
        thr = np.maximum(cfg.edge_jump_px * footprint * (math.sqrt(2.0) if dr and dc else 1.0),
                         cfg.edge_min_jump_m)
        with np.errstate(invalid="ignore"):
            jump |= np.abs(nb - zz) > thr  # NaN neighbours compare False

    # Unmeasured regions big enough to be shadows/occlusions, next to a pixel well inside the range.
    invalid = (~valid).astype(np.uint8)
    n_lab, lab, stats, _ = cv2.connectedComponentsWithStats(invalid, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= cfg.edge_min_hole_px
    big[0] = False  # label 0 is the valid pixels
    big_hole = big[lab] & (invalid > 0)
    near_hole = cv2.dilate(big_hole.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    lo, hi = cfg.edge_range_m
    in_range = (z > lo + cfg.edge_range_margin_m) & (z < hi - cfg.edge_range_margin_m)
    return valid & (jump | (near_hole & in_range))


def dilate_grid_flags(flags: NDArray[np.bool_], pixels: NDArray[np.integer], grid_shape: tuple[int, int],
                      iterations: int = 1) -> NDArray[np.bool_]:
    """Per-point flags grown by ``iterations`` pixels in the view's scan grid (3×3 dilation)."""
    img = np.zeros(grid_shape, dtype=np.uint8)
    px = np.asarray(pixels)
    img[px[:, 0], px[:, 1]] = np.asarray(flags, dtype=np.uint8)
    if iterations > 0:
        img = cv2.dilate(img, np.ones((3, 3), np.uint8), iterations=iterations)
    return img[px[:, 0], px[:, 1]].astype(bool)


def density_counts(points: NDArray[np.floating], radius_m: float, query: NDArray[np.floating] | None = None,
                   tree: cKDTree | None = None, workers: int = 1) -> NDArray[np.int64]:
    """Number of ``points`` within ``radius_m`` of each query point (the point itself included)."""
    t = tree if tree is not None else cKDTree(np.asarray(points, dtype=np.float64))
    q = t.data if query is None else np.asarray(query, dtype=np.float64)
    if len(q) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(t.query_ball_point(q, radius_m, return_length=True, workers=workers), dtype=np.int64)


def classify_points(points: NDArray[np.floating], edge: NDArray[np.bool_] | None = None,
                    cfg: ClassifyConfig | None = None, analyse: NDArray[np.bool_] | None = None,
                    tree: cKDTree | None = None) -> tuple[NDArray[np.int8], NDArray[np.int64]]:
    """Classes and neighbour counts of ``points`` (N×3, sampled on ``cfg.point_voxel_m``).

    ``edge`` marks points that are (still) edges; they keep the EDGE class. ``analyse`` limits
    which points get a class (the volume of interest); every point counts as a neighbour, so the
    caller passes a context band of ``2·radius_m`` around the analysed region and points at its
    border are not mistaken for sparse ones. Points outside ``analyse`` come back as OUTLIER.
    """
    cfg = cfg or ClassifyConfig()
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    edge = np.zeros(n, dtype=bool) if edge is None else np.asarray(edge, dtype=bool)
    analyse = np.ones(n, dtype=bool) if analyse is None else np.asarray(analyse, dtype=bool)
    classes = np.full(n, PointClass.OUTLIER, dtype=np.int8)
    if n == 0:
        return classes, np.zeros(0, dtype=np.int64)
    # an unbalanced, non-compacted tree builds in half the time; query_pairs finds the same pairs
    # (only their order differs, and everything below is a count over them). Leaves of 32 points:
    # at the 1 mm model spacing a 3 mm ball holds ~28, and the pair search over 300k points took
    # ~10 % less CPU than with the default 16 (same pairs)
    tree = tree if tree is not None else cKDTree(p, leafsize=32, balanced_tree=False, compact_nodes=False)
    r = cfg.radius_m
    # Every neighbour pair once (a dual-tree traversal, about half the work of one ball query per
    # point); the per-point counts and the per-class neighbour counts below are then bincounts over
    # the same pairs instead of further tree queries. Same ``<= r`` rule as ``query_ball_point``.
    pairs = tree.query_pairs(r, output_type="ndarray")
    # the pairs array is (n_pairs, 2), C-ordered: its flat view lists both ends of every pair, and
    # the partner of flat entry f is entry f ^ 1. One bincount over that contiguous view gives the
    # same counts as one per column (a column is a strided view: 5× slower at 300k points)
    flat = pairs.reshape(-1)
    counts = np.bincount(flat, minlength=n) + 1
    dense = counts >= cfg.min_neighbors()
    core = dense & ~edge
    outlier = ~dense & ~edge
    classes[core] = PointClass.CORE
    classes[edge] = PointClass.EDGE

    cand = analyse & ~edge
    if cand.any() and core.any() and outlier.any():
        # a frontier point needs *other* core and outlier points around it (pairs never hold the
        # point itself; ``counts`` does, hence the correction of n_core for an outlier point).
        # Outlier and edge points are a small share: one pass over the pairs keeps the ends whose
        # partner is one of them, the two classes are told apart on that short remainder (counts
        # per point, so the order the ends are kept in does not matter)
        other = outlier | edge
        # the flat entries that are outlier or edge points: their partners (f ^ 1) are the ends to
        # keep — found without a reversed copy of the pairs' flags
        part = np.flatnonzero(other[flat])
        a = flat[part ^ 1]
        o = outlier[flat[part]]
        n_out = np.bincount(a[o], minlength=n)
        n_edge = np.bincount(a[~o], minlength=n)  # the other kept partners are edge points
        n_core = counts - n_out - outlier - n_edge
        frontier = cand & (n_out >= cfg.frontier_min_each) & (n_core >= cfg.frontier_min_each)
        classes[frontier] = PointClass.FRONTIER
    classes[~analyse] = PointClass.OUTLIER
    return classes, counts
