"""Shape parameters of the six built-in phantoms.

Body-frame coordinates are chosen equal to the base frame's x/y (before the small yaw each scene
applies), so a wound at body (0.45, 0.0) sits 0.45 m from the robot's axis. Rim, depth and
undermining parameters were tuned so the *measured* ground truth lands on seed 000 Table 1 /
section 5 (see ``reference``); the test suite checks it stays within 5 %.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from woundscan.mocks.phantoms import texture
from woundscan.mocks.phantoms.bodies import Bump, Leg, RingBump, Torso
from woundscan.mocks.phantoms.geometry import RimSpec, SkinSpacing, WoundSpec
from woundscan.mocks.scene import LABEL_FIBRIN, LABEL_GRANULATION

SEYMOUR_SOURCE = "seed 000 Table 1 (Seymour II ground truth, industrial scan)"
VINNIE_SOURCE = "seed 000 section 5.1.4-5.1.6 (measured on the robot reconstruction; no published ground truth)"


@dataclass(frozen=True)
class PhantomSpec:
    name: str
    description: str
    body_part: str
    body: Any  # a heightfield with is_body / is_pillow
    wounds: tuple[WoundSpec, ...]  # the first is the target
    wound_base_xy: tuple[float, float]
    yaw_rad: float
    reference: dict[str, float | None]
    reference_source: str
    seed_view_count: int
    glossy_labels: tuple[int, ...]
    skin_tone: str
    notes: str = ""
    erythema_m: float = 0.004
    staining: float = 0.0
    stains: tuple[tuple[Any, tuple[int, int, int], float], ...] = ()  # (bump-shaped region, colour, weight)
    spacing: SkinSpacing = field(default_factory=SkinSpacing)


D = np.radians

# --- Seymour II: a lower torso on the mattress -------------------------------------------------

_stage4_torso = Torso(x0=0.47, y0=-0.04, half_width=0.19, height=0.165,
                      bumps=(Bump(0.47 - 0.085, -0.19, 0.07, 0.08, 0.022), Bump(0.47 + 0.085, -0.19, 0.07, 0.08, 0.022)))
STAGE4 = PhantomSpec(
    name="seymour-stage4",
    description="Stage 4 sacral pressure ulcer: large, deep, steep walls, undermined (tunnelling) under the "
                "rim in two directions, glossy granulation/slough bed with a necrotic patch",
    body_part="sacrum (lower torso, prone)",
    body=_stage4_torso,
    wounds=(WoundSpec(
        name="stage4", center_xy=(0.45, 0.0), orientation_rad=D(10),
        rim=RimSpec(a_m=0.05634, b_m=0.03980, harmonics=((3, 0.0665, 0.4), (4, 0.0466, 1.3), (6, 0.0599, 2.0),
                                                         (7, 0.0532, 0.9), (9, 0.0399, 0.7)), smooth_m=0.0015),
        depth_m=0.0121, depth_harmonics=((1, 0.22, 0.5), (2, 0.1, 1.0)), wall_run=0.35,
        bowl_m=0.00387, bowl_center=(0.008, -0.004),
        undermine=((D(20), D(45), 0.013), (D(200), D(30), 0.008)),
        bumps_m=0.0006, bumps_scale_m=0.005, tissue="stage4"),),
    wound_base_xy=(0.45, 0.0), yaw_rad=0.0,
    reference={"perimeter_mm": 334.9, "area_mm2": 7117.6, "volume_mm3": 100821.2},
    reference_source=SEYMOUR_SOURCE, seed_view_count=7,
    glossy_labels=(LABEL_GRANULATION, LABEL_FIBRIN), skin_tone="seymour",
    notes="undermined ~13 mm under the cranial-lateral rim and ~8 mm on the opposite side; "
          "the undermined pocket is included in the volume",
)

_stage3_torso = Torso(x0=0.53, y0=0.0, half_width=0.16, height=0.185, power=2.2,
                      bumps=(Bump(0.50, -0.02, 0.06, 0.09, 0.012),))
STAGE3 = PhantomSpec(
    name="seymour-stage3",
    description="Stage 3 pressure ulcer over the hip: moderate depth, undermined on two sides, granulation "
                "bed with slough",
    body_part="hip / greater trochanter (lower torso, lateral)",
    body=_stage3_torso,
    wounds=(WoundSpec(
        name="stage3", center_xy=(0.47, -0.03), orientation_rad=D(-15),
        rim=RimSpec(a_m=0.02937, b_m=0.02539, harmonics=((2, 0.0485, 0.3), (3, 0.0485, 1.1), (5, 0.0242, 2.4))),
        depth_m=0.00818, depth_harmonics=((1, 0.15, 2.0),), wall_run=0.3,
        bowl_m=0.00218, undermine=((D(80), D(35), 0.007), (D(260), D(30), 0.006)),
        bumps_m=0.0004, bumps_scale_m=0.004, tissue="stage3"),),
    wound_base_xy=(0.47, -0.03), yaw_rad=D(4),
    reference={"perimeter_mm": 175.7, "area_mm2": 2369.8, "volume_mm3": 21542.8},
    reference_source=SEYMOUR_SOURCE, seed_view_count=4,
    glossy_labels=(LABEL_GRANULATION,), skin_tone="seymour",
    notes="undermined ~7 mm and ~6 mm on two opposite sides",
)

_dehisced_torso = Torso(x0=0.47, y0=0.05, half_width=0.2, height=0.175, power=2.0)
DEHISCED = PhantomSpec(
    name="seymour-dehisced",
    description="5 1/2 inch dehisced abdominal surgical wound: long and narrow, deep with high-angled "
                "(near-vertical) sides",
    body_part="abdomen (lower torso, supine)",
    body=_dehisced_torso,
    wounds=(WoundSpec(
        name="dehisced", center_xy=(0.44, 0.03), orientation_rad=D(3),
        rim=RimSpec(a_m=0.06869, b_m=0.01238, p=1.6, harmonics=((7, 0.02, 0.5),), smooth_m=0.002),
        depth_m=0.01233, depth_harmonics=((2, -0.25, 0.0),), wall_run=0.10, wall_run_min_m=0.0008,
        bowl_m=0.00235, bumps_m=0.0004, bumps_scale_m=0.004, tissue="dehisced"),),
    wound_base_xy=(0.44, 0.03), yaw_rad=D(-3),
    reference={"perimeter_mm": 277.7, "area_mm2": 2400.0, "volume_mm3": 28090.9},
    reference_source=SEYMOUR_SOURCE, seed_view_count=4,
    glossy_labels=(LABEL_GRANULATION,), skin_tone="seymour",
    notes="walls ~84 deg; the ends are shallower than the middle",
)

# --- Vinnie: a lower leg on a pillow -------------------------------------------------------------

_LEG_X = 0.485
_leg = Leg(x0=_LEG_X, y_ankle=-0.10)


def _on_leg(leg: Leg, y: float, tilt_deg: float) -> tuple[float, float]:
    """xy of the skin point at ``tilt_deg`` from the top of the leg, on the robot (−x) side."""
    R = float(leg._radius(np.array([y]))[0])
    xa, _ = leg._axis(np.array([y]))
    return float(xa[0]) - R * np.sin(np.radians(tilt_deg)), y


_VL = _on_leg(_leg, 0.0, 30.0)
_VS_NEIGHBOUR = _on_leg(_leg, 0.078, 22.0)
_VENOUS_LARGE = WoundSpec(
    name="venous-large", center_xy=_VL, orientation_rad=D(5),
    rim=RimSpec(a_m=0.02113, b_m=0.01896, harmonics=((3, 0.0291, 0.2), (5, 0.0194, 1.7))),
    depth_m=0.0012, wall_run=0.0, wall_run_min_m=0.0025, bowl_m=0.0003, bumps_m=0.00015, bumps_scale_m=0.003,
    tissue="venous")
_VENOUS_SMALL = WoundSpec(
    name="venous-small", center_xy=_VS_NEIGHBOUR, orientation_rad=D(-10),
    rim=RimSpec(a_m=0.0196, b_m=0.0112, harmonics=((3, 0.0807, 0.9), (4, 0.0605, 0.1))),
    depth_m=0.0010, wall_run=0.0, wall_run_min_m=0.002, bowl_m=0.0002, bumps_m=0.0001, bumps_scale_m=0.003,
    tissue="venous_small")

VENOUS_LARGE = PhantomSpec(
    name="vinnie-venous-large",
    description="Large flat venous leg ulcer on the medial gaiter area, with the smaller venous ulcer 8 cm "
                "away on the same leg (the detector must pick the large one)",
    body_part="lower leg, medial (on a pillow)",
    body=_leg,
    wounds=(_VENOUS_LARGE, replace(_VENOUS_SMALL, wound_id=2)),
    wound_base_xy=(0.46, 0.02), yaw_rad=D(5),
    reference={"perimeter_mm": 130.18, "area_mm2": 1324.47, "volume_mm3": None},
    reference_source=VINNIE_SOURCE, seed_view_count=2,
    glossy_labels=(LABEL_GRANULATION, LABEL_FIBRIN), skin_tone="vinnie", staining=0.4,
    notes="shallow: 1.2 mm deep at the wall foot, ~1.9 mm at most in the bed (the model's ulcers are nearly "
          "flat; seed 000 measures no volume); a second lesion (wound_id 2) is the small venous ulcer",
)

_LDS = Bump(_VS_NEIGHBOUR[0] - 0.004, _VS_NEIGHBOUR[1] + 0.032, 0.007, 0.016, 0.0025)
_leg_lds = Leg(x0=_LEG_X, y_ankle=-0.10, bumps=(_LDS,))
VENOUS_SMALL = PhantomSpec(
    name="vinnie-venous-small",
    description="Small flat venous leg ulcer next to a raised lipodermatosclerosis ridge (a discoloured, "
                "curved non-wound lesion that stole the contour in seed 000)",
    body_part="lower leg, medial (on a pillow)",
    body=_leg_lds,
    wounds=(_VENOUS_SMALL,),
    wound_base_xy=(0.45, -0.04), yaw_rad=D(-4),
    reference={"perimeter_mm": 102.44, "area_mm2": 698.56, "volume_mm3": None},
    reference_source=VINNIE_SOURCE, seed_view_count=1,
    glossy_labels=(LABEL_GRANULATION, LABEL_FIBRIN), skin_tone="vinnie", staining=0.4,
    stains=((_LDS, texture.LIPODERMATOSCLEROSIS_RGB, 0.7),),
    notes="shallow: 1.0 mm deep at the wall foot, ~1.5 mm at most in the bed; the lipodermatosclerosis ridge "
          "is skin (label 0), 2.5 mm high",
)

_NP = _on_leg(_leg, 0.04, 20.0)
_leg_callus = Leg(x0=_LEG_X, y_ankle=-0.10, bumps=(RingBump(_NP[0], _NP[1], 0.0095, 0.0016, 0.0006),))
NEUROPATHIC = PhantomSpec(
    name="vinnie-neuropathic",
    description="Small deep neuropathic ulcer, punched out (vertical walls) with a raised callus rim",
    body_part="lower leg / ankle (on a pillow)",
    body=_leg_callus,
    wounds=(WoundSpec(
        name="neuropathic", center_xy=_NP, orientation_rad=D(0),
        rim=RimSpec(a_m=0.00727, b_m=0.00667, harmonics=((3, 0.0659, 0.5),), smooth_m=0.0008),
        depth_m=0.00243, wall_run=0.05, bowl_m=0.00071, bumps_m=0.0001, bumps_scale_m=0.002, tissue="neuropathic"),),
    wound_base_xy=(0.43, 0.0), yaw_rad=D(2),
    reference={"perimeter_mm": 44.07, "area_mm2": 150.97, "volume_mm3": 414.08},
    reference_source=VINNIE_SOURCE, seed_view_count=4,
    glossy_labels=(LABEL_GRANULATION,), skin_tone="vinnie",
    stains=((RingBump(_NP[0], _NP[1], 0.0095, 0.0022, 1.0), texture.CALLUS_RGB, 0.75),),
    notes="callus ring (skin, label 0) 0.6 mm high around the rim",
)

CATALOG: dict[str, PhantomSpec] = {s.name: s for s in (STAGE3, STAGE4, DEHISCED, VENOUS_LARGE, VENOUS_SMALL,
                                                       NEUROPATHIC)}
