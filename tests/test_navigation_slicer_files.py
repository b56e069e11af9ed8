"""Files 3D Slicer opens: the ITK transform read back with SimpleITK equals the
registration (LPS, patient -> atlas in the file), Markups carry the schema's fields, the
model is the atlas in the patient frame; readers for Slicer's inputs (--init, points)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk
import trimesh

from kneenav.cli import main
from kneenav.errors import KneenavError
from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.display import session_scene
from kneenav.navigation.slicer_files import read_itk_transform, write_slicer_folder
from kneenav.transforms import apply


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    f = tmp_path_factory.mktemp("s") / "session.json"
    s = NavigationSession(sim.demo_atlas(), "right", f)
    sim.simulate_digitization(s, sim.simulated_patient(8), np.random.default_rng(8))
    s.register()
    assert s.quality().accepted
    scene = session_scene(s)
    s.close()
    return f, scene


def test_folder_files_match_the_registration(registered, tmp_path):
    _, scene = registered
    atlas = sim.demo_atlas()
    files = write_slicer_folder(scene, tmp_path, atlas.landmarks)
    assert {p.name for p in files} == {
        "PatientToAtlas.tfm", "PatientToAtlas.h5", "AtlasModel.ply", "DigitizedPoints.vtk",
        "Landmarks.mrk.json", "Axes.mrk.json", "ResectionPlane.mrk.json"}
    P2A = np.linalg.inv(scene.atlas_to_patient)
    rng = np.random.default_rng(0)
    X = scene.points[:50] + rng.normal(0, 20, (50, 3))
    for name in ("PatientToAtlas.tfm", "PatientToAtlas.h5"):
        tf = sitk.ReadTransform(str(tmp_path / name))
        Y = np.array([tf.TransformPoint(tuple(map(float, x))) for x in X])
        assert np.allclose(Y, apply(P2A, X), atol=1e-6), name  # the file: patient -> atlas
        assert np.allclose(read_itk_transform(tmp_path / name), P2A, atol=1e-9)
    m = trimesh.load(tmp_path / "AtlasModel.ply", process=False)
    assert np.allclose(m.vertices, apply(scene.atlas_to_patient, atlas.surface.vertices),
                       atol=1e-4)
    # Markups: coordinateSystem, controlPoints, the plane's normal and baseToNode
    plane = json.loads((tmp_path / "ResectionPlane.mrk.json").read_text())
    assert plane["@schema"].endswith("markups-schema-v1.0.3.json#")
    mk = plane["markups"][0]
    assert mk["type"] == "Plane" and mk["coordinateSystem"] == "LPS"
    assert mk["planeType"] == "pointNormal" and len(mk["controlPoints"]) == 1
    origin = np.array(mk["controlPoints"][0]["position"])
    normal = np.array(mk["normal"])
    assert np.allclose(normal, scene.resection.normal, atol=1e-9)
    assert abs(scene.resection.signed_distance(origin[None])[0]) < 1e-6
    assert np.allclose(np.array(mk["baseToNode"]).reshape(4, 4)[:3, 2], normal)
    axes = json.loads((tmp_path / "Axes.mrk.json").read_text())["markups"]
    assert [a["type"] for a in axes] == ["Line", "Line"]
    mech = np.array([c["position"] for c in axes[0]["controlPoints"]])
    assert np.allclose(mech, scene.mechanical_axis)
    lm = json.loads((tmp_path / "Landmarks.mrk.json").read_text())["markups"][0]
    assert lm["coordinateSystem"] == "LPS" and lm["controlPoints"]
    knee = next(c for c in lm["controlPoints"] if c["label"] == "knee_center")
    assert np.allclose(knee["position"], scene.plan["knee_center"].point, atol=1e-6)
    vtk = (tmp_path / "DigitizedPoints.vtk").read_text().splitlines()
    assert "SPACE=LPS" in vtk[1] and f"POINTS {len(scene.points)} double" in vtk
    i = vtk.index("LOOKUP_TABLE default")
    assert np.allclose(np.array(vtk[i + 1:i + 1 + len(scene.points)], float),
                       scene.residual_mm, atol=1e-5)


def test_cli_export_from_a_session_and_from_a_register_result(registered, tmp_path, capsys):
    f, scene = registered
    assert main(["export", "--session", str(f), "--out", str(tmp_path / "a"),
                 "--mesh-format", "stl"]) == 0
    assert (tmp_path / "a" / "AtlasModel.stl").is_file()
    T = read_itk_transform(tmp_path / "a" / "PatientToAtlas.tfm")
    assert np.allclose(T, np.linalg.inv(scene.atlas_to_patient), atol=1e-9)
    # a rejected result is refused
    pts = tmp_path / "p.csv"
    np.savetxt(pts, scene.points, delimiter=",")
    res = {"transform": T.tolist(), "verdict": {"accepted": False, "reasons": ["RMS 3 mm"]},
           "atlas": sim.demo_atlas().name}
    (tmp_path / "m.json").write_text(json.dumps(res))
    assert main(["export", "--result", str(tmp_path / "m.json"), "--points", str(pts),
                 "--out", str(tmp_path / "b")]) == 2
    assert "rejected (RMS 3 mm)" in capsys.readouterr().err
    res["verdict"] = {"accepted": True, "rms_mm": 0.3}  # not what these points give
    (tmp_path / "m.json").write_text(json.dumps(res))
    assert main(["export", "--result", str(tmp_path / "m.json"), "--points", str(pts),
                 "--out", str(tmp_path / "b")]) == 2
    assert "give the points that were registered" in capsys.readouterr().err
    res["verdict"] = {"accepted": True, "rms_mm": float(np.sqrt(np.mean(scene.residual_mm**2)))}
    (tmp_path / "m.json").write_text(json.dumps(res))
    assert main(["export", "--result", str(tmp_path / "m.json"), "--points", str(pts),
                 "--out", str(tmp_path / "b"), "--mesh-format", "vtk"]) == 0
    assert (tmp_path / "b" / "AtlasModel.vtk").read_text().startswith("# vtk DataFile")


def test_read_itk_transform_refuses_what_is_not_one_affine(tmp_path):
    p = tmp_path / "bad.tfm"
    p.write_text("not a transform\n")
    with pytest.raises(KneenavError, match="not a readable ITK transform"):
        read_itk_transform(p)
    tf = sitk.BSplineTransform(3)
    sitk.WriteTransform(tf, str(tmp_path / "b.tfm"))
    with pytest.raises(KneenavError, match="not an affine"):
        read_itk_transform(tmp_path / "b.tfm")
    # a centred Euler transform: the centre is folded into the 4 x 4
    e = sitk.Euler3DTransform((10.0, 20.0, 30.0), 0.1, 0.2, 0.3, (1.0, 2.0, 3.0))
    sitk.WriteTransform(e, str(tmp_path / "e.tfm"))
    T = read_itk_transform(tmp_path / "e.tfm")
    x = (5.0, -7.0, 11.0)
    assert np.allclose(apply(T, np.array([x]))[0], e.TransformPoint(x))


def test_register_reads_slicer_inputs_and_draws_residuals(registered, tmp_path, capsys):
    """Points from .mrk.json and .fcsv (RAS, converted to LPS), --init from the exported
    .tfm, an .h5 and 4 x 4 text: the same registration; --plot writes the picture."""
    _, scene = registered
    P = scene.points
    ras = P * [-1, -1, 1]
    (tmp_path / "p.mrk.json").write_text(json.dumps({"markups": [{
        "type": "Fiducial", "coordinateSystem": "RAS",
        "controlPoints": [{"position": list(map(float, p))} for p in ras]}]}))
    (tmp_path / "p.fcsv").write_text(
        "# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        + "".join(f"{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,F-{i},,\n" for i, p in enumerate(ras)))
    P2A = np.linalg.inv(scene.atlas_to_patient)
    write_slicer_folder(scene, tmp_path, sim.demo_atlas().landmarks)
    np.savetxt(tmp_path / "init.txt", P2A)
    outs = []
    for pts, init in (("p.mrk.json", "PatientToAtlas.tfm"), ("p.fcsv", "PatientToAtlas.h5"),
                      ("p.mrk.json", "init.txt")):
        out = tmp_path / f"m{len(outs)}.json"
        rc = main(["register", str(tmp_path / pts), "--init", str(tmp_path / init), "--out",
                   str(out)] + (["--plot", str(tmp_path / "r.png")] if not outs else []))
        assert rc == 0, capsys.readouterr()
        outs.append(np.array(json.loads(out.read_text())["transform"]))
    assert all(np.allclose(T, outs[0], atol=1e-6) for T in outs)
    assert np.allclose(outs[0], P2A, atol=0.05)  # started at the answer: stays there
    png = (tmp_path / "r.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert main(["register", str(tmp_path / "p.fcsv"), "--init", str(tmp_path / "bad.txt")]) == 2
    assert "16 numbers" in capsys.readouterr().err
    assert main(["register", str(tmp_path / "p.fcsv"), "--init", str(tmp_path / "init.txt"),
                 "--plot", str(tmp_path / "r.xyz")]) == 2
