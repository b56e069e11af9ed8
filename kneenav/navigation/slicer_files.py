"""Files 3D Slicer opens, written from an accepted registration (:func:`write_slicer_folder`),
and the ITK transform reader for ``--init``.

Every file is in the patient frame (the points' frame; LPS for scans), mm, so the folder
loads by drag and drop without any parent transform:

* ``PatientToAtlas.tfm`` / ``.h5``  ITK affine transforms. The file holds **patient_to_atlas**
  (the registration, LPS): ITK's resampling direction, ``TransformPoint`` maps a patient
  point to the atlas. Slicer reads a transform file as the *from parent* transform, so the
  transform node it makes moves what is put under it by the inverse, **atlas_to_patient**:
  put an atlas-frame model (the shipped atlas mesh) under it to see it on the patient.
* ``AtlasModel.ply`` (or ``.stl`` / ``.vtk``)  the atlas surface mapped into the patient frame.
* ``DigitizedPoints.vtk``  the points as vertices with point scalars ``residual_mm``.
* ``Landmarks.mrk.json``  the atlas landmarks mapped into the patient (Fiducial markups).
* ``Axes.mrk.json``  the mechanical and AP axes (two Line markups).
* ``ResectionPlane.mrk.json``  the distal resection plane (Plane markup, ``pointNormal``:
  one control point on the plane, ``normal`` and ``baseToNode`` whose z column is it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import KneenavError
from ..io import input_file, write_json_atomic, write_text_atomic
from ..transforms import as_transform
from .display import Scene

__all__ = ["write_slicer_folder", "write_itk_transform", "read_itk_transform",
           "plane_markup", "line_markup", "MARKUPS_SCHEMA", "MESH_FORMATS"]

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                  "Markups/Resources/Schema/markups-schema-v1.0.3.json#")
MESH_FORMATS = ("ply", "stl", "vtk")


def write_itk_transform(patient_to_atlas, path) -> Path:
    """Write the registration as an ITK affine transform (.tfm text or .h5): the file maps
    patient points to the atlas (see the module doc for how Slicer applies it)."""
    import SimpleITK as sitk

    T = as_transform(patient_to_atlas, name="registration")
    tf = sitk.AffineTransform(3)
    tf.SetMatrix(tuple(float(v) for v in T[:3, :3].ravel()))
    tf.SetTranslation(tuple(float(v) for v in T[:3, 3]))
    try:
        sitk.WriteTransform(tf, str(path))
    except RuntimeError as exc:
        raise KneenavError(f"cannot write ITK transform {path}: {str(exc)[:200]}") from None
    return Path(path)


def read_itk_transform(path) -> np.ndarray:
    """The 4 x 4 of an ITK transform file (.tfm, .txt, .h5, .mat) holding one affine (or
    rigid/similarity) transform, in the file's own direction (for a kneenav file:
    patient -> atlas)."""
    import SimpleITK as sitk

    p = input_file(path, "transform file")
    try:
        tf = sitk.ReadTransform(str(p))
    except RuntimeError as exc:
        raise KneenavError(f"{p} is not a readable ITK transform: {str(exc)[:200]}") from None
    if tf.GetDimension() != 3:
        raise KneenavError(f"{p} holds a {tf.GetDimension()}-D transform; give a 3-D one")
    tf = tf.Downcast()
    if isinstance(tf, sitk.CompositeTransform):
        if tf.GetNumberOfTransforms() != 1:
            raise KneenavError(f"{p} holds {tf.GetNumberOfTransforms()} transforms; give one")
        tf = tf.GetNthTransform(0).Downcast()
    if not hasattr(tf, "GetMatrix") or not hasattr(tf, "GetTranslation"):
        raise KneenavError(f"{p} holds a {tf.GetName()}, not an affine transform")
    A = np.array(tf.GetMatrix(), dtype=float).reshape(3, 3)
    c = np.array(tf.GetCenter(), dtype=float)
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = np.array(tf.GetTranslation(), dtype=float) + c - A @ c  # ITK's centre
    return as_transform(T, name=f"transform in {p}")


def _control_point(i: int, label: str, p) -> dict:
    return {"id": str(i), "label": label, "description": "", "associatedNodeID": "",
            "position": [float(v) for v in p], "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0,
                                                               -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}


def _markup(kind: str, name: str, points: list[tuple[str, np.ndarray]], color) -> dict:
    return {"type": kind, "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm",
            "locked": True, "fixedNumberOfControlPoints": True, "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(points),
            "controlPoints": [_control_point(i, lab, p) for i, (lab, p) in enumerate(points, 1)],
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": list(color),
                        "selectedColor": list(color), "propertiesLabelVisibility": True,
                        "pointLabelsVisibility": True, "textScale": 3.0,
                        "glyphType": "Sphere3D", "glyphScale": 1.0, "glyphSize": 5.0,
                        "useGlyphScale": True}}


def line_markup(name: str, a, b, color=(0.2, 0.6, 1.0)) -> dict:
    """A Line markup from point ``a`` to ``b`` (LPS mm)."""
    return _markup("Line", name, [(f"{name}-start", np.asarray(a)), (f"{name}-end",
                                                                      np.asarray(b))], color)


def plane_markup(name: str, origin, frame: np.ndarray, half_size_mm: float = 40.0) -> dict:
    """A ``pointNormal`` Plane markup: one control point at ``origin``, ``frame`` a 4 x 4
    whose x, y columns lie in the plane and z is the unit normal (LPS)."""
    mk = _markup("Plane", name, [(name, np.asarray(origin))], (1.0, 0.4, 0.2))
    base = np.eye(4)
    base[:3, :3] = frame[:3, :3]
    h = float(half_size_mm)
    mk.update({"fixedNumberOfControlPoints": True, "planeType": "pointNormal",
               "sizeMode": "absolute", "autoScalingSizeFactor": 1.0,
               "center": [float(v) for v in origin],
               "normal": [float(v) for v in frame[:3, 2]],
               "size": [2 * h, 2 * h], "planeBounds": [-h, h, -h, h],
               "objectToBase": np.eye(4).ravel().tolist(), "baseToNode": base.ravel().tolist(),
               "orientation": frame[:3, :3].ravel().tolist()})
    return mk


def _doc(*markups: dict) -> dict:
    return {"@schema": MARKUPS_SCHEMA, "markups": list(markups)}


def _vtk_polydata(points, *, polygons=None, vertices=False, scalars=None) -> str:
    """Legacy ASCII VTK POLYDATA in LPS (the header says so, as Slicer writes it)."""
    P = np.asarray(points, dtype=float)
    out = ["# vtk DataFile Version 4.2", "vtk output SPACE=LPS", "ASCII", "DATASET POLYDATA",
           f"POINTS {len(P)} double", "\n".join(" ".join(f"{v:.6f}" for v in p) for p in P)]
    for kind, cells in (("VERTICES", np.arange(len(P))[:, None] if vertices else None),
                        ("POLYGONS", polygons)):
        if cells is None:
            continue
        C = np.asarray(cells, dtype=np.int64)
        rows = np.column_stack([np.full(len(C), C.shape[1]), C])
        out += [f"{kind} {len(C)} {rows.size}", "\n".join(" ".join(map(str, r)) for r in rows)]
    if scalars is not None:
        name, values = scalars
        out += [f"POINT_DATA {len(P)}", f"SCALARS {name} double 1", "LOOKUP_TABLE default",
                "\n".join(f"{v:.6f}" for v in values)]
    return "\n".join(out) + "\n"


def write_slicer_folder(scene: Scene, folder, atlas_landmarks, mesh_format: str = "ply"
                        ) -> list[Path]:
    """Write the Slicer files of an accepted registration's ``scene`` (see the module doc)
    into ``folder``; ``atlas_landmarks`` are the atlas's own (mapped here). Returns paths."""
    from ..anatomy.files import write_landmarks

    if mesh_format not in MESH_FORMATS:
        raise KneenavError(f"mesh format must be one of {MESH_FORMATS}, got {mesh_format!r}")
    out = Path(folder)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise KneenavError(f"cannot create the folder {out}: {exc.strerror}") from None
    P2A = np.linalg.inv(scene.atlas_to_patient)
    written = [write_itk_transform(P2A, out / "PatientToAtlas.tfm"),
               write_itk_transform(P2A, out / "PatientToAtlas.h5")]
    model = out / f"AtlasModel.{mesh_format}"
    if mesh_format == "vtk":
        write_text_atomic(model, _vtk_polydata(scene.atlas_vertices, polygons=scene.atlas_faces))
    else:
        import trimesh

        trimesh.Trimesh(scene.atlas_vertices, scene.atlas_faces, process=False).export(model)
    written.append(model)
    pts = out / "DigitizedPoints.vtk"
    write_text_atomic(pts, _vtk_polydata(scene.points, vertices=True,
                                         scalars=("residual_mm", scene.residual_mm)))
    written.append(pts)
    written.append(write_landmarks(atlas_landmarks.transformed(scene.atlas_to_patient),
                                   out / "Landmarks.mrk.json", coordinate_system="LPS"))
    axes = out / "Axes.mrk.json"
    write_json_atomic(axes, _doc(line_markup("MechanicalAxis", *scene.mechanical_axis),
                                 line_markup("APAxis", *scene.ap_axis, color=(0.2, 1.0, 0.4))))
    plane = out / "ResectionPlane.mrk.json"
    write_json_atomic(plane, _doc(plane_markup("ResectionPlane", scene.resection.point,
                                               scene.resection_matrix)))
    return written + [axes, plane]
