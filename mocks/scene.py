"""The simulated bench's scene: a labelled, coloured triangle mesh plus its sidecar metadata.

File format (DESIGN.md "Fixed interfaces"): a PLY triangle mesh in metres with per-vertex
``red green blue`` (uchar) and an integer ``label`` (0 skin/background, 1 granulation, 2 fibrin,
3 necrosis; ≥ 1 is wound), and a JSON sidecar with the same stem holding ``T_base_scene``,
``start_look_at``, ``glossy_labels`` and ``ground_truth``.

Optional extensions this module reads and writes (other tools may ignore them):

* an integer vertex property ``wound_id``: 0 off any wound, 1 the target wound, 2… other lesions
  in the same scene (a triangle's id is the largest of its vertices', like its label). Scenes
  with neighbouring lesions need it so coverage and ground truth refer to the *target* wound.
* any extra sidecar keys (kept in ``Scene.extras``) and extra ``ground_truth`` keys (kept there).

Open3D's PLY reader drops custom vertex properties, hence ``plyfile`` for I/O; Open3D is still
used for the mesh sanity checks (non-manifold edges) so the rules match what the sensors'
ray casting and the analysis tools rely on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from woundscan.core.errors import ConfigError
from woundscan.core.transforms import apply, check_T, rotate

LABEL_SKIN, LABEL_GRANULATION, LABEL_FIBRIN, LABEL_NECROSIS = 0, 1, 2, 3
LABEL_NAMES = {LABEL_SKIN: "skin", LABEL_GRANULATION: "granulation", LABEL_FIBRIN: "fibrin",
               LABEL_NECROSIS: "necrosis"}
MAX_LABEL = LABEL_NECROSIS
TARGET_WOUND_ID = 1
SCENE_FORMAT_VERSION = 1

# sidecar keys with a meaning in the format; everything else is preserved in Scene.extras
_SIDECAR_KEYS = ("T_base_scene", "start_look_at", "glossy_labels", "ground_truth", "name")


class SceneError(ConfigError):
    """A scene file (PLY + sidecar) or a scene name is unusable. The message names file and problem."""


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
    # per-vertex lesion id (0 none, 1 target, 2… neighbours); None: every wound vertex is the target
    wound_ids: NDArray[np.int32] | None = None
    extras: dict[str, Any] = field(default_factory=dict)  # unknown sidecar keys, preserved on save

    def vertices_base(self) -> NDArray[np.float64]:
        return apply(self.T_base_scene, self.vertices)

    def triangle_labels(self) -> NDArray[np.int32]:
        """Per-triangle label: the largest vertex label, so a triangle touching the wound counts as wound."""
        return self.labels[self.triangles].max(axis=1).astype(np.int32)

    def triangle_wound_ids(self) -> NDArray[np.int32]:
        """Per-triangle lesion id (largest vertex id); without ``wound_ids`` every wound triangle is 1."""
        if self.wound_ids is None:
            return (self.triangle_labels() >= 1).astype(np.int32)
        return self.wound_ids[self.triangles].max(axis=1).astype(np.int32)

    def target_triangle_mask(self) -> NDArray[np.bool_]:
        """Triangles of the target wound: label ≥ 1 and (if ids are given) lesion id 1.

        This is the ground-truth wound surface for coverage; in a scene with neighbouring lesions
        "label ≥ 1" alone would count wounds the scan is not meant to cover.
        """
        wound = self.triangle_labels() >= 1
        if self.wound_ids is None:
            return wound
        return wound & (self.triangle_wound_ids() == TARGET_WOUND_ID)

    def to_o3d(self, frame: str = "base"):
        """An ``open3d.geometry.TriangleMesh`` with vertex colours (0..1) and vertex normals.

        ``frame`` is ``"base"`` (robot base, what the sensors see) or ``"scene"`` (the file's frame).
        """
        import open3d as o3d

        if frame == "base":
            v = self.vertices_base()
        elif frame == "scene":
            v = np.asarray(self.vertices, dtype=np.float64)
        else:
            raise ValueError(f"Scene.to_o3d: frame must be 'base' or 'scene', got {frame!r}")
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.ascontiguousarray(v)),
                                         o3d.utility.Vector3iVector(np.ascontiguousarray(self.triangles, np.int32)))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(self.colors, dtype=np.float64) / 255.0)
        mesh.compute_vertex_normals()
        return mesh

    def vertex_normals(self, frame: str = "scene") -> NDArray[np.float64]:
        """Area-weighted vertex normals (unit), in the scene or base frame."""
        v = np.asarray(self.vertices, dtype=np.float64)
        t = self.triangles
        fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        n = np.zeros_like(v)
        for k in range(3):
            np.add.at(n, t[:, k], fn)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        return rotate(self.T_base_scene, n) if frame == "base" else n

    def copy(self) -> "Scene":
        return Scene(self.name, self.vertices.copy(), self.triangles.copy(), self.colors.copy(), self.labels.copy(),
                     self.T_base_scene.copy(), self.start_look_at.copy(), tuple(self.glossy_labels),
                     json.loads(json.dumps(_jsonable(self.ground_truth))), self.source,
                     None if self.wound_ids is None else self.wound_ids.copy(),
                     json.loads(json.dumps(_jsonable(self.extras))))


# ----------------------------------------------------------------------------------------------
# validation


def sidecar_path(ply_path: str | Path) -> Path:
    p = Path(ply_path)
    return p.with_suffix(".json")


def _fail(source: str, problem: str) -> SceneError:
    return SceneError(f"{source}: {problem}")


def validate_mesh(vertices: NDArray, triangles: NDArray, labels: NDArray, source: str,
                  colors: NDArray | None = None, wound_ids: NDArray | None = None, *,
                  open3d_checks: bool = True) -> None:
    """Raise SceneError naming ``source`` if the mesh is unusable for the simulated sensors.

    ``open3d_checks=False`` replaces Open3D's edge-manifold test (≈ 0.5 s on a phantom) by an
    equivalent edge count; the built-in phantoms use it, files from outside always get Open3D's.
    """
    v = np.asarray(vertices)
    t = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise _fail(source, f"empty mesh: no vertices (vertex array shape {v.shape})")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise _fail(source, f"empty mesh: no triangles (face array shape {t.shape})")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise _fail(source, f"{int(bad.sum())} vertices have NaN/inf coordinates (first: vertex {i} = {v[i].tolist()})")
    if t.min() < 0 or t.max() >= len(v):
        row = int(np.flatnonzero((t < 0).any(axis=1) | (t >= len(v)).any(axis=1))[0])
        raise _fail(source, f"faces reference missing vertices: face {row} = {t[row].tolist()} "
                            f"but there are only {len(v)} vertices")
    lab = np.asarray(labels)
    if lab.shape != (len(v),):
        raise _fail(source, f"label array has shape {lab.shape}, expected ({len(v)},)")
    if lab.size and (lab.min() < 0 or lab.max() > MAX_LABEL):
        bad_vals = sorted(set(np.unique(lab[(lab < 0) | (lab > MAX_LABEL)]).tolist()))[:5]
        raise _fail(source, f"labels outside 0..{MAX_LABEL}: {bad_vals} "
                            f"(0 skin/background, 1 granulation, 2 fibrin, 3 necrosis)")
    if colors is not None and np.asarray(colors).shape != (len(v), 3):
        raise _fail(source, f"colour array has shape {np.asarray(colors).shape}, expected ({len(v)}, 3)")
    if wound_ids is not None:
        w = np.asarray(wound_ids)
        if w.shape != (len(v),) or (w.size and w.min() < 0):
            raise _fail(source, "wound_id must be one non-negative integer per vertex")
    degenerate = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])
    if degenerate.any():
        raise _fail(source, f"{int(degenerate.sum())} faces repeat a vertex (first: face "
                            f"{int(np.flatnonzero(degenerate)[0])})")
    if not open3d_checks:
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]).astype(np.int64)
        e.sort(axis=1)
        keys, counts = np.unique(e[:, 0] * len(v) + e[:, 1], return_counts=True)
        if (counts > 2).any():
            k = int(keys[np.argmax(counts > 2)])
            raise _fail(source, f"non-manifold mesh: {int((counts > 2).sum())} edges are shared by more than two "
                                f"faces (first: vertices {[k // len(v), k % len(v)]})")
        return
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.ascontiguousarray(v, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.ascontiguousarray(t, dtype=np.int32)))
    if not mesh.is_edge_manifold(allow_boundary_edges=True):
        edges = np.asarray(mesh.get_non_manifold_edges(allow_boundary_edges=True))
        raise _fail(source, f"non-manifold mesh: {len(edges)} edges are shared by more than two faces "
                            f"(first: vertices {edges[0].tolist()})")


def _parse_T(value: Any, source: str) -> NDArray[np.float64]:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(source, f"T_base_scene must be a 4x4 list of numbers, got {str(value)[:60]}") from None
    try:
        return check_T(T, "T_base_scene")
    except ValueError as e:
        raise _fail(source, f"bad transform: {e}") from None


def _parse_point(value: Any, key: str, source: str) -> NDArray[np.float64]:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(source, f"{key} must be [x, y, z] in metres, got {str(value)[:60]}") from None
    if p.shape != (3,) or not np.isfinite(p).all():
        raise _fail(source, f"{key} must be 3 finite numbers [x, y, z] in metres (base frame), got {str(value)[:60]}")
    return p


def _parse_glossy(value: Any, source: str) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(x, int) and not isinstance(x, bool) for x in value):
        raise _fail(source, f"glossy_labels must be a list of integer labels, got {str(value)[:60]}")
    bad = [x for x in value if not 0 <= x <= MAX_LABEL]
    if bad:
        raise _fail(source, f"glossy_labels has labels outside 0..{MAX_LABEL}: {bad}")
    return tuple(sorted(set(value)))


def _parse_ground_truth(value: Any, source: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(source, f"ground_truth must be an object, got {type(value).__name__}")
    for key in ("perimeter_mm", "area_mm2", "volume_mm3"):
        if key in value and value[key] is not None:
            x = value[key]
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0:
                raise _fail(source, f"ground_truth.{key} must be a finite non-negative number or null, got {x!r}")
    return dict(value)


# ----------------------------------------------------------------------------------------------
# PLY + JSON I/O


def _read_ply(path: Path):
    from plyfile import PlyData, PlyParseError

    try:
        # fast path: triangle faces read as one fixed-size array (plyfile checks every face really
        # has 3 vertices and raises otherwise); any other layout takes the general reader below
        return PlyData.read(str(path), known_list_len={"face": {"vertex_indices": 3, "vertex_index": 3}})
    except (PlyParseError, ValueError, KeyError):
        pass
    try:
        return PlyData.read(str(path), mmap=False)
    except PlyParseError as e:
        raise _fail(str(path), f"not a valid PLY file: {e}") from None
    except (ValueError, OSError, EOFError) as e:
        raise _fail(str(path), f"cannot read PLY file: {e}") from None


def _faces(ply, source: str) -> NDArray[np.int32]:
    if "face" not in ply:
        raise _fail(source, "empty mesh: the PLY file has no 'face' element")
    face = ply["face"]
    names = face.data.dtype.names or ()
    key = "vertex_indices" if "vertex_indices" in names else "vertex_index" if "vertex_index" in names else None
    if key is None:
        raise _fail(source, f"face element has no 'vertex_indices' list (properties: {list(names)})")
    col = face.data[key]
    if len(col) == 0:
        return np.zeros((0, 3), dtype=np.int32)
    if col.dtype != object:
        arr = np.asarray(col)
    else:
        lengths = np.fromiter((len(f) for f in col), dtype=np.int64, count=len(col))
        if (lengths != 3).any():
            i = int(np.flatnonzero(lengths != 3)[0])
            raise _fail(source, f"faces must be triangles: face {i} has {lengths[i]} vertices")
        arr = np.vstack(col)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _fail(source, f"faces must be triangles, got face array of shape {arr.shape}")
    if arr.dtype.kind not in "iu":
        raise _fail(source, f"face vertex indices must be integers, got {arr.dtype}")
    return arr.astype(np.int64)


def load_scene(path: str | Path) -> Scene:
    """Read a scene file (PLY + same-stem JSON sidecar) and validate it; SceneError names file and problem."""
    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise _fail(src, "scene file does not exist")
    side = sidecar_path(p)
    if not side.is_file():
        raise _fail(src, f"missing sidecar {side.name} (JSON with T_base_scene, start_look_at, glossy_labels, "
                         "ground_truth)")
    ply = _read_ply(p)
    if "vertex" not in ply:
        raise _fail(src, "empty mesh: the PLY file has no 'vertex' element")
    vert = ply["vertex"].data
    names = vert.dtype.names or ()
    for k in ("x", "y", "z"):
        if k not in names:
            raise _fail(src, f"vertex element has no '{k}' property")
    if "label" not in names:
        raise _fail(src, "missing integer vertex property 'label' (0 skin, 1 granulation, 2 fibrin, 3 necrosis)")
    if vert.dtype["label"].kind not in "iu":
        raise _fail(src, f"vertex property 'label' must be an integer type, got {vert.dtype['label']}")
    for k in ("red", "green", "blue"):
        if k not in names:
            raise _fail(src, f"missing vertex colour property '{k}' (uchar)")
    vertices = np.column_stack([np.asarray(vert[k], dtype=np.float64) for k in ("x", "y", "z")]) \
        if len(vert) else np.zeros((0, 3))
    labels_raw = np.asarray(vert["label"], dtype=np.int64)
    rgb_raw = np.column_stack([np.asarray(vert[k]) for k in ("red", "green", "blue")]) if len(vert) \
        else np.zeros((0, 3))
    if rgb_raw.size and (rgb_raw.min() < 0 or rgb_raw.max() > 255):
        raise _fail(src, "vertex colours must be 0..255 (uchar)")
    wound_ids = None
    if "wound_id" in names:
        if vert.dtype["wound_id"].kind not in "iu":
            raise _fail(src, f"vertex property 'wound_id' must be an integer type, got {vert.dtype['wound_id']}")
        wound_ids = np.asarray(vert["wound_id"], dtype=np.int64)
    triangles = _faces(ply, src)
    validate_mesh(vertices, triangles, labels_raw, src, rgb_raw, wound_ids)

    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise _fail(str(side), f"sidecar is not valid JSON: {e}") from None
    except OSError as e:
        raise _fail(str(side), f"cannot read sidecar: {e.strerror}") from None
    if not isinstance(meta, dict):
        raise _fail(str(side), "sidecar must be a JSON object")
    for key in ("T_base_scene", "start_look_at"):
        if key not in meta:
            raise _fail(str(side), f"sidecar has no '{key}'")
    T = _parse_T(meta["T_base_scene"], str(side))
    look = _parse_point(meta["start_look_at"], "start_look_at", str(side))
    glossy = _parse_glossy(meta.get("glossy_labels", []), str(side))
    gt = _parse_ground_truth(meta.get("ground_truth", {}), str(side))
    extras = {k: v for k, v in meta.items() if k not in _SIDECAR_KEYS}
    name = meta.get("name") if isinstance(meta.get("name"), str) else p.stem
    return Scene(name=name, vertices=vertices, triangles=triangles.astype(np.int32),
                 colors=rgb_raw.astype(np.uint8), labels=labels_raw.astype(np.int32), T_base_scene=T,
                 start_look_at=look, glossy_labels=glossy, ground_truth=gt, source=src,
                 wound_ids=None if wound_ids is None else wound_ids.astype(np.int32), extras=extras)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def save_scene(scene: Scene, ply_path: str | Path) -> Path:
    """Write ``scene`` as binary little-endian PLY plus its JSON sidecar; returns the PLY path.

    The scene is validated first so a file this writes always loads.
    """
    from plyfile import PlyData, PlyElement

    p = Path(ply_path)
    if p.suffix.lower() != ".ply":
        raise SceneError(f"{p}: scene files must end in .ply")
    validate_mesh(scene.vertices, scene.triangles, scene.labels, f"scene {scene.name!r}", scene.colors,
                  scene.wound_ids)
    T = _parse_T(scene.T_base_scene, f"scene {scene.name!r}")
    look = _parse_point(scene.start_look_at, "start_look_at", f"scene {scene.name!r}")
    n = len(scene.vertices)
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "i4")]
    if scene.wound_ids is not None:
        fields.append(("wound_id", "i4"))
    vdata = np.empty(n, dtype=fields)
    v = np.asarray(scene.vertices, dtype=np.float64)
    vdata["x"], vdata["y"], vdata["z"] = v[:, 0], v[:, 1], v[:, 2]
    c = np.asarray(scene.colors)
    vdata["red"], vdata["green"], vdata["blue"] = c[:, 0], c[:, 1], c[:, 2]
    vdata["label"] = scene.labels
    if scene.wound_ids is not None:
        vdata["wound_id"] = scene.wound_ids
    fdata = np.empty(len(scene.triangles), dtype=[("vertex_indices", "i4", (3,))])
    fdata["vertex_indices"] = scene.triangles
    ply = PlyData([PlyElement.describe(vdata, "vertex"),
                   PlyElement.describe(fdata, "face", len_types={"vertex_indices": "u1"})],
                  text=False, byte_order="<", comments=[f"woundscan scene v{SCENE_FORMAT_VERSION}: {scene.name}",
                                                        "units: metres; label 0 skin 1 granulation 2 fibrin 3 necrosis"])
    p.parent.mkdir(parents=True, exist_ok=True)
    ply.write(str(p))
    meta = {"name": scene.name, "T_base_scene": T.tolist(), "start_look_at": look.tolist(),
            "glossy_labels": sorted(int(x) for x in scene.glossy_labels),
            "ground_truth": _jsonable(scene.ground_truth)}
    meta.update({k: _jsonable(v) for k, v in scene.extras.items() if k not in meta})
    sidecar_path(p).write_text(json.dumps(meta, indent=1), encoding="utf-8")
    return p
