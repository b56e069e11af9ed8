"""A synthetic cohort: plausible femurs derived from the shared real femurs.

Each synthetic femur is a real femur (LHDL CT right, MC22 right, MC22 left; every other
round mirrored, so both sides appear) carried through a smooth deformation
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

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..anatomy.landmarks import POINT_FIELDS, FemurLandmarks
from ..errors import KneenavError
from ..surface import Surface

__all__ = [
    "SyntheticFemur",
    "synthetic_cohort",
    "deform_points",
    "deform_landmarks",
    "draw_parameters",
    "base_femurs",
    "write_cohort",
    "synthetic_manifest",
    "PARAMETER_SD",
    "FEMURS",
]

#: the shared real femurs (LHDL CT right, MC22 right and left): ``shared/data/femurs``
#: beside the repository; pass ``directory=`` to :func:`base_femurs` to use another copy
FEMURS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "femurs"
#: written beside manifest.csv by :func:`write_cohort`: what made the cohort (n, seed)
COHORT_INFO = "cohort.json"
BASES = (("LHDL_CT_femur_r", "right"), ("MC22_femur_r", "right"), ("MC22_femur_l", "left"))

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


def _landmarks_for(surface: Surface, side: str) -> FemurLandmarks:
    from ..anatomy import detect_landmarks

    return detect_landmarks(surface, side=side)


def base_femurs(directory=FEMURS) -> list[tuple[str, Surface, FemurLandmarks]]:
    """The shared real femurs with their landmarks (landmark file beside the mesh, if any,
    else :func:`kneenav.anatomy.detect_landmarks`), from ``directory`` (default
    :data:`FEMURS`)."""
    d = FEMURS if directory is None else Path(directory)
    if not d.is_dir():
        raise KneenavError(
            f"the base femur folder {d} does not exist; pass directory= (or --femurs) "
            "pointing at the shared femurs (LHDL_CT_femur_r.ply, MC22_femur_r.ply, "
            "MC22_femur_l.ply)"
        )
    out = []
    for stem, side in BASES:
        p = d / f"{stem}.ply"
        if not p.exists():
            continue
        s = Surface.load(p, name=stem)
        lmp = p.with_name(stem + ".landmarks.json")
        if lmp.exists():
            from ..anatomy.files import read_landmarks

            lm = read_landmarks(lmp)
        else:
            lm = _landmarks_for(s, side)
        out.append((stem, s, lm))
    if not out:
        raise KneenavError(
            f"no base femurs found in {d}; pass directory= pointing at the shared femurs "
            "(LHDL_CT_femur_r.ply, MC22_femur_r.ply, MC22_femur_l.ply)"
        )
    return out


def synthetic_cohort(
    n: int,
    rng: np.random.Generator | int | None = None,
    *,
    bases=None,
    prefix: str = "P",
    directory=FEMURS,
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
        out.append(SyntheticFemur(pid, s, deform_landmarks(lm, params), name, mirrored, params))
    return out


def write_cohort(cohort, out_dir, *, seed=None) -> Path:
    """Write meshes (PLY), landmark files and ``manifest.csv`` (+ ``parameters.csv``, and
    ``cohort.json`` with the cohort's size and ``seed``)."""
    import pandas as pd

    from ..anatomy.files import write_landmarks

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, prows = [], []
    for f in cohort:
        mesh = out / f"{f.id}.ply"
        lmp = out / f"{f.id}.landmarks.json"
        f.surface.mesh.export(mesh)
        write_landmarks(f.landmarks, lmp)
        rows.append({"id": f.id, "mesh": mesh.name, "landmarks": lmp.name,
                     "side": f.landmarks.side})
        prows.append({"id": f.id, "base": f.base, "mirrored": f.mirrored, **f.params})
    pd.DataFrame(rows).to_csv(out / "manifest.csv", index=False)
    pd.DataFrame(prows).to_csv(out / "parameters.csv", index=False)
    (out / "README.json").write_text(json.dumps(
        {"what": "kneenav synthetic cohort", "parameter_sd": PARAMETER_SD}, indent=2))
    (out / COHORT_INFO).write_text(json.dumps(
        {"n": len(rows), "seed": None if seed is None else int(seed)}, indent=2))
    return out / "manifest.csv"


def synthetic_manifest(out_dir, n: int, seed: int, *, directory=FEMURS) -> Path:
    """``out_dir/manifest.csv`` of an ``n``-femur synthetic cohort drawn with ``seed``.

    Written when absent; an existing cohort is reused only when its ``cohort.json`` says
    it has the same ``n`` and ``seed`` (else :class:`KneenavError`).
    """
    out = Path(out_dir)
    manifest = out / "manifest.csv"
    info_path = out / COHORT_INFO
    if manifest.exists():
        info = None
        if info_path.exists():
            try:
                info = json.loads(info_path.read_text())
            except json.JSONDecodeError:
                info = None
        want = {"n": int(n), "seed": int(seed)}
        have = None if not isinstance(info, dict) else {k: info.get(k) for k in want}
        if have != want:
            said = "an unknown size and seed" if have is None else (
                f"n={have['n']}, seed={have['seed']}")
            raise KneenavError(
                f"{out} holds a synthetic cohort of another configuration ({said}; this run: "
                f"n={n}, seed={seed}): use a new --out or the same settings"
            )
        return manifest
    return write_cohort(synthetic_cohort(n, seed, directory=directory), out, seed=seed)
