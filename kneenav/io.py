"""Reading and writing the files kneenav users bring: meshes, point lists, JSON.

Every reader opens its file through :func:`input_file` (missing, a folder, a name too long
for the OS, unreadable -> one KneenavError) and every JSON reader parses through
:func:`read_json`. Writers can check their target first with :func:`output_file`.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import threading
from pathlib import Path

import numpy as np
import trimesh

from .errors import KneenavError
from .transforms import as_points

__all__ = [
    "input_file",
    "output_file",
    "read_text",
    "read_mesh",
    "merge_duplicate_vertices",
    "read_points",
    "write_points",
    "read_json",
    "parse_json",
    "json_ready",
    "json_text",
    "write_json_atomic",
    "write_text_atomic",
    "fsync_dir",
]


# --------------------------------------------------------------------------- paths
def _as_path(path, what: str) -> Path:
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not isinstance(path, (str, os.PathLike)):
        raise KneenavError(f"{what} must be a file name, got {type(path).__name__}")
    p = Path(path)
    if "\x00" in str(p):
        raise KneenavError(f"{what} name contains a NUL character: {str(p)[:80]!r}")
    return p


def _describe(p: Path) -> str:
    s = str(p)
    return s if len(s) <= 120 else f"{s[:60]}...{s[-40:]} ({len(s)} characters)"


def input_file(path, what: str = "file") -> Path:
    """The path of an existing, readable file; KneenavError naming ``what`` otherwise.

    Catches what ``Path.is_file`` itself raises (a name longer than the OS allows,
    ENAMETOOLONG; a path through a non-folder), folders and unreadable files.
    """
    p = _as_path(path, what)
    try:
        is_file, is_dir = p.is_file(), p.is_dir()
    except OSError as exc:
        raise KneenavError(
            f"{what} {_describe(p)} cannot be opened: {exc.strerror or exc}; give a shorter, "
            "valid file name"
        ) from None
    if is_dir:
        raise KneenavError(f"{what} {_describe(p)} is a folder; give a file")
    if not is_file:
        raise KneenavError(f"{what} not found: {_describe(p)}")
    if not os.access(p, os.R_OK):
        raise KneenavError(f"{what} {_describe(p)} is not readable (check its permissions)")
    return p


def output_file(path, what: str = "output file") -> Path:
    """The path of a file that can be written (its folder exists and is writable, it is not
    itself a folder, its name is valid); KneenavError naming ``what`` otherwise.

    Call it before the work whose result goes there, so a bad ``--out`` fails at once.
    """
    p = _as_path(path, what)
    try:
        is_dir, exists = p.is_dir(), p.exists()
        parent = p.parent if str(p.parent) else Path(".")
        parent_ok = parent.is_dir()
        if exists:
            os.stat(p)
    except OSError as exc:
        raise KneenavError(
            f"{what} {_describe(p)} cannot be written: {exc.strerror or exc}; give a shorter, "
            "valid file name"
        ) from None
    if is_dir:
        raise KneenavError(f"{what} {_describe(p)} is an existing folder; give a file name")
    if not parent_ok:
        raise KneenavError(f"{what} {_describe(p)}: the folder {_describe(parent)} does not exist")
    if len(p.name.encode()) > 255:
        raise KneenavError(f"{what} name {_describe(p)} is longer than the OS allows")
    if (exists and not os.access(p, os.W_OK)) or not os.access(parent, os.W_OK | os.X_OK):
        raise KneenavError(f"{what} {_describe(p)} is not writable (check permissions)")
    return p


def read_text(path, what: str = "file") -> str:
    """Text of an input file (UTF-8, undecodable bytes replaced)."""
    p = input_file(path, what)
    try:
        return p.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise KneenavError(f"could not read {what} {_describe(p)}: {exc.strerror or exc}") from None


# --------------------------------------------------------------------------- meshes
def _has_duplicate_rows(V: np.ndarray) -> bool:
    """Whether two rows of ``V`` are equal (by value, as ``np.unique``: -0.0 == 0.0)."""
    import pandas as pd

    return bool(pd.DataFrame(V).duplicated().any())


def merge_duplicate_vertices(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge vertices at bit-identical positions (STL stores 3 per triangle).

    Vertices keep the order of their first appearance, so an indexed mesh (PLY, OBJ, OFF)
    without duplicates comes back unchanged, vertex for vertex.
    """
    V = np.asarray(mesh.vertices, dtype=float)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if len(V) == 0:
        return mesh
    if np.isfinite(V).all() and not _has_duplicate_rows(V):
        return mesh  # an indexed mesh: a hash look (2 ms) instead of a sort (9 ms)
    _u, first, inverse = np.unique(V, axis=0, return_index=True, return_inverse=True)
    if len(first) == len(V):
        return mesh
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_index = rank[inverse.reshape(-1)]
    return trimesh.Trimesh(V[first[order]], new_index[F], process=False)


