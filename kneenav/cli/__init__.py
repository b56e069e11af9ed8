"""The ``kneenav`` command line.

Each sub-command lives in its own module ``kneenav.cli.<name>`` exposing
``add_parser(subparsers)``, which registers the sub-command and sets ``func(args) -> int``.
User mistakes (``KneenavError``) print one ``error:`` line and exit with status 2, no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import KneenavError

#: sub-command modules, in help order
COMMANDS = ("demo", "register", "landmarks", "study", "serve", "calibrate", "export",
            "fracture", "ct")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="kneenav",
        description="Atlas-based surgical navigation of the femur (units: mm, deg).",
    )
    parser.add_argument("--version", action="version", version=f"kneenav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.: stop quietly
        sys.stderr.close()
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
