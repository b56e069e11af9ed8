"""A synthetic cohort on disk: meshes, landmark files, ``manifest.csv`` and ``cohort.json``.

:func:`synthetic_manifest` writes a cohort atomically (a temporary sibling folder renamed
into place) and reuses it only for the same size, seed and base femurs; ``cohort.json``,
written last, holds the manifest's SHA-256 so a folder cut short by a crash is recognised.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

from ..errors import KneenavError
from .bases import femurs_dir, mesh_files
from .synthetic import PARAMETER_SD, synthetic_cohort

__all__ = ["COHORT_INFO", "write_cohort", "cohort_info", "synthetic_manifest"]

#: written beside manifest.csv, last, by :func:`write_cohort`: what made the cohort
COHORT_INFO = "cohort.json"
COHORT_FORMAT = 2


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_cohort(cohort, out_dir, *, seed=None, bases=None) -> Path:
    """Write meshes (PLY), landmark files and ``manifest.csv`` (+ ``parameters.csv``), then,
    last, ``cohort.json``: the cohort's size, ``seed``, base femurs (``bases``: what
    ``synthetic_manifest`` records of the folder) and the manifest's SHA-256, so a cohort
    cut short by a crash is recognised (:func:`cohort_info`)."""
    import pandas as pd

    from ..anatomy.files import write_landmarks

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, prows = [], []
    for f in cohort:
        mesh = out / f"{f.id}.ply"
        lmp = out / f"{f.id}.landmarks.json"
        f.surface.mesh.export(mesh)
        write_landmarks(f.landmarks, lmp)
        rows.append({"id": f.id, "mesh": mesh.name, "landmarks": lmp.name,
                     "side": f.landmarks.side, "base": f.base, "base_key": f.base_key})
        prows.append({"id": f.id, "base": f.base, "mirrored": f.mirrored, **f.params})
    pd.DataFrame(rows).to_csv(out / "manifest.csv", index=False)
    pd.DataFrame(prows).to_csv(out / "parameters.csv", index=False)
    (out / "README.json").write_text(json.dumps(
        {"what": "kneenav synthetic cohort", "parameter_sd": PARAMETER_SD}, indent=2))
    for p in out.iterdir():
        _fsync(p)
    info = {"format": COHORT_FORMAT, "n": len(rows), "seed": None if seed is None else int(seed),
            "bases": bases if bases is not None else sorted({f.base for f in cohort}),
            "manifest_sha256": _sha256(out / "manifest.csv")}
    tmp = out / (COHORT_INFO + ".tmp")
    tmp.write_text(json.dumps(info, indent=2))
    _fsync(tmp)
    os.replace(tmp, out / COHORT_INFO)
    return out / "manifest.csv"


def cohort_info(out_dir) -> dict | None:
    """The ``cohort.json`` of a complete cohort folder; None when absent or incomplete.

    Complete: ``cohort.json`` parses and its ``manifest_sha256`` matches ``manifest.csv``
    (cohorts written before format 2, without that hash, count as complete when both exist).
    """
    out = Path(out_dir)
    manifest, info_path = out / "manifest.csv", out / COHORT_INFO
    if not (manifest.is_file() and info_path.is_file()):
        return None
    try:
        info = json.loads(info_path.read_text())
    except (ValueError, RecursionError, OSError):
        return None
    if not isinstance(info, dict):
        return None
    want = info.get("manifest_sha256")
    if want is not None and want != _sha256(manifest):
        return None
    return info


def _base_files(directory) -> list[dict]:
    """What a cohort records of its base femur folder: name and SHA-256 of each mesh."""
    return [{"name": p.stem, "sha256": _sha256(p)} for p in mesh_files(femurs_dir(directory))]


#: files a synthetic cohort folder may hold (anything else: not ours, never deleted)
_OURS = ("manifest.csv", "parameters.csv", "README.json", COHORT_INFO, COHORT_INFO + ".tmp")


def _is_ours(folder: Path) -> bool:
    return all(p.is_file() and (p.name in _OURS or p.name.endswith((".ply", ".landmarks.json")))
               for p in folder.iterdir())


def synthetic_manifest(out_dir, n: int, seed: int, *, directory=None) -> Path:
    """``out_dir/manifest.csv`` of an ``n``-femur synthetic cohort drawn with ``seed``.

    Written when absent, atomically (built in a temporary sibling folder, then renamed), so
    a crash leaves either no cohort or a complete one. A complete cohort is reused only when
    its ``cohort.json`` says it has the same ``n`` and ``seed`` and, where the base femur
    folder is at hand, the same base meshes (else :class:`KneenavError`); one cut short by
    a crash of an older kneenav (manifest without a matching ``cohort.json``) is rebuilt.
    """
    out = Path(out_dir)
    manifest = out / "manifest.csv"
    info = cohort_info(out)
    if info is not None:
        want = {"n": int(n), "seed": int(seed)}
        have = {k: info.get(k) for k in want}
        if have != want:
            raise KneenavError(
                f"{out} holds a synthetic cohort of another configuration (n={have['n']}, "
                f"seed={have['seed']}; this run: n={n}, seed={seed}): use a new --out or the "
                "same settings"
            )
        recorded = info.get("bases")
        if recorded and isinstance(recorded[0], dict):
            try:
                now = _base_files(directory)
            except KneenavError:
                now = None  # the base folder is not here: the cohort stands on its own
            if now is not None and now != recorded:
                raise KneenavError(
                    f"{out} holds a synthetic cohort of other base femurs "
                    f"({[b['name'] for b in recorded]}; the base folder now holds "
                    f"{[b['name'] for b in now]} or changed meshes): use a new --out or the "
                    "same base femurs"
                )
        return manifest
    if out.exists() and not _is_ours(out):
        raise KneenavError(
            f"{out} exists but holds no complete synthetic cohort and files kneenav did not "
            "write; use a new --out (or remove that folder)"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)  # left by a run killed while writing
    files = _base_files(directory)
    cohort = synthetic_cohort(n, seed, directory=directory)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    write_cohort(cohort, tmp, seed=seed, bases=files)
    if out.exists():
        warnings.warn(f"{out}: rebuilding a synthetic cohort that a crash left incomplete",
                      RuntimeWarning, stacklevel=2)
        old = out.parent / f".{out.name}.tmp-old-{os.getpid()}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    return manifest
