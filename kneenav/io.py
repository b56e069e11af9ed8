"""Reading and writing the files kneenav users bring: meshes, point lists, JSON."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from .errors import KneenavError
from .transforms import as_points

__all__ = ["read_mesh", "read_points", "write_points", "read_json", "write_json_atomic"]


def read_mesh(path) -> trimesh.Trimesh:
    """Read one triangle mesh (STL, PLY, OBJ, OFF, ...) without altering its vertices."""
    p = Path(path)
    if not p.is_file():
        raise KneenavError(f"mesh file not found: {p}")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise KneenavError(f"could not read mesh {p}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise KneenavError(f"{p} holds no triangles; give a triangle mesh (STL/PLY/OBJ/OFF)")
    return mesh


def read_points(path) -> np.ndarray:
    """Read N x 3 points (mm) from CSV (optional header) or whitespace-separated text."""
    p = Path(path)
    if not p.is_file():
        raise KneenavError(f"points file not found: {p}")
    text = p.read_text(errors="replace")
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [x for x in s.replace(",", " ").replace(";", " ").split() if x]
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            if not rows:  # a header line
                continue
            raise KneenavError(f"{p}:{lineno}: not a number in {s!r}") from None
        if len(vals) != 3:
            raise KneenavError(f"{p}:{lineno}: expected 3 values (x y z, mm), got {len(vals)}")
        rows.append(vals)
    if not rows:
        raise KneenavError(f"{p} contains no points")
    return as_points(np.array(rows), name=f"points in {p.name}")


def write_points(path, points) -> None:
    """Write N x 3 points (mm) as CSV with an x,y,z header."""
    np.savetxt(path, as_points(points), delimiter=",", header="x,y,z", comments="", fmt="%.6f")


def read_json(path) -> object:
    p = Path(path)
    if not p.is_file():
        raise KneenavError(f"file not found: {p}")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise KneenavError(f"{p} is not valid JSON: {exc}") from None


def write_json_atomic(path, obj) -> None:
    """Write JSON so that a crash leaves either the old file or the new one, never half of one."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
