"""Landmark files: kneenav JSON, CSV and 3D Slicer Markups (``.mrk.json``).

The format follows the file name: ``*.mrk.json`` -> Slicer Markups, ``*.json`` -> kneenav
JSON (``FemurLandmarks.to_dict``), ``*.csv`` -> CSV. Coordinates are the femur mesh's own
coordinates, in mm.

**CSV** (``name,x,y,z`` header, one landmark per row)::

    name,x,y,z
    hip_center,12.1,40.2,-3.0          # the nine point landmarks (POINT_FIELDS)
    ...
    anatomic_axis_direction,0.05,-0.02,0.998   # unit vector, proximal
    side,right,,
    ml_width_mm,81.8,,
    ap_depth_mm,67.6,,
    info.head_radius_mm,23.0,,         # optional numeric diagnostics

Every row ends with a newline (a file whose last line does not was cut short and is
refused); a landmark named twice, or a name not listed above, is refused.

**Slicer Markups**: one ``Fiducial`` markup whose control points are labelled by the
landmark names (each label once). ``coordinateSystem`` is honoured on reading (RAS ->
LPS negates x and y; the mesh coordinates are taken as LPS, which is how Slicer loads
STL/PLY/OBJ models);
files are written in LPS, as current Slicer does. Fields that are not points travel as
follows: the anatomic axis direction as an extra control point ``anatomic_axis_point_2``
100 mm proximal along the axis; side, ML width and AP depth as ``key=value`` pairs in the
markup's ``description`` (and in the hip-centre point's description). A hand-made Slicer
file may omit all of these: then the axis direction falls back to the mechanical axis
(``anatomic_axis_point``, if absent, to the hip-knee midpoint), the side is recomputed
from the handedness of (medial, anterior, proximal) given by the epicondyles, the
Whiteside line and the mechanical axis, and ML width / AP depth are approximated by the
epicondylar width and the trochlear-groove-to-posterior-condyle distance along the AP axis.

Whatever the format, a declared side that contradicts the geometry (the lateral epicondyle
on the patient's left of the medial one on a "right" femur, see
``FemurLandmarks.geometric_side``) is refused rather than silently skipping a mirroring.
"""

from __future__ import annotations

import csv
import io as _io
import os
from pathlib import Path

import numpy as np

from ..errors import KneenavError
from ..io import input_file, read_json, read_text, write_json_atomic
from .landmarks import POINT_FIELDS, SIDES, FemurLandmarks, side_from_points

__all__ = ["read_landmarks", "write_landmarks", "landmark_format"]

SLICER_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
_AXIS_POINT_2 = "anatomic_axis_point_2"
_AXIS_POINT_2_MM = 100.0


def landmark_format(path) -> str:
    """'slicer', 'json' or 'csv' from the file name; KneenavError for anything else."""
    if not isinstance(path, (str, os.PathLike)):
        raise KneenavError(f"a landmark file name must be a path, got {type(path).__name__}")
    name = Path(path).name.lower()
    if name.endswith(".mrk.json"):
        return "slicer"
    if name.endswith(".json"):
        return "json"
    if name.endswith(".csv"):
        return "csv"
    raise KneenavError(
        f"{path}: unknown landmark file type; use .json (kneenav), .csv or .mrk.json (3D Slicer)"
    )


def write_landmarks(landmarks: FemurLandmarks, path, *, coordinate_system: str = "LPS") -> Path:
    """Write landmarks to ``path`` in the format its extension names (see module doc)."""
    if not isinstance(landmarks, FemurLandmarks):
        raise KneenavError("write_landmarks needs a FemurLandmarks")
    p = Path(path)
    fmt = landmark_format(p)
    if fmt == "json":
        write_json_atomic(p, {"format": "kneenav-femur-landmarks", "version": 1,
                              **_jsonable(landmarks.to_dict())})
    elif fmt == "csv":
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(_to_csv(landmarks))
    else:
        write_json_atomic(p, _to_slicer(landmarks, coordinate_system))
    return p


