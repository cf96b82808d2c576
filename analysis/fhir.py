"""The measurement as a FHIR R4 Observation (LOINC 72287-6 wound size panel, UCUM units).

No subject: the bundle holds no patient identity (DESIGN.md), the receiving system links the
Observation to its patient. The scan id is the identifier. Perimeter and the wound bed surface
area have no LOINC code: they go under a local code system.
"""

from __future__ import annotations

from typing import Any

LOINC = "http://loinc.org"
UCUM = "http://unitsofmeasure.org"
LOCAL = "urn:woundscan:measurement"

# (measurement key, code system, code, text, UCUM unit)
COMPONENTS = (
    ("length_mm", LOINC, "39126-8", "Wound length (Feret diameter in the wound plane)", "mm"),
    ("width_mm", LOINC, "39125-0", "Wound width (across the length)", "mm"),
    ("max_depth_mm", LOINC, "39127-6", "Wound depth (deepest point below the virtual skin)", "mm"),
    ("area_mm2", LOINC, "89260-4", "Wound area (virtual skin lid)", "mm2"),
    ("volume_mm3", LOINC, "94083-3", "Wound volume (between virtual skin and wound bed)", "mm3"),
    ("perimeter_mm", LOCAL, "perimeter", "Wound perimeter (3-D rim length)", "mm"),
    ("wound_surface_area_mm2", LOCAL, "wound-bed-surface-area", "Wound bed surface area", "mm2"),
)


def observation(measurements: dict[str, Any], *, scan_id: str, effective: str | None, flags: dict[str, bool],
                software: str) -> dict[str, Any]:
    values = measurements["measurements"]
    comps = []
    for key, system, code, text, unit in COMPONENTS:
        m = values.get(key)
        if m is None or m.get("value") is None:
            continue
        comps.append({"code": {"coding": [{"system": system, "code": code}], "text": text},
                      "valueQuantity": {"value": round(float(m["value"]), 2), "unit": unit, "system": UCUM,
                                        "code": unit}})
    raised = [k for k, v in flags.items() if v]
    obs: dict[str, Any] = {
        "resourceType": "Observation",
        "identifier": [{"system": "urn:woundscan:scan-id", "value": scan_id}],
        "status": "preliminary" if raised else "final",
        "category": [{"coding": [{"system": "http://terminology.hl7.org/CodeSystem/observation-category",
                                  "code": "exam"}]}],
        "code": {"coding": [{"system": LOINC, "code": "72287-6"}], "text": "Wound size panel"},
        "method": {"text": f"woundscan 3-D scan analysis ({measurements['method']['lid']} virtual skin)"},
        "device": {"display": software},
        "component": comps,
    }
    if effective:
        obs["effectiveDateTime"] = effective
    notes = ["uncertainty (1 sigma): " + ", ".join(
        f"{k} {values[k]['uncertainty']:.2f}" for k, *_ in COMPONENTS
        if values.get(k) and values[k].get("uncertainty") is not None)]
    if raised:
        notes.append("quality flags: " + ", ".join(raised))
    obs["note"] = [{"text": t} for t in notes]
    return obs
