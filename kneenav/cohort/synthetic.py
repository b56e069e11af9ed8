"""A synthetic cohort: plausible femurs derived from the shared real femurs.

Each synthetic femur is a real femur (every mesh of the base femur folder, see
:mod:`kneenav.cohort.bases`, in name order; every other round mirrored, so both sides
appear) carried through a smooth deformation
``phi: R^3 -> R^3`` built in the base femur's anatomical frame (origin knee centre, z
proximal along the mechanical axis, y anterior, ``m = side_sign * x`` lateral; H = knee-hip
distance). Its ground-truth landmarks are the base landmarks carried through the *same*
``phi`` (points mapped as points; the anatomic-axis direction recomputed from two mapped
axis points 50 mm apart; ML width and AP depth scaled by phi's stretch at the knee).
Hip and knee centres stay on the frame's z axis, so the mechanical axis keeps its meaning.

Components (each parameter drawn from a normal distribution truncated at +-2.5 SD, as a
variation *about* the base femur's own anatomy):

* overall size: isotropic scale about the knee centre, SD 5.5 % -- adult femoral length
  ~ 45 cm with SD ~ 2.3-2.6 cm (Trotter M, Gleser GC, Am J Phys Anthropol 10:463, 1952);
* distal ML width: SD 5 % (ML width 75 +- 4 mm in women, 85 +- 5 mm in men: Hitt K et al.,
  J Bone Joint Surg Am 85-A Suppl 4:115, 2003); distal AP/ML aspect ratio: SD 4 % (Hitt
  2003; Mahfouz M et al., Clin Orthop 470:172, 2012). Applied as a scaling of x and y with
  weight 1 up to 40 mm above the knee centre, blending smoothly (smoothstep) to 0 at 120 mm;
* shaft bowing: anterior bow SD 4 mm and lateral bow SD 2 mm at mid-shaft, shape
  ``16 t^2 (1 - t)^2`` with ``t = z / H`` (zero value and slope at knee and hip). Anterior
  bow radius 120 +- 36 cm (Egol KA et al., J Orthop Trauma 18:410, 2004) is a sagitta of
  ~ 17 +- 5 mm over a 40 cm chord;
* femoral torsion: twist about the mechanical axis of angle ``tau * smoothstep(t; 0.15,
  0.85)`` (positive tau: more anteversion, the neck turned anteriorly), SD 7 deg (adult
  anteversion ~ 8-15 deg with SD 7-9 deg: Yoshioka Y, Cooke TD, J Orthop Res 5:86, 1987);
* condylar asymmetry: distal joint-line tilt ``dz = -tan(alpha) m w_c(z)`` (alpha > 0: the
  lateral condyle shorter, i.e. the distal femur more valgus; mLDFA SD ~ 2 deg, Bellemans J
  et al., Clin Orthop 470:45, 2012) with alpha SD 1.5 deg, and posterior condylar asymmetry
  ``dy = -tan(beta) m w_c(z) w_post(y)`` (posterior condylar angle 3-5 +- 1.5-2 deg: Berger
  RA et al., Clin Orthop 286:40, 1993) with beta SD 1.5 deg; ``w_c`` is 1 below 10 mm and 0
  above 60 mm, ``w_post`` a logistic weight (10 mm) on the posterior side.

The deformation is smooth (C1) and, for these ranges, one-to-one; the deformed meshes keep
the base topology. Values derived from one shared femur are of course correlated with it:
this is a test bed with exact ground truth, not a population model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..anatomy.landmarks import POINT_FIELDS, FemurLandmarks
from ..errors import KneenavError
from ..surface import Surface
from .bases import CHECKOUT_FEMURS, base_femurs, mesh_identity

__all__ = [
    "SyntheticFemur",
    "synthetic_cohort",
    "deform_points",
    "deform_landmarks",
    "draw_parameters",
    "base_femurs",
    "PARAMETER_SD",
    "FEMURS",
]

#: the checkout's shared real femurs (see :func:`kneenav.cohort.bases.femurs_dir`)
FEMURS = CHECKOUT_FEMURS

#: SD of each deformation parameter (units in the name); see the module docstring
PARAMETER_SD = {
    "size_scale": 0.055,
    "ml_scale": 0.05,
    "ap_ml_aspect": 0.04,
    "anterior_bow_mm": 4.0,
    "lateral_bow_mm": 2.0,
    "torsion_deg": 7.0,
    "condylar_tilt_deg": 1.5,
    "posterior_condylar_deg": 1.5,
}


@dataclass(frozen=True, eq=False)
class SyntheticFemur:
    """One synthetic femur: mesh, ground-truth landmarks and the parameters that made it."""

    id: str
    surface: Surface
    landmarks: FemurLandmarks
    base: str
    mirrored: bool
    params: dict = field(default_factory=dict)
    #: :func:`~kneenav.cohort.bases.mesh_identity` of the (unmirrored) base femur
    base_key: str = ""

    @property
    def name(self) -> str:
        return self.id


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def draw_parameters(rng: np.random.Generator) -> dict:
    """One draw of every deformation parameter (truncated normal, +-2.5 SD)."""
    out = {}
    for k, sd in PARAMETER_SD.items():
        z = rng.standard_normal()
        while abs(z) > 2.5:
            z = rng.standard_normal()
        out[k] = float(z * sd)
    return out


def deform_points(points, params: dict, base: FemurLandmarks) -> np.ndarray:
    """phi(points): the smooth deformation of the module docstring (mm, base coordinates)."""
    F = base.frame()
    u = base.to_frame(points)
    x, y, z = u[:, 0].copy(), u[:, 1].copy(), u[:, 2].copy()
    H = float(np.linalg.norm(base.hip_center - base.knee_center))
    sg = base.side_sign
    m = sg * x
    # condylar asymmetry (distal joint line and posterior condyles)
    wc = 1.0 - _smoothstep((z - 10.0) / 50.0)
    wpost = 1.0 / (1.0 + np.exp(y / 10.0))
    z = z - np.tan(np.radians(params.get("condylar_tilt_deg", 0.0))) * m * wc
    y = y - np.tan(np.radians(params.get("posterior_condylar_deg", 0.0))) * m * wc * wpost
    # distal ML / AP proportions
    wd = 1.0 - _smoothstep((z - 40.0) / 80.0)
    fml = 1.0 + params.get("ml_scale", 0.0)
    fap = fml * np.exp(params.get("ap_ml_aspect", 0.0))
    x = x * (1.0 + (fml - 1.0) * wd)
    y = y * (1.0 + (fap - 1.0) * wd)
    # shaft bowing
    t = np.clip(z / H, 0.0, 1.0)
    bump = 16.0 * t**2 * (1.0 - t) ** 2
    y = y + params.get("anterior_bow_mm", 0.0) * bump
    x = x + sg * params.get("lateral_bow_mm", 0.0) * bump
    # torsion about the mechanical axis: more anteversion = neck turned anteriorly
    ang = -sg * np.radians(params.get("torsion_deg", 0.0)) * _smoothstep((t - 0.15) / 0.7)
    c, s = np.cos(ang), np.sin(ang)
    x, y = c * x - s * y, s * x + c * y
    # overall size about the knee centre
    k = 1.0 + params.get("size_scale", 0.0)
    v = np.c_[x, y, z] * k
    return v @ F[:3, :3].T + F[:3, 3]


def deform_landmarks(base: FemurLandmarks, params: dict) -> FemurLandmarks:
    """Base landmarks carried through :func:`deform_points` (see the module docstring)."""
    pts = np.array([getattr(base, f) for f in POINT_FIELDS])
    a0 = base.anatomic_axis_point
    a1 = a0 + 50.0 * base.anatomic_axis_direction
    moved = deform_points(np.vstack([pts, a0, a1]), params, base)
    kw = dict(zip(POINT_FIELDS, moved[: len(POINT_FIELDS)], strict=True))
    k = 1.0 + params.get("size_scale", 0.0)
    fml = 1.0 + params.get("ml_scale", 0.0)
    fap = fml * np.exp(params.get("ap_ml_aspect", 0.0))
    return replace(
        base,
        anatomic_axis_direction=moved[-1] - moved[-2],
        ml_width_mm=base.ml_width_mm * k * fml,
        ap_depth_mm=base.ap_depth_mm * k * fap,
        info={**base.info, "synthetic": True},
        **kw,
    )



def synthetic_cohort(
    n: int,
    rng: np.random.Generator | int | None = None,
    *,
    bases=None,
    prefix: str = "P",
    directory=None,
) -> list[SyntheticFemur]:
    """``n`` synthetic femurs ``P01, P02, ...`` (see the module docstring).

    Femur i derives from base ``i % len(bases)``, mirrored on odd rounds
    (``(i // len(bases)) % 2 == 1``). ``rng`` (Generator or seed) draws the parameters in
    femur order, so a cohort is reproducible from its seed. ``bases``: a list of
    ``(name, Surface, FemurLandmarks)``; default :func:`base_femurs` of ``directory``.
    """
    if int(n) < 1:
        raise KneenavError("a cohort needs at least one femur")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    bases = list(bases) if bases is not None else base_femurs(directory)
    keys = [mesh_identity(surf) for _, surf, _ in bases]
    width = max(2, len(str(int(n))))
    out = []
    for i in range(int(n)):
        name, surf, lm = bases[i % len(bases)]
        mirrored = (i // len(bases)) % 2 == 1
        if mirrored:
            from ..anatomy.mirror import mirror

            surf, lm, _ = mirror(surf, lm)
        params = draw_parameters(rng)
        V = deform_points(surf.vertices, params, lm)
        pid = f"{prefix}{i + 1:0{width}d}"
        s = Surface(V, surf.faces, name=pid)
        out.append(SyntheticFemur(pid, s, deform_landmarks(lm, params), name, mirrored, params,
                                  keys[i % len(bases)]))
    return out
