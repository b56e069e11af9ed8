"""``kneenav demo --navigation``: the OR's chain (simulated PlusServer -> tracker link ->
server <- simulated Slicer) end to end, writing the Slicer folder."""

from __future__ import annotations

import json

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