def read_landmarks(path) -> FemurLandmarks:
    """Read a landmark file (.json, .csv or .mrk.json); bad or missing files -> KneenavError."""
    fmt = landmark_format(path)
    p = input_file(path, "landmark file")
    try:
        if fmt == "json":
            d = read_json(p)
            if not isinstance(d, dict):
                raise KneenavError(f"{p}: expected a JSON object of landmarks")
            return FemurLandmarks.from_dict(d)
        if fmt == "csv":
            return _from_csv(read_text(p, "landmark file"))
        return _from_slicer(read_json(p))
    except KneenavError as exc:
        msg = str(exc)
        raise KneenavError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise KneenavError(f"{p}: malformed landmark file ({exc})") from None


# --------------------------------------------------------------------------- helpers
def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    if isinstance(obj, (np.integer, int)) and not isinstance(obj, bool):
        return int(obj)
    return obj


def _to_csv(lm: FemurLandmarks) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "x", "y", "z"])
    for n in (*POINT_FIELDS, "anatomic_axis_direction"):
        w.writerow([n, *(repr(float(v)) for v in getattr(lm, n))])
    w.writerow(["side", lm.side, "", ""])
    w.writerow(["ml_width_mm", repr(lm.ml_width_mm), "", ""])
    w.writerow(["ap_depth_mm", repr(lm.ap_depth_mm), "", ""])
    for k, v in lm.info.items():
        if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            w.writerow([f"info.{k}", repr(float(v)), "", ""])
    return buf.getvalue()


_CSV_SCALARS = ("side", "ml_width_mm", "ap_depth_mm")


def _from_csv(text: str) -> FemurLandmarks:
    if text.strip() and not text.endswith(("\n", "\r")):
        # every writer ends its last row with a newline; a file without one was cut short,
        # possibly mid-number ("ap_depth_mm,6" for 67.6)
        last = text.splitlines()[-1]
        raise KneenavError(
            f"the file ends in the middle of a line ({last[:60]!r}): it looks truncated; "
            "if it is complete, end it with a newline"
        )
    d: dict = {}
    info: dict = {}
    seen: dict = {}
    try:  # line by line: a stray carriage return must not trip the csv module
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as exc:
        raise KneenavError(f"not a readable CSV file ({exc})") from None
    for lineno, row in enumerate(rows, 1):
        if not row or not row[0].strip() or row[0].strip().startswith("#"):
            continue
        name = row[0].strip()
        vals = [c.strip() for c in row[1:]]
        if name == "name" and lineno == seen.get("name", lineno):
            seen["name"] = lineno
            continue
        if name in seen:
            raise KneenavError(
                f"line {lineno}: {name!r} appears twice (first on line {seen[name]}); keep one"
            )
        seen[name] = lineno
        known = (*POINT_FIELDS, "anatomic_axis_direction", *_CSV_SCALARS)
        if name not in known and not name.startswith("info."):
            raise KneenavError(
                f"line {lineno}: unknown landmark {name!r}; rows are named {', '.join(known)} "
                "or info.<diagnostic>"
            )
        try:
            if name in (*POINT_FIELDS, "anatomic_axis_direction"):
                if len(vals) < 3 or any(v == "" for v in vals[:3]) or any(vals[3:]):
                    raise ValueError("needs exactly x, y, z")
                d[name] = [float(v) for v in vals[:3]]
            elif name == "side":
                d[name] = vals[0]
            elif name in ("ml_width_mm", "ap_depth_mm"):
                if any(vals[1:]):
                    raise ValueError("needs one value")
                d[name] = float(vals[0])
            elif name.startswith("info."):
                info[name[5:]] = float(vals[0])
        except (ValueError, IndexError) as exc:
            raise KneenavError(f"line {lineno} ({name}): bad value {vals!r} ({exc})") from None
    d["info"] = info
    return FemurLandmarks.from_dict(d)