_NUMBER = re.compile(r"^[+-]?(\d|\.\d)")


def _truncated(p: Path, why: str) -> KneenavError:
    return KneenavError(
        f"{_describe(p)} looks truncated or incomplete ({why}); copy or export the mesh again"
    )


def _check_complete(p: Path, data: bytes) -> None:
    """Refuse text meshes cut short (fewer rows than the header promises, a last line cut
    mid-number) and binary STL whose size contradicts its triangle count."""
    ext = p.suffix.lower()
    is_text = ext in (".obj", ".off") or (ext == ".ply" and b"format ascii" in data[:400])
    if ext == ".stl":
        if len(data) >= 84:
            n = int(np.frombuffer(data[80:84], dtype="<u4")[0])
            if 84 + 50 * n == len(data):
                return  # a complete binary STL
        if data.lstrip()[:5].lower() != b"solid":
            raise _truncated(p, f"a binary STL of {len(data)} bytes whose header does not match "
                                "its size")
        if b"endsolid" not in data[-300:].lower():
            raise _truncated(p, "an ASCII STL without its closing 'endsolid'")
        return
    if not is_text or not data.strip():
        return
    if not data.endswith((b"\n", b"\r")):
        raise _truncated(p, "its last line is not terminated; if the file is complete, end it "
                            "with a newline")
    lines = [ln.strip() for ln in data.decode("utf-8", errors="replace").splitlines()]
    if ext == ".ply":
        try:
            end = lines.index("end_header")
        except ValueError:
            raise _truncated(p, "no end_header line") from None
        counts = [int(ln.split()[2]) for ln in lines[:end]
                  if ln.startswith("element") and len(ln.split()) == 3 and ln.split()[2].isdigit()]
        rows = sum(1 for ln in lines[end + 1:] if ln)
        if rows < sum(counts):
            raise _truncated(p, f"its header promises {sum(counts)} element rows, it holds {rows}")
    elif ext == ".off":
        body = [ln.split("#")[0].strip() for ln in lines]
        body = [ln for ln in body if ln]
        if not body:
            return
        head = body[0].split()
        if head and head[0].upper().endswith("OFF"):
            head, body = head[1:], body[1:]
        if not head and body:
            head, body = body[0].split(), body[1:]
        if len(head) < 2 or not all(t.isdigit() for t in head[:2]):
            return  # let trimesh report the malformed header
        n_v, n_f = int(head[0]), int(head[1])
        if len(body) < n_v + n_f:
            raise _truncated(p, f"its header promises {n_v} vertices and {n_f} faces, it holds "
                                f"{len(body)} rows")
        last = body[n_v + n_f - 1].split() if n_f else []
        if last and last[0].isdigit() and len(last) < 1 + int(last[0]):
            raise _truncated(p, f"its last face lists {len(last) - 1} of {last[0]} vertices")
    else:  # obj
        last = next((ln.split() for ln in reversed(lines) if ln and not ln.startswith("#")), [])
        if last and last[0] == "v" and len(last) < 4:
            raise _truncated(p, "its last vertex has fewer than 3 coordinates")
        if last and last[0] == "f" and len(last) < 4:
            raise _truncated(p, "its last face has fewer than 3 vertices")


