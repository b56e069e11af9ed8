"""Femur atlases: a Surface with its landmarks, the embedded default and user-supplied ones."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from .anatomy.landmarks import FemurLandmarks
from .errors import KneenavError
from .surface import Surface

__all__ = [
    "Atlas",
    "load_default_atlas",
    "load_atlas",
    "data_path",
    "DEFAULT_ATLAS_MESH",
    "DEMO_PATIENT_MESH",
]

DEFAULT_ATLAS_MESH = "LHDL_CT_femur_r.ply"
DEMO_PATIENT_MESH = "MC22_femur_r.ply"


def data_path(name: str) -> Path:
    """Path of a file shipped in ``kneenav/data`` (see its README for licences)."""
    p = Path(str(resources.files("kneenav") / "data" / name))
    if not p.exists():
        raise KneenavError(f"kneenav data file {name} is missing from the installation")
    return p


def landmarks_path_for(mesh_path) -> Path:
    """Conventional landmark file beside a mesh: ``<stem>.landmarks.json``."""
    p = Path(mesh_path)
    return p.with_name(p.stem + ".landmarks.json")


@dataclass(frozen=True, eq=False)
class Atlas:
    """A femur atlas: its surface and (when known) its landmarks, in the atlas's coordinates."""

    surface: Surface
    landmarks: FemurLandmarks | None = None
    name: str = "atlas"

    def require_landmarks(self) -> FemurLandmarks:
        if self.landmarks is None:
            raise KneenavError(
                f"atlas {self.name!r} has no landmarks; supply a landmark file or detect them "
                "with kneenav.anatomy.detect_landmarks"
            )
        return self.landmarks


def _exists(p: Path) -> bool:
    try:
        return p.is_file()
    except OSError:  # e.g. the added suffix makes the name longer than the OS allows
        return False


def _read_landmarks(path) -> FemurLandmarks:
    from .anatomy import files

    return files.read_landmarks(path)


def load_atlas(mesh, landmarks=None, *, side: str | None = None, detect: bool = True) -> Atlas:
    """Any femur mesh as the atlas.

    ``landmarks`` may be a FemurLandmarks, a landmark file, or None: then a
    ``<stem>.landmarks.json`` beside the mesh is used if present, else the landmarks are
    detected automatically (``detect=True``).
    """
    surface = mesh if isinstance(mesh, Surface) else Surface.load(mesh)
    lm = None
    if isinstance(landmarks, FemurLandmarks):
        lm = landmarks
    elif landmarks is not None:
        lm = _read_landmarks(landmarks)
    elif not isinstance(mesh, Surface) and _exists(landmarks_path_for(mesh)):
        lm = _read_landmarks(landmarks_path_for(mesh))
    elif detect:
        from .anatomy.detection import detect_landmarks

        lm = detect_landmarks(surface, side=side)
    if lm is not None and side is not None and lm.side != side:
        raise KneenavError(f"atlas landmarks are for a {lm.side} femur but side={side!r} was given")
    return Atlas(surface=surface, landmarks=lm, name=surface.name)


def load_default_atlas() -> Atlas:
    """The embedded default atlas: the LHDL CT right femur (CC BY-NC-SA 2.0 BE), with landmarks."""
    mesh = data_path(DEFAULT_ATLAS_MESH)
    lm_file = landmarks_path_for(mesh)
    surface = Surface.load(mesh, name="LHDL_CT_femur_r (default atlas)")
    if not lm_file.exists():
        raise KneenavError(f"the default atlas's landmark file {lm_file.name} is missing from "
                           "the installation; reinstall kneenav")
    return Atlas(surface=surface, landmarks=_read_landmarks(lm_file), name="LHDL_CT_femur_r")