def _to_slicer(lm: FemurLandmarks, coordinate_system: str) -> dict:
    cs = coordinate_system.upper()
    if cs not in ("LPS", "RAS"):
        raise KneenavError(f"coordinate_system must be 'LPS' or 'RAS', got {coordinate_system!r}")
    flip = np.array([-1.0, -1.0, 1.0]) if cs == "RAS" else np.ones(3)
    desc = f"side={lm.side}; ml_width_mm={lm.ml_width_mm!r}; ap_depth_mm={lm.ap_depth_mm!r}"
    pts = {n: getattr(lm, n) for n in POINT_FIELDS}
    pts[_AXIS_POINT_2] = lm.anatomic_axis_point + _AXIS_POINT_2_MM * lm.anatomic_axis_direction
    cps = []
    for i, (n, p) in enumerate(pts.items(), 1):
        cps.append({
            "id": str(i), "label": n, "description": desc if n == "hip_center" else "",
            "associatedNodeID": "", "position": [float(v) for v in p * flip],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined",
        })
    return {
        "@schema": SLICER_SCHEMA,
        "markups": [{
            "type": "Fiducial", "coordinateSystem": cs, "coordinateUnits": "mm",
            "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
            "description": desc,
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": [0.4, 1.0, 1.0],
                        "selectedColor": [1.0, 0.5, 0.5], "propertiesLabelVisibility": True,
                        "pointLabelsVisibility": True, "textScale": 3.0, "glyphType": "Sphere3D",
                        "glyphScale": 1.0, "glyphSize": 5.0, "useGlyphScale": True},
        }],
    }


def _parse_desc(text: str) -> dict:
    out = {}
    for part in str(text or "").split(";"):
        if "=" in part:
            k, v = part.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def _from_slicer(doc) -> FemurLandmarks:
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list) or not doc["markups"]:
        raise KneenavError("not a 3D Slicer markups file (no 'markups' list)")
    mk = doc["markups"][0]
    cs = str(mk.get("coordinateSystem", "LPS")).upper()
    if cs not in ("LPS", "RAS"):
        raise KneenavError(f"unsupported coordinateSystem {cs!r}; expected LPS or RAS")
    units = str(mk.get("coordinateUnits", "mm"))
    if units != "mm":
        raise KneenavError(f"coordinateUnits is {units!r}; landmarks must be in mm")
    flip = np.array([-1.0, -1.0, 1.0]) if cs == "RAS" else np.ones(3)
    pts: dict = {}
    meta = _parse_desc(mk.get("description", ""))
    for cp in mk.get("controlPoints", []):
        if not isinstance(cp, dict):
            raise KneenavError("a control point is not a JSON object")
        label = str(cp.get("label", "")).strip()
        if cp.get("positionStatus", "defined") != "defined":
            continue
        if label in pts:
            raise KneenavError(f"two control points are labelled {label!r}; keep one")
        pts[label] = np.asarray(cp["position"], dtype=float).reshape(3) * flip
        if label == "hip_center":
            meta = {**_parse_desc(cp.get("description", "")), **meta}
    missing = [n for n in POINT_FIELDS if n not in pts and n != "anatomic_axis_point"]
    if missing:
        raise KneenavError(
            f"markups file lacks control points labelled {missing}; label each point with its "
            "landmark name"
        )
    d = {n: pts[n] for n in POINT_FIELDS if n in pts}
    d.setdefault("anatomic_axis_point", 0.5 * (d["hip_center"] + d["knee_center"]))
    if _AXIS_POINT_2 in pts:
        d["anatomic_axis_direction"] = pts[_AXIS_POINT_2] - d["anatomic_axis_point"]
    else:
        d["anatomic_axis_direction"] = d["hip_center"] - d["knee_center"]
    side = meta.get("side")
    if side is None:
        side = side_from_points(d["hip_center"], d["knee_center"], d["medial_epicondyle"],
                                d["lateral_epicondyle"], d["trochlear_groove"],
                                d["intercondylar_notch"])
        if side is None:
            raise KneenavError(
                "the markups give no side and the epicondyles do not tell it (their axis is "
                "nearly along the AP axis); add 'side=left' or 'side=right' to the description"
            )
    if side not in SIDES:
        raise KneenavError(f"side={side!r} in the markups description; use left or right")
    # geometry-only provisional record for recomputing sizes (checks the side too)
    prov = FemurLandmarks(side=side, ml_width_mm=1.0, ap_depth_mm=1.0, **d)
    try:
        ml = float(meta["ml_width_mm"]) if "ml_width_mm" in meta else prov.epicondylar_width_mm
        if "ap_depth_mm" in meta:
            ap = float(meta["ap_depth_mm"])
        else:
            y = prov.to_frame(np.array([prov.trochlear_groove, prov.medial_posterior_condyle,
                                        prov.lateral_posterior_condyle]))[:, 1]
            ap = float(y[0] - y[1:].min())
    except ValueError as exc:
        raise KneenavError(f"bad width in the markups description ({exc})") from None
    return FemurLandmarks(side=side, ml_width_mm=ml, ap_depth_mm=ap, **d)
