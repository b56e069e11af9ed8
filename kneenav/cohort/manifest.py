"""Cohort manifests: a CSV with columns ``id, mesh[, landmarks][, side][, base, base_key]``.

Paths may be absolute or relative to the manifest's folder. ``landmarks`` (a landmark file
in any format :func:`kneenav.anatomy.files.read_landmarks` reads) is optional: without it
the landmarks are detected automatically. ``side`` (left/right) is optional too. Synthetic
cohorts also name the real femur each patient was deformed from (``base``) and its content
key (``base_key``, :func:`kneenav.cohort.bases.mesh_identity`), so studies can leave out
the patients made from an atlas's own bone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ..errors import KneenavError

__all__ = ["ManifestEntry", "read_manifest"]


@dataclass(frozen=True)
class ManifestEntry:
    id: str
    mesh: Path
    landmarks: Path | None = None
    side: str | None = None
    base: str | None = None
    base_key: str | None = None


def _opt(v) -> str | None:
    if v is None or (isinstance(v, float) and pd.isna(v)):
        return None
    s = str(v).strip()
    return s or None


def read_manifest(path) -> list[ManifestEntry]:
    """Read and validate a manifest CSV (see module doc)."""
    p = Path(path)
    if not p.exists():
        raise KneenavError(f"manifest {p} does not exist")
    try:
        df = pd.read_csv(p, dtype=str, keep_default_na=True)
    except Exception as exc:  # pandas raises several types
        raise KneenavError(f"manifest {p} is not a readable CSV ({exc})") from None
    df.columns = [c.strip().lower() for c in df.columns]
    for col in ("id", "mesh"):
        if col not in df.columns:
            raise KneenavError(
                f"manifest {p} needs a column {col!r} (columns: id, mesh, optional "
                f"landmarks, optional side); it has {list(df.columns)}"
            )
    out, seen = [], set()
    for i, row in df.iterrows():
        pid = _opt(row["id"])
        mesh = _opt(row["mesh"])
        if pid is None or mesh is None:
            raise KneenavError(f"manifest {p} row {i + 2}: id and mesh must not be empty")
        if pid in seen:
            raise KneenavError(f"manifest {p}: patient id {pid!r} appears twice")
        seen.add(pid)
        mp = Path(mesh) if Path(mesh).is_absolute() else p.parent / mesh
        if not mp.exists():
            raise KneenavError(f"manifest {p} row {i + 2}: mesh {mp} does not exist")
        lm = _opt(row.get("landmarks"))
        lp = None
        if lm is not None:
            lp = Path(lm) if Path(lm).is_absolute() else p.parent / lm
            if not lp.exists():
                raise KneenavError(f"manifest {p} row {i + 2}: landmark file {lp} does not exist")
        side = _opt(row.get("side"))
        if side is not None:
            side = side.lower()
            if side not in ("left", "right"):
                raise KneenavError(
                    f"manifest {p} row {i + 2}: side must be left or right, got {side!r}")
        out.append(ManifestEntry(pid, mp, lp, side, _opt(row.get("base")),
                                 _opt(row.get("base_key"))))
    if not out:
        raise KneenavError(f"manifest {p} lists no patients")
    return out
