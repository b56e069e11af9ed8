"""The one exception type kneenav raises for bad input."""

from __future__ import annotations


class KneenavError(ValueError):
    """Raised for any user-correctable problem: bad points, meshes, transforms, files.

    The message always says what was wrong and what to do about it. It subclasses
    ``ValueError`` so generic handlers still catch it.
    """
