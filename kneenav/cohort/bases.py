"""The real femurs a synthetic cohort derives from, and which patients share an atlas's bone.

The base femur folder is, in order: an explicit ``directory`` (``--femurs DIR``), the
environment variable ``KNEENAV_FEMURS``, or ``shared/data/femurs`` beside the repository
checkout (:data:`CHECKOUT_FEMURS`). Every mesh in it (PLY, STL, OBJ, OFF) is a base; its
landmarks come from ``<stem>.landmarks.json`` beside it (which also gives the side), else
they are detected (side included).

A synthetic patient deformed from the atlas's own bone is registered to a deformation of
itself: its errors (knee AP error ~0.01 mm against ~3 mm for the others) say nothing about
other bones, so studies exclude such patients when evaluating against that atlas. Bones are
identified by content (:func:`mesh_identity`), not by name.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..errors import KneenavError
from ..surface import Surface

__all__ = ["CHECKOUT_FEMURS", "FEMURS_ENV", "MESH_SUFFIXES", "femurs_dir", "base_femurs",
           "mesh_files", "mesh_identity", "atlas_bone_patients", "exclusion_note"]

#: the shared real femurs beside a repository checkout (``../shared/data/femurs``)
CHECKOUT_FEMURS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "femurs"
#: environment variable naming the base femur folder when no directory is passed
FEMURS_ENV = "KNEENAV_FEMURS"
MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off")


def femurs_dir(directory=None) -> Path:
    """The base femur folder: ``directory``, else ``$KNEENAV_FEMURS``, else the checkout's."""
    if directory is not None:
        d, how = Path(directory), "given (--femurs / directory=)"
    elif os.environ.get(FEMURS_ENV):
        d, how = Path(os.environ[FEMURS_ENV]), f"from ${FEMURS_ENV}"
    else:
        d, how = CHECKOUT_FEMURS, "the checkout default"
    if not d.is_dir():
        raise KneenavError(
            f"the base femur folder {d} ({how}) does not exist; name the folder of real femur "
            f"meshes with --femurs DIR (directory=), or set {FEMURS_ENV}=DIR, or place them in "
            f"{CHECKOUT_FEMURS} beside the kneenav checkout"
        )
    return d


def mesh_files(directory) -> list[Path]:
    """Every mesh file in ``directory``, sorted by name."""
    d = Path(directory)
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def mesh_identity(surface: Surface) -> str:
    """A content key of a bone surface: SHA-1 of its distinct vertices (rounded to 1 um).

    Independent of vertex order, duplicated vertices and the name, so one bone read by any
    reader has one identity.
    """
    R = np.round(np.asarray(surface.vertices, float), 3) + 0.0  # -0.0 as 0.0
    R = R[np.lexsort(R.T[::-1])]  # rows sorted as np.unique(axis=0) sorts them, 2x faster
    distinct = np.ones(len(R), dtype=bool)
    distinct[1:] = (R[1:] != R[:-1]).any(axis=1)
    return hashlib.sha1(np.ascontiguousarray(R[distinct]).tobytes()).hexdigest()


def base_femurs(directory=None) -> list[tuple[str, Surface, object]]:
    """``(name, Surface, FemurLandmarks)`` of every mesh in the base femur folder.

    See the module doc for the folder and the landmarks; a mesh whose landmarks cannot be
    detected raises KneenavError naming it.
    """
    from ..anatomy.files import read_landmarks

    d = femurs_dir(directory)
    files = mesh_files(d)
    if not files:
        raise KneenavError(
            f"no base femurs found in {d} (no {'/'.join(MESH_SUFFIXES)} files); pass --femurs "
            "(directory=) naming a folder of real whole-femur meshes in mm"
        )
    out = []
    for p in files:
        s = Surface.load(p, name=p.stem)
        lmp = p.with_name(p.stem + ".landmarks.json")
        if lmp.exists():
            lm = read_landmarks(lmp)
        else:
            from ..anatomy import detect_landmarks

            try:
                lm = detect_landmarks(s)
            except KneenavError as exc:
                raise KneenavError(
                    f"base femur {p}: {exc} (every mesh in {d} is used as a base femur; "
                    f"remove it or put a {lmp.name} beside it)") from None
        out.append((p.stem, s, lm))
    return out


def atlas_bone_patients(entries, atlas, surfaces=None, identities=None) -> list[str]:
    """Ids of the manifest patients that are ``atlas``'s own bone (see module doc).

    A patient counts when its manifest ``base_key`` (the :func:`mesh_identity` of the base
    femur it was deformed from, mirrored or not) equals the atlas surface's identity, or
    when its own surface (``surfaces``: ``{id: Surface}``, or ``identities``: ``{id:
    mesh_identity}`` already computed; both optional) is the atlas's.
    """
    ident = mesh_identity(atlas.surface)
    surfaces, identities = surfaces or {}, identities or {}

    def own(e) -> bool:
        if e.id in identities:
            return identities[e.id] == ident
        return e.id in surfaces and mesh_identity(surfaces[e.id]) == ident

    return [e.id for e in entries if getattr(e, "base_key", None) == ident or own(e)]


def exclusion_note(atlas_id: str, ids) -> str:
    """One line saying which patients were excluded against ``atlas_id`` and why."""
    ids = list(ids)
    if not ids:
        return f"atlas {atlas_id}: no patient is a deformation of the atlas's own bone"
    return (f"atlas {atlas_id}: excluded {len(ids)} patient(s) ({', '.join(ids)}): "
            "deformations of the atlas's own bone, whose errors against it say nothing "
            "about other bones")
