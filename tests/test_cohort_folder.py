"""A synthetic cohort on disk: written atomically, a crash-cut folder rebuilt, foreign
folders and other base femurs refused. Needs only the shipped meshes."""

from __future__ import annotations

import json
import os

import pytest
from test_cohort_bases import quick_bases

from kneenav.cohort import cohort_info, synthetic_manifest
from kneenav.errors import KneenavError


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return quick_bases(tmp_path_factory.mktemp("b") / "femurs")


def test_cohort_json_holds_the_manifest_hash_and_bases(quick, tmp_path):
    m = synthetic_manifest(tmp_path / "c", 2, 3, directory=quick)
    info = cohort_info(m.parent)
    assert info["n"] == 2 and info["seed"] == 3 and len(info["manifest_sha256"]) == 64
    assert [b["name"] for b in info["bases"]] == ["atlasbone", "other"]
    assert not list(tmp_path.glob(".c.tmp-*"))  # the temporary folder was renamed


@pytest.mark.parametrize("crash", ["no cohort.json", "manifest changed", "no manifest",
                                   "cohort.json torn"])
def test_a_cohort_cut_short_is_rebuilt(quick, tmp_path, crash):
    out = tmp_path / "c"
    m = synthetic_manifest(out, 1, 3, directory=quick)
    text = m.read_text()
    if crash == "no cohort.json":  # killed between manifest.csv and cohort.json (old order)
        (out / "cohort.json").unlink()
    elif crash == "manifest changed":
        m.write_text(text.splitlines()[0] + "\n")
    elif crash == "no manifest":
        m.unlink()
    else:
        (out / "cohort.json").write_text('{"n": 1, "se')
    assert cohort_info(out) is None
    with pytest.warns(RuntimeWarning, match="rebuilding a synthetic cohort"):
        assert synthetic_manifest(out, 1, 3, directory=quick) == m
    assert m.read_text() == text and cohort_info(out)["n"] == 1


def test_stale_temporary_folders_are_removed(quick, tmp_path):
    stale = tmp_path / ".c.tmp-12345"
    stale.mkdir()
    (stale / "P01.ply").write_text("half")
    synthetic_manifest(tmp_path / "c", 1, 0, directory=quick)
    assert not stale.exists()


def test_foreign_folder_and_other_bases_are_refused(quick, tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "my_notes.docx").write_text("mine")
    with pytest.raises(KneenavError, match="files kneenav did not write"):
        synthetic_manifest(out, 2, 3, directory=quick)
    assert (out / "my_notes.docx").exists()
    m = synthetic_manifest(tmp_path / "d", 2, 3, directory=quick)
    other = tmp_path / "femurs2"
    other.mkdir()
    for p in quick.iterdir():
        if p.name.startswith("other"):
            os.link(p, other / p.name)
    with pytest.raises(KneenavError, match="other base femurs"):
        synthetic_manifest(m.parent, 2, 3, directory=other)
    # without any base folder at hand the finished cohort stands on its own
    assert synthetic_manifest(m.parent, 2, 3, directory=tmp_path / "gone") == m
    info = json.loads((m.parent / "cohort.json").read_text())
    assert info["format"] == 2
