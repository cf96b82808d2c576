"""Phantoms that "heal" (issue 20): a built-in phantom's target wound at a later visit.

``build_healed_phantom(name, size=…, depth=…, necrosis=…)`` builds the same body with the target
wound scaled about its centre in the skin's tangent plane (rim, bowl position, undermining extent:
``size``), made shallower (wall-foot depth and bowl: ``depth``) and/or with more of its floor
necrotic (``necrosis``: the floor share; the old necrotic patch stays, a new region appears, from
the same noise field). The skin, its texture and the other lesions are those of the built-in
phantom, so a visit pair differs only in the wound — and the built-in phantoms are unchanged (their
specs are not touched; ``texture.PATTERNS`` gains derived entries only).

Ground truth is measured on the built mesh, as for the built-in phantoms.
"""

from __future__ import annotations

import threading
from dataclasses import replace

from woundscan.mocks.phantoms import texture
from woundscan.mocks.phantoms.catalog import CATALOG, PhantomSpec
from woundscan.mocks.scene import Scene, SceneError

__all__ = ["HEALING_VARIANTS", "healed_spec", "build_healed_phantom"]

# named variants for the bench and the tests: (size, depth, necrosis floor share or None)
HEALING_VARIANTS: dict[str, tuple[float, float, float | None]] = {
    "smaller": (0.8, 0.7, None),  # 36 % less area, a shallower bed
    "necrosis": (1.0, 1.0, 0.35),  # same geometry, a new region of necrosis
}

_lock = threading.Lock()
_cache: dict[tuple, Scene] = {}


def healed_spec(name: str, *, size: float = 0.8, depth: float = 0.7, necrosis: float | None = None) -> PhantomSpec:
    if name not in CATALOG:
        raise SceneError(f"unknown phantom {name!r}; built-in phantoms: {', '.join(CATALOG)}")
    if not (0.2 <= size <= 1.0 and 0.2 <= depth <= 1.0):
        raise SceneError(f"healing: size {size} and depth {depth} must lie in [0.2, 1] (a wound heals, it does "
                         "not grow)")
    spec = CATALOG[name]
    w = spec.wounds[0]
    rim = replace(w.rim, a_m=w.rim.a_m * size, b_m=w.rim.b_m * size, smooth_m=w.rim.smooth_m * size)
    tissue = w.tissue
    if necrosis is not None:
        if not 0.0 <= necrosis < 0.9:
            raise SceneError(f"healing: necrosis share {necrosis} must lie in [0, 0.9)")
        tissue = f"{w.tissue}+necrosis{necrosis:g}"
        base = texture.PATTERNS[w.tissue]
        texture.PATTERNS.setdefault(tissue, {**base, "necrosis": float(necrosis)})
    healed = replace(w, rim=rim, depth_m=w.depth_m * depth, bowl_m=w.bowl_m * depth,
                     bowl_center=(w.bowl_center[0] * size, w.bowl_center[1] * size),
                     undermine=tuple((c, hw, ext * size) for c, hw, ext in w.undermine),
                     wall_run_min_m=w.wall_run_min_m * depth, tissue=tissue)
    # the name is kept: it seeds the geometry and texture noise, so skin and texture stay the same
    return replace(spec, wounds=(healed,) + tuple(spec.wounds[1:]))


def build_healed_phantom(name: str, *, size: float = 0.8, depth: float = 0.7, necrosis: float | None = None,
                         seed: int = 0) -> Scene:
    """The built-in phantom ``name`` at a later visit (a private copy; built once per process)."""
    from woundscan.mocks.phantoms import build_spec

    key = (name, float(size), float(depth), necrosis, int(seed))
    with _lock:
        hit = _cache.get(key)
        if hit is None:
            scene, _ = build_spec(healed_spec(name, size=size, depth=depth, necrosis=necrosis), int(seed))
            tag = f"healed(size={size:g},depth={depth:g}" + (f",necrosis={necrosis:g})" if necrosis is not None
                                                              else ")")
            scene.name = f"{name}~{tag}"
            scene.source = f"builtin:{name}~{tag}"
            scene.extras["healed_from"] = name
            scene.extras["healing"] = {"size": size, "depth": depth, "necrosis": necrosis}
            _cache[key] = hit = scene
    return hit.copy()
