"""``kneenav demo --navigation``: the OR's chain (simulated PlusServer -> tracker link ->
server <- simulated Slicer) end to end, writing the Slicer folder."""

from __future__ import annotations

import json
import re

import SimpleITK as sitk

from kneenav.cli import main


def test_navigation_demo_runs_through_the_tracker_link_and_writes_the_slicer_folder(
        tmp_path, capsys):
    out = tmp_path / "slicer"
    assert main(["demo", "--navigation", "--export", str(out), "--seed", "1"]) == 0
    text = capsys.readouterr().out
    assert "tracker link to the simulated PlusServer" in text
    assert "PLUS streamed" in text and "ok register: ACCEPT" in text
    assert "tracker 127.0.0.1:" in text and " connected;" in text  # Slicer's status names it
    names = {p.name for p in out.iterdir()}
    assert {"PatientToAtlas.tfm", "PatientToAtlas.h5", "AtlasModel.ply", "Landmarks.mrk.json",
            "ResectionPlane.mrk.json"} <= names, names
    sitk.ReadTransform(str(out / "PatientToAtlas.tfm"))
    plane = json.loads((out / "ResectionPlane.mrk.json").read_text())["markups"][0]
    assert plane["type"] == "Plane" and plane["coordinateSystem"] == "LPS"


def test_navigation_demo_export_none_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--navigation", "--export", "none", "--seed", "2"]) == 0
    assert list(tmp_path.iterdir()) == []
    assert "3D Slicer folder" not in capsys.readouterr().out


def test_navigation_demo_uses_points_and_noise_and_checks_export_first(tmp_path, capsys):
    """Review findings: --points/--noise were ignored with --navigation, and an --export that
    is a file failed only after the whole simulated surgery."""
    (tmp_path / "afile").write_text("x")
    assert main(["demo", "--navigation", "--export", str(tmp_path / "afile")]) == 2
    captured = capsys.readouterr()
    assert "is a file" in captured.err and "PLUS streamed" not in captured.out
    # 2 mm of stylus noise is rejected by the verdict: the demo fails (exit 1), no files
    rc = main(["demo", "--navigation", "--points", "300", "--noise", "2", "--export",
               str(tmp_path / "out")])
    text = capsys.readouterr().out
    assert rc == 1, text
    streamed = sum(int(w) for w in re.findall(r"PLUS streamed (\d+)", text))
    assert abs(streamed - 300) <= 4, streamed  # 300 split over 8 regions, rounded
    assert "registration rejected" in text and not (tmp_path / "out").exists()


def test_plain_demo_exit_status_follows_the_verdict(capsys):
    assert main(["demo", "--points", "10"]) == 1  # too few points: rejected, not "success"
    assert "REJECTED" in capsys.readouterr().out