def read_mesh(path) -> trimesh.Trimesh:
    """Read one triangle mesh (STL, PLY, OBJ, OFF, ...), merging only duplicated vertices.

    Indexed formats keep their vertex order; STL's per-triangle vertex copies are merged so
    a closed surface loads closed. Files cut short are refused, not loaded in part.
    """
    p = input_file(path, "mesh file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise KneenavError(f"could not read mesh {_describe(p)}: {exc.strerror or exc}") from None
    _check_complete(p, data)
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise KneenavError(f"could not read mesh {_describe(p)}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise KneenavError(
            f"{_describe(p)} holds no triangles; give a triangle mesh (STL/PLY/OBJ/OFF)"
        )
    F = np.asarray(mesh.faces)
    if F.min() < 0 or F.max() >= len(mesh.vertices):
        raise KneenavError(
            f"{_describe(p)}: triangles reference vertices that do not exist (indices "
            f"{int(F.min())}..{int(F.max())} for {len(mesh.vertices)} vertices); the file is "
            "damaged"
        )
    return merge_duplicate_vertices(mesh)


# --------------------------------------------------------------------------- points
_SLICER_FLIP = {"LPS": np.ones(3), "RAS": np.array([-1.0, -1.0, 1.0])}


def _is_number_like(tok: str) -> bool:
    return bool(_NUMBER.match(tok.strip())) or tok.strip().lower() in ("nan", "inf", "-inf")


def _split(line: str, delim: str | None) -> list[str]:
    return [t.strip() for t in (line.split(delim) if delim else line.split())]


def _xyz_columns(header: list[str]) -> tuple[int, int, int] | None:
    names = [re.sub(r"[\s_]*(\(mm\)|\[mm\]|_?mm)$", "", h.strip().lower()) for h in header]
    try:
        return names.index("x"), names.index("y"), names.index("z")
    except ValueError:
        return None


def _read_fcsv(p: Path, text: str) -> np.ndarray:
    """3D Slicer fiducial CSV (``# CoordinateSystem = LPS|RAS|0|1``, columns id,x,y,z,...)."""
    cs = "RAS"
    for ln in text.splitlines():
        m = re.match(r"#\s*CoordinateSystem\s*=\s*(\S+)", ln)
        if m:
            cs = {"0": "RAS", "1": "LPS"}.get(m.group(1).upper(), m.group(1).upper())
    if cs not in _SLICER_FLIP:
        raise KneenavError(f"{_describe(p)}: CoordinateSystem {cs!r}; expected LPS or RAS")
    cols = (1, 2, 3)
    for ln in text.splitlines():
        m = re.match(r"#\s*columns\s*=\s*(.*)", ln)
        if m:
            cols = _xyz_columns(m.group(1).split(",")) or cols
    rows = []
    for lineno, ln in enumerate(text.splitlines(), 1):
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        parts = ln.split(",")
        try:
            rows.append([float(parts[c]) for c in cols])
        except (ValueError, IndexError):
            msg = f"{_describe(p)}:{lineno}: no x,y,z numbers in {ln[:80]!r}"
            raise KneenavError(msg) from None
    if not rows:
        raise KneenavError(f"{_describe(p)} contains no points")
    return np.array(rows) * _SLICER_FLIP[cs]


def _read_markups(p: Path) -> np.ndarray:
    """3D Slicer Markups JSON: every defined control point of every markup, in LPS."""
    doc = read_json(p)
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list):
        raise KneenavError(f"{_describe(p)} is not a 3D Slicer markups file (no 'markups' list)")
    rows = []
    for mk in doc["markups"]:
        if not isinstance(mk, dict):
            raise KneenavError(f"{_describe(p)}: a markup is not a JSON object")
        cs = str(mk.get("coordinateSystem", "LPS")).upper()
        if cs not in _SLICER_FLIP:
            raise KneenavError(f"{_describe(p)}: coordinateSystem {cs!r}; expected LPS or RAS")
        units = mk.get("coordinateUnits", "mm")
        if units != "mm":
            raise KneenavError(f"{_describe(p)}: coordinateUnits {units!r}; points must be in mm")
        cps = mk.get("controlPoints", [])
        if not isinstance(cps, list):
            raise KneenavError(f"{_describe(p)}: 'controlPoints' is not a list")
        for i, cp in enumerate(cps):
            if not isinstance(cp, dict) or "position" not in cp:
                raise KneenavError(f"{_describe(p)}: control point {i} has no position")
            if cp.get("positionStatus", "defined") != "defined":
                continue
            pos = cp["position"]
            if (not isinstance(pos, list) or len(pos) != 3
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               for v in pos)):
                raise KneenavError(f"{_describe(p)}: control point {i} position is not 3 numbers")
            rows.append(np.array(pos, dtype=float) * _SLICER_FLIP[cs])
    if not rows:
        raise KneenavError(f"{_describe(p)} contains no points (no defined control points)")
    return np.array(rows)


