"""Output paths checked before the work, so a long run never fails at its last step."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import KneenavError


def check_output_file(path, what: str = "output", suffixes: tuple[str, ...] | None = None
                      ) -> Path:
    """A file the command will write: its folder must exist and be writable, it must not be
    a folder, and its suffix (if ``suffixes``) one of those."""
    p = Path(path)
    try:
        if p.is_dir():
            raise KneenavError(f"{what} {p} is a folder; give a file name inside it")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise KneenavError(f"{what} folder {parent} does not exist; create it first")
    except OSError as exc:  # e.g. a name longer than the OS allows
        raise KneenavError(f"{what} path {str(p)[:80]}... is unusable: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise KneenavError(f"cannot write the {what} into {parent}: permission denied")
    if suffixes is not None and not any(p.name.lower().endswith(s) for s in suffixes):
        raise KneenavError(f"{what} {p} must end with one of {', '.join(suffixes)}")
    return p
