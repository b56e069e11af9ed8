"""Base femur folders (explicit, $KNEENAV_FEMURS, checkout), every mesh used, and the
exclusion of patients made from an atlas's own bone. Needs only the shipped meshes."""

from __future__ import annotations

import functools
import hashlib
import shutil

import numpy as np
import pytest

import kneenav.cohort.bases as bases
from kneenav.anatomy.files import write_landmarks
from kneenav.atlas import data_path, load_default_atlas
from kneenav.cohort import (
    atlas_bone_patients,
    base_femurs,
    cohort_study,
    femurs_dir,
    mesh_identity,
    read_manifest,
    synthetic_cohort,
    write_cohort,
)
from kneenav.errors import KneenavError
from kneenav.surface import Surface


@functools.lru_cache(maxsize=1)
def _other_landmarks():
    from kneenav.anatomy import detect_landmarks

    return detect_landmarks(Surface.load(data_path("MC22_femur_r.ply")))


def quick_bases(folder):
    """The default atlas's bone (``atlasbone``) and MC22 right (``other``), with landmark
    files beside them, so no detection runs when they are used (MC22's are detected once
    per test session)."""
    folder.mkdir(parents=True)
    shutil.copy(data_path("LHDL_CT_femur_r.ply"), folder / "atlasbone.ply")
    shutil.copy(data_path("LHDL_CT_femur_r.landmarks.json"),
                folder / "atlasbone.landmarks.json")
    shutil.copy(data_path("MC22_femur_r.ply"), folder / "other.ply")
    write_landmarks(_other_landmarks(), folder / "other.landmarks.json")
    return folder


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return quick_bases(tmp_path_factory.mktemp("b") / "femurs")


def test_folder_is_explicit_then_environment_then_checkout(tmp_path, monkeypatch):
    checkout, env, given = tmp_path / "checkout", tmp_path / "env", tmp_path / "given"
    monkeypatch.setattr(bases, "CHECKOUT_FEMURS", checkout)
    monkeypatch.delenv(bases.FEMURS_ENV, raising=False)
    with pytest.raises(KneenavError) as exc:
        femurs_dir()
    for said in ("--femurs DIR", "KNEENAV_FEMURS=DIR", str(checkout), "checkout default"):
        assert said in str(exc.value)
    checkout.mkdir()
    assert femurs_dir() == checkout
    monkeypatch.setenv(bases.FEMURS_ENV, str(env))
    with pytest.raises(KneenavError, match=r"env \(from \$KNEENAV_FEMURS\) does not exist"):
        femurs_dir()
    env.mkdir()
    assert femurs_dir() == env
    with pytest.raises(KneenavError, match=r"given \(given \(--femurs"):
        femurs_dir(given)
    given.mkdir()
    assert femurs_dir(given) == given


def test_every_mesh_in_the_folder_is_a_base(quick, tmp_path):
    from kneenav.anatomy.mirror import mirror

    d = tmp_path / "f"
    shutil.copytree(quick, d)
    (d / "README.md").write_text("not a mesh")
    # a left femur without a landmark file: its landmarks and side are detected
    s, lm = Surface.load(d / "other.ply"), read_lm(d / "other.landmarks.json")
    left, _, _ = mirror(s, lm)
    left.mesh.export(d / "zleft.ply")
    found = base_femurs(d)
    assert [n for n, _, _ in found] == ["atlasbone", "other", "zleft"]
    assert [lm.side for _, _, lm in found] == ["right", "right", "left"]
    with pytest.raises(KneenavError, match="no base femurs found"):
        base_femurs(tmp_path)


def read_lm(p):
    from kneenav.anatomy.files import read_landmarks

    return read_landmarks(p)


def test_mesh_identity_is_content(quick):
    s = Surface.load(quick / "atlasbone.ply", name="x")
    atlas = load_default_atlas()
    assert mesh_identity(s) == mesh_identity(atlas.surface)
    perm = np.random.default_rng(0).permutation(len(s.vertices))
    inv = np.argsort(perm)
    shuffled = Surface(s.vertices[perm], inv[s.faces], name="y")
    assert mesh_identity(shuffled) == mesh_identity(s)
    moved = Surface(s.vertices + [0.01, 0, 0], s.faces)
    assert mesh_identity(moved) != mesh_identity(s)

    # the same key as its definition (SHA-1 of np.unique's rows), which manifests store
    for surf in (s, shuffled, Surface(np.vstack([s.vertices, -0.0 * s.vertices[:50]]),
                                      s.faces)):
        V = np.unique(np.round(surf.vertices, 3), axis=0) + 0.0
        assert mesh_identity(surf) == hashlib.sha1(np.ascontiguousarray(V).tobytes()).hexdigest()


def test_patients_of_the_atlas_bone_are_excluded(quick, tmp_path):
    cohort = synthetic_cohort(4, 1, directory=quick)
    assert [f.base for f in cohort] == ["atlasbone", "other", "atlasbone", "other"]
    entries = read_manifest(write_cohort(cohort, tmp_path / "c"))
    assert [e.base for e in entries] == ["atlasbone", "other", "atlasbone", "other"]
    atlas = load_default_atlas()
    # P03 is mirrored (a left femur) but still made from the atlas's bone
    assert atlas_bone_patients(entries, atlas) == ["P01", "P03"]
    # a patient that *is* the atlas's mesh counts too, manifest base or not
    assert atlas_bone_patients(entries[1:2], atlas, {"P02": atlas.surface}) == ["P02"]
    kw = dict(n_points=150, seed=0, workers=1, progress=False)
    c = cohort_study(entries[:2], atlas, **kw)
    assert c.excluded == {atlas.name: ["P01"]} and list(c.results["patient"]) == ["P02"]
    assert "excluded 1 patient(s) (P01): deformations of the atlas's own bone" in (
        c.format_summary())
    # the reason: against its own bone the error is near zero, against another it is not
    both = cohort_study(entries[:2], atlas, exclude_atlas_bone=False, **kw)
    err = both.results.set_index("patient")["knee_ap_mm"].abs()
    assert both.excluded == {atlas.name: []}
    assert err["P01"] < 0.2 < err["P02"]