def read_points(path) -> np.ndarray:
    """Read N x 3 points (mm): CSV / whitespace text, 3D Slicer ``.mrk.json`` or ``.fcsv``.

    Text files hold one ``x y z`` row per point (commas, semicolons or whitespace); a first
    line without any number is a header, and a header naming ``x``, ``y``, ``z`` columns
    (e.g. ``id,x,y,z``) selects those columns. Slicer files are returned in LPS.
    """
    p = input_file(path, "points file")
    name = p.name.lower()
    if name.endswith((".ply", ".stl", ".obj", ".off", ".glb", ".gltf", ".vtk", ".vtp")):
        raise KneenavError(f"{p.name} is a mesh file, but a points file was expected here (the "
                           "digitized points: CSV/text x,y,z rows, a Slicer .mrk.json or "
                           ".fcsv); give the mesh as --atlas or to `kneenav landmarks`")
    if name.endswith(".mrk.json") or name.endswith(".json"):
        P = _read_markups(p)
        return as_points(P, name=f"points in {p.name}")
    text = read_text(p, "points file")
    if name.endswith(".fcsv"):
        return as_points(_read_fcsv(p, text), name=f"points in {p.name}")
    rows: list = []
    cols: tuple[int, int, int] | None = None
    delim: str | None = None
    seen_header = False
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if delim is None and not rows and not seen_header:
            delim = "," if "," in s else ";" if ";" in s else None
        parts = _split(s, delim)
        if not rows and not seen_header and not any(_is_number_like(t) for t in parts):
            seen_header = True
            cols = _xyz_columns(parts)
            if cols is None and len(parts) != 3:
                raise KneenavError(
                    f"{_describe(p)}:{lineno}: header {s[:80]!r} has {len(parts)} columns but "
                    "none named x, y, z; give x,y,z columns (mm)"
                )
            continue
        if cols is None and len(parts) != 3:
            raise KneenavError(
                f"{_describe(p)}:{lineno}: expected 3 values (x y z, mm), got {len(parts)}"
            )
        try:
            vals = [float(parts[c]) for c in (cols or (0, 1, 2))]
        except (ValueError, IndexError):
            raise KneenavError(f"{_describe(p)}:{lineno}: not a number in {s[:80]!r}") from None
        rows.append(vals)
    if not rows:
        raise KneenavError(f"{_describe(p)} contains no points")
    return as_points(np.array(rows), name=f"points in {p.name}")


def write_points(path, points) -> None:
    """Write N x 3 points (mm) as CSV with an x,y,z header."""
    path = output_file(path, "points file")
    np.savetxt(path, as_points(points), delimiter=",", header="x,y,z", comments="", fmt="%.6f")


# --------------------------------------------------------------------------- JSON
def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise KneenavError(f"the key {k[:60]!r} appears twice in one JSON object")
        out[k] = v
    return out


def parse_json(text: str, source: str = "JSON") -> object:
    """Parse JSON text; malformed, too deeply nested, duplicate keys or oversized integers
    -> KneenavError naming ``source``."""
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except KneenavError as exc:
        raise KneenavError(f"{source}: {exc}") from None
    except RecursionError:
        raise KneenavError(f"{source} is nested too deeply to be a kneenav file") from None
    except (ValueError, UnicodeDecodeError, TypeError) as exc:
        # JSONDecodeError, and integers beyond Python's 4,300-digit conversion limit
        raise KneenavError(f"{source} is not valid JSON: {str(exc)[:200]}") from None


def read_json(path) -> object:
    """Read a JSON file through :func:`parse_json` (every kneenav JSON reader uses this)."""
    p = input_file(path, "JSON file")
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise KneenavError(f"{_describe(p)} is not valid JSON (not UTF-8 text: {exc})") from None
    except OSError as exc:
        raise KneenavError(f"could not read {_describe(p)}: {exc.strerror or exc}") from None
    return parse_json(text, _describe(p))


def fsync_dir(path) -> None:
    """Make a rename or a new file in folder ``path`` durable (best effort where the OS
    cannot fsync a folder)."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_UMASK_LOCK = threading.Lock()


def _file_mode() -> int:
    """The mode ``open()`` would give a new file under the process's umask."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


def write_text_atomic(path, text: str) -> None:
    """Write text so that a crash leaves either the old file or the new one, never half of
    one: a fsync'd temporary file beside it, renamed over it, and the folder fsync'd. The
    file gets the permissions a plain ``open()`` would give it (``mkstemp``'s are 0600)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(p.parent)


def json_ready(obj, infinity=None):
    """``obj`` as plain JSON values: NumPy arrays and scalars as lists and numbers, tuples
    as lists, NaN as None and +/-infinity as ``infinity`` (None, or e.g. the text "inf").
    Strict JSON has no NaN or Infinity; ``json.dumps`` would write them anyway."""
    if isinstance(obj, dict):
        return {k: json_ready(v, infinity) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v, infinity) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist(), infinity)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        if math.isnan(obj) or infinity is None:
            return None
        return infinity if obj > 0 else f"-{infinity}"
    return obj


def json_text(obj, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (see :func:`json_ready`)."""
    return json.dumps(json_ready(obj), indent=indent, allow_nan=False)


def write_json_atomic(path, obj) -> None:
    """Write strict JSON (:func:`json_text`) atomically (see :func:`write_text_atomic`)."""
    write_text_atomic(path, json_text(obj))
