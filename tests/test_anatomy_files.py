"""Landmark files (JSON, CSV, 3D Slicer markups), regions, plot, CLI and the default atlas."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import kneenav
from kneenav.anatomy.files import read_landmarks, write_landmarks
from kneenav.anatomy.landmarks import POINT_FIELDS, FemurLandmarks
from kneenav.anatomy.mirror import mirror
from kneenav.anatomy.regions import (
    ALL_REGIONS,
    digitization_points,
    region_areas,
    region_face_mask,
)
from kneenav.errors import KneenavError


@pytest.fixture(scope="module")
def atlas():
    a = kneenav.load_default_atlas()
    assert isinstance(a.landmarks, FemurLandmarks) and a.landmarks.side == "right"
    return a


def _same(a: FemurLandmarks, b: FemurLandmarks, atol=1e-9):
    assert a.side == b.side
    for n in (*POINT_FIELDS, "anatomic_axis_direction"):
        assert np.allclose(getattr(a, n), getattr(b, n), atol=atol), n
    assert np.isclose(a.ml_width_mm, b.ml_width_mm) and np.isclose(a.ap_depth_mm, b.ap_depth_mm)


@pytest.mark.parametrize("ext", ["json", "csv", "mrk.json"])
def test_round_trip(atlas, tmp_path, ext):
    lm = atlas.landmarks
    p = write_landmarks(lm, tmp_path / f"lm.{ext}")
    back = read_landmarks(p)
    _same(lm, back)
    if ext != "mrk.json":
        assert np.isclose(back.info["head_radius_mm"], lm.info["head_radius_mm"])


def test_slicer_lps_default_and_ras(atlas, tmp_path):
    lm = atlas.landmarks
    p = write_landmarks(lm, tmp_path / "lps.mrk.json")
    doc = json.loads(p.read_text())
    mk = doc["markups"][0]
    assert mk["type"] == "Fiducial" and mk["coordinateSystem"] == "LPS"
    cp = {c["label"]: c["position"] for c in mk["controlPoints"]}
    assert np.allclose(cp["hip_center"], lm.hip_center)
    p2 = write_landmarks(lm, tmp_path / "ras.mrk.json", coordinate_system="RAS")
    mk2 = json.loads(p2.read_text())["markups"][0]
    cp2 = {c["label"]: c["position"] for c in mk2["controlPoints"]}
    assert mk2["coordinateSystem"] == "RAS"
    assert np.allclose(cp2["hip_center"], lm.hip_center * [-1, -1, 1])
    _same(lm, read_landmarks(p2))
    # a hand-made Slicer file: only the point landmarks, RAS, no description
    for c in mk2["controlPoints"]:
        c["description"] = ""
    mk2["description"] = ""
    mk2["controlPoints"] = [c for c in mk2["controlPoints"] if c["label"] in POINT_FIELDS]
    p3 = tmp_path / "hand.mrk.json"
    p3.write_text(json.dumps({"markups": [mk2]}))
    hand = read_landmarks(p3)
    assert hand.side == "right"  # recomputed from the geometry
    assert np.allclose(hand.knee_center, lm.knee_center)
    assert abs(hand.ml_width_mm - lm.ml_width_mm) < 5
    # and the mirrored (left) set recomputes 'left'
    _, left, _ = mirror(atlas.surface, lm)
    p4 = write_landmarks(left, tmp_path / "left.mrk.json")
    d4 = json.loads(p4.read_text())
    d4["markups"][0]["description"] = ""
    for c in d4["markups"][0]["controlPoints"]:
        c["description"] = ""
    p4.write_text(json.dumps(d4))
    assert read_landmarks(p4).side == "left"


def test_bad_files(tmp_path, atlas):
    with pytest.raises(KneenavError, match="not found"):
        read_landmarks(tmp_path / "missing.json")
    with pytest.raises(KneenavError, match="unknown landmark file type"):
        read_landmarks(tmp_path / "x.txt")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(KneenavError, match="not valid JSON"):
        read_landmarks(bad)
    part = tmp_path / "part.json"
    d = atlas.landmarks.to_dict()
    del d["hip_center"]
    part.write_text(json.dumps(d))
    with pytest.raises(KneenavError, match="hip_center"):
        read_landmarks(part)
    csvf = tmp_path / "bad.csv"
    csvf.write_text("name,x,y,z\nhip_center,1,2,oops\n")
    with pytest.raises(KneenavError, match="hip_center"):
        read_landmarks(csvf)
    mk = tmp_path / "bad.mrk.json"
    mk.write_text(json.dumps({"markups": [{"coordinateSystem": "RAS", "controlPoints": []}]}))
    with pytest.raises(KneenavError, match="lacks control points"):
        read_landmarks(mk)
    mk.write_text(json.dumps({"markups": [{"coordinateSystem": "IJK", "controlPoints": []}]}))
    with pytest.raises(KneenavError, match="coordinateSystem"):
        read_landmarks(mk)
    mk.write_text(json.dumps([1, 2]))
    with pytest.raises(KneenavError, match="markups"):
        read_landmarks(mk)
    with pytest.raises(KneenavError):
        write_landmarks("nope", tmp_path / "x.json")


# ----------------------------------------------------------------- regions
def test_regions_exposed_and_on_the_right_side(atlas):
    s, lm = atlas.surface, atlas.landmarks
    areas = region_areas(s, lm)
    assert all(a > 200 for a in areas.values()), areas
    rng = np.random.default_rng(0)
    P, lab = digitization_points(s, lm, n=600, rng=rng, return_labels=True)
    assert P.shape == (600, 3)
    counts = {r: int((lab == r).sum()) for r in ALL_REGIONS}
    total = sum(areas.values())
    for r in ALL_REGIONS:  # proportional to area
        assert abs(counts[r] - 600 * areas[r] / total) <= 1
    assert s.closest(P).distances.max() < 1e-6
    Q = lm.to_frame(P)
    u = Q[:, 0] * lm.side_sign
    assert (u[lab == "lateral"] > 20).all() and (u[lab == "medial"] < -20).all()
    assert (Q[lab == "anterior", 1] > 0).all() and (Q[lab == "patellar_groove", 1] > 0).all()
    for r in ("posterior_medial_condyle", "posterior_lateral_condyle"):
        assert (Q[lab == r, 1] < -10).all()
    # outward normals face the surgeon: lateral faces point lateral etc.
    m = region_face_mask(s, lm, "lateral")
    assert (s.face_normals[m] @ lm.lateral_direction).mean() > 0.7


def test_regions_mean_the_same_on_a_left_femur(atlas):
    s, lm = atlas.surface, atlas.landmarks
    ms, mlm, T = mirror(s, lm)
    for r in ALL_REGIONS:
        a, b = region_face_mask(s, lm, r), region_face_mask(ms, mlm, r)
        assert abs(a.sum() - b.sum()) <= 0.02 * a.sum() + 2, r


def test_digitization_options(atlas):
    s, lm = atlas.surface, atlas.landmarks
    V = digitization_points(s, lm, regions=["anterior"], all_vertices=True)
    assert len(V) > 50 and np.isin(V, s.vertices).all()
    rng = np.random.default_rng(1)
    P0 = digitization_points(s, lm, regions=["medial"], n=300, rng=np.random.default_rng(1))
    P1 = digitization_points(s, lm, regions=["medial"], n=300, noise_mm=0.5, rng=rng)
    assert 0.3 < np.std(P1 - P0) < 0.7
    with pytest.raises(KneenavError, match="rng"):
        digitization_points(s, lm)
    with pytest.raises(KneenavError, match="unknown digitization region"):
        digitization_points(s, lm, regions=["tibia"], rng=rng)


# ----------------------------------------------------------------- plot, CLI
def test_plot_and_cli(atlas, tmp_path, capsys):
    from kneenav.anatomy.plot import plot_landmarks
    from kneenav.cli import main

    png = plot_landmarks(atlas.surface, atlas.landmarks, tmp_path / "lm.png")
    assert png.stat().st_size > 10_000
    mesh = kneenav.atlas.data_path("LHDL_CT_femur_r.ply")
    out = tmp_path / "o.mrk.json"
    assert main(["landmarks", str(mesh), "--side", "right", "--out", str(out),
                 "--plot", str(tmp_path / "p.png")]) == 0
    text = capsys.readouterr().out
    for key in ("femoral head radius", "mechanical-anatomic angle", "epicondylar width",
                "AP axis vs epicondylar axis", "distal ML width", "distal AP depth"):
        assert key in text
    assert "neck-shaft angle                 126.1 deg" in text
    assert "femoral version (anteversion +)  22.4 deg" in text
    assert read_landmarks(out).side == "right" and (tmp_path / "p.png").exists()
    assert main(["landmarks", str(mesh), "--side", "left"]) == 2
    assert "error:" in capsys.readouterr().err


def test_default_atlas_landmarks_match_detection(atlas):
    from kneenav.anatomy import detect_landmarks

    _same(detect_landmarks(atlas.surface), atlas.landmarks, atol=1e-6)
    assert Path(kneenav.atlas.data_path("LHDL_CT_femur_r.landmarks.json")).is_file()


# ----------------------------------------------------------------- issue 8.5: side vs geometry
@pytest.fixture(scope="module")
def left_landmarks(atlas):
    _s, lm, _T = mirror(atlas.surface, atlas.landmarks)
    assert lm.side == "left"
    return lm


def test_geometric_side(atlas, left_landmarks):
    assert atlas.landmarks.geometric_side() == "right"
    assert left_landmarks.geometric_side() == "left"
    lm = atlas.landmarks
    # epicondyles along the AP axis: the geometry cannot tell
    ambiguous = {**{n: getattr(lm, n) for n in POINT_FIELDS},
                 "lateral_epicondyle": lm.medial_epicondyle + 70.0 * lm.ap_axis}
    from kneenav.anatomy.landmarks import side_from_points

    assert side_from_points(ambiguous["hip_center"], ambiguous["knee_center"],
                            ambiguous["medial_epicondyle"], ambiguous["lateral_epicondyle"],
                            ambiguous["trochlear_groove"], ambiguous["intercondylar_notch"]) is None


def test_wrong_side_refused_on_construction(left_landmarks):
    from dataclasses import replace

    with pytest.raises(KneenavError, match="side='right'.*left femur"):
        replace(left_landmarks, side="right")


@pytest.mark.parametrize("ext", ["json", "csv", "mrk.json"])
def test_wrong_side_file_refused(left_landmarks, tmp_path, ext):
    """A landmark file saying "right" on a left femur (issue 8.5): refused, not unmirrored."""
    f = write_landmarks(left_landmarks, tmp_path / f"left.{ext}")
    assert read_landmarks(f).side == "left"
    text = f.read_text()
    if ext == "json":
        bad = text.replace('"side": "left"', '"side": "right"')
    elif ext == "csv":
        bad = text.replace("side,left,,", "side,right,,")
    else:
        bad = text.replace("side=left", "side=right")
    assert bad != text
    f.write_text(bad)
    with pytest.raises(KneenavError, match=f"{f.name}.*left femur"):
        read_landmarks(f)


# ----------------------------------------------------------------- issue 9: bad content
def test_duplicate_rows_and_labels_refused(atlas, tmp_path):
    lm = atlas.landmarks
    f = write_landmarks(lm, tmp_path / "lm.csv")
    lines = f.read_text().splitlines(keepends=True)
    f.write_text("".join(lines + [lines[1].replace(lines[1].split(",")[1], "0.0")]))
    with pytest.raises(KneenavError, match="hip_center.*twice"):
        read_landmarks(f)
    m = write_landmarks(lm, tmp_path / "lm.mrk.json")
    doc = json.loads(m.read_text())
    cps = doc["markups"][0]["controlPoints"]
    cps.append({**cps[1], "position": [0.0, 0.0, 0.0]})
    m.write_text(json.dumps(doc))
    with pytest.raises(KneenavError, match="knee_center"):
        read_landmarks(m)
    j = write_landmarks(lm, tmp_path / "lm.json")
    text = j.read_text()
    j.write_text(text.replace('"side":', '"hip_center": [0, 0, 0],\n  "side":', 1))
    with pytest.raises(KneenavError, match="hip_center.*twice"):
        read_landmarks(j)


def test_truncated_csv_refused(atlas, tmp_path):
    f = write_landmarks(atlas.landmarks, tmp_path / "lm.csv")
    text = f.read_text()
    cut = text[: text.index("ap_depth_mm,") + len("ap_depth_mm,6")]
    f.write_text(cut)
    with pytest.raises(KneenavError, match="truncated"):
        read_landmarks(f)
    f.write_text(text.replace("hip_center,", "hip_centre,"))
    with pytest.raises(KneenavError, match="unknown landmark 'hip_centre'"):
        read_landmarks(f)
    f.write_text(text.replace("\nside,right,,\n", "\n"))
    with pytest.raises(KneenavError, match="side"):
        read_landmarks(f)


@pytest.mark.parametrize("field,value", [
    ("ml_width_mm", None), ("ap_depth_mm", "67.5"), ("ml_width_mm", True),
    ("ml_width_mm", [80.0]), ("info", [1, 2]), ("side", None), ("hip_center", "abc"),
    ("knee_center", {"x": 1}),
])
def test_wrong_types_refused(atlas, field, value):
    from dataclasses import replace

    with pytest.raises(KneenavError, match=field.split("_")[0]):
        replace(atlas.landmarks, **{field: value})


def test_long_file_names_refused(tmp_path):
    long = tmp_path / ("x" * 300 + ".json")
    for fn in (read_landmarks, kneenav.load_atlas):
        with pytest.raises(KneenavError, match="cannot be opened"):
            fn(long)


def test_cli_checks_outputs_before_detecting(tmp_path, capsys):
    from kneenav.cli import main

    mesh = kneenav.atlas.data_path("LHDL_CT_femur_r.ply")
    for extra, what in ((["--plot", str(tmp_path / "x.xyz")], "picture format"),
                        (["--out", str(tmp_path / "nope" / "l.json")], "does not exist"),
                        (["--out", str(tmp_path)], "unknown landmark file type"),
                        (["--out", str(tmp_path / "l.txt")], "unknown landmark file type"),
                        (["--out", str(tmp_path / ("l" * 300 + ".json"))], "cannot be written")):
        assert main(["landmarks", str(mesh), *extra]) == 2
        cap = capsys.readouterr()
        assert cap.out == "", "detection ran before the output path was checked"
        err = cap.err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and what in err[0], err
    (tmp_path / "dir.json").mkdir()
    assert main(["landmarks", str(mesh), "--out", str(tmp_path / "dir.json")]) == 2
    assert "folder" in capsys.readouterr().err
    long = tmp_path / ("m" * 300 + ".stl")
    assert main(["landmarks", str(long)]) == 2
    assert "cannot be opened" in capsys.readouterr().err


def test_csv_with_stray_carriage_returns(atlas, tmp_path):
    """Found by the long fuzz profile: a '\\r' inside the file raised the csv module's Error."""
    f = write_landmarks(atlas.landmarks, tmp_path / "lm.csv")
    text = f.read_text()
    f.write_bytes(b"\r" + text.encode())
    _same(read_landmarks(f), atlas.landmarks)
    f.write_bytes(text.replace("\n", "\r\n").encode())  # Windows line ends
    _same(read_landmarks(f), atlas.landmarks)
    f.write_bytes(text.replace("hip_center,1", 'hip_center,"1\r').encode())
    with pytest.raises(KneenavError):
        read_landmarks(f)
