"""What wrote a study record: the kneenav version, the registration defaults and the code.

The version string changes only at a release, and the registration defaults do not cover
the fracture pipeline's own rules; a study folder resumed after the code changed would mix
the answers of two programs. :func:`code_fingerprint` hashes the package's code itself
(every module, docstrings and comments left out, so an edit of the text alone keeps it),
and :func:`provenance` stamps it into every record beside the version and defaults. A
study script adds its own code and data files to its configuration's fingerprint.
"""

from __future__ import annotations

import ast
import hashlib
import json
import sys
from functools import lru_cache
from pathlib import Path

__all__ = ["code_fingerprint", "code_text", "provenance", "registration_defaults",
           "tree_fingerprint"]

_DOCUMENTED = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def registration_defaults() -> dict:
    """The defaults that shape every registration's numbers when a study leaves them unset:
    ICP tolerance and iteration limit, the method's acceptance policy and its basin search,
    as JSON-able values."""
    from ..method import DEFAULT_POLICY
    from ..method.basin import DEFAULT_BASIN_SEARCH
    from ..method.pipeline import COARSE_POINTS
    from ..registration.icp import DEFAULT_MAX_ITERATIONS, DEFAULT_TOLERANCE

    return {"tolerance": DEFAULT_TOLERANCE, "max_iterations": DEFAULT_MAX_ITERATIONS,
            "policy": repr(DEFAULT_POLICY), "basin_search": repr(DEFAULT_BASIN_SEARCH),
            **({"coarse_points": COARSE_POINTS} if COARSE_POINTS else {})}


def code_text(source: str) -> str:
    """A module's code without its docstrings and comments (``ast.unparse`` of the tree)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, _DOCUMENTED) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.unparse(tree)


def tree_fingerprint(root: Path | str) -> str:
    """A 16-hex-digit hash of the code of every ``.py`` file under ``root``, by path, as
    this Python's ``ast.unparse`` writes it (its minor version is hashed too: another
    Python may write the same code otherwise): the same for any edit of docstrings,
    comments or layout, different for any change to the statements. Data files, the
    installed dependencies and code outside ``root`` are not in it."""
    root = Path(root)
    h = hashlib.sha256(f"python {sys.version_info[0]}.{sys.version_info[1]}\0".encode())
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        h.update(code_text(path.read_text(encoding="utf-8")).encode() + b"\0")
    return h.hexdigest()[:16]


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """:func:`tree_fingerprint` of the kneenav package, once per process (a study's main
    process stamps it; edit the package during a run and its records are stamped with
    the code it started with)."""
    return tree_fingerprint(Path(__file__).resolve().parents[1])


def provenance() -> dict:
    """What wrote a record, besides its configuration: kneenav version, registration
    defaults and the code's fingerprint."""
    from .. import __version__

    return {"kneenav_version": __version__,
            "registration_defaults": json.dumps(registration_defaults(), sort_keys=True),
            "kneenav_code": code_fingerprint()}
