"""Is the fracture the side the user said? The epiphysis in view against its mirror image.

``--side`` decides whether the pieces are mirrored onto the atlas. A proximal piece of shaft
looks almost the same mirrored (the femur's anterior bow lies in the sagittal plane, which
the mirror keeps), and another person's atlas fits a whole proximal femur at 2-3.5 mm RMS
either way, so the wrong side can pass every fit check and turn the DOFs into good-looking
wrong numbers (measured: the study's LHDL and MC22_r cases of five seeds, each declared the
other side: 7 of 255 accepted, 3 pieces of shaft and 4 with the femoral head in view, up to
68.8 mm off in x, 109.6 mm in y, 38.0 deg in varus/valgus; many others rejected only
because the wrong fit happened to turn beyond 90 deg or past an RMS limit). The femoral
head and neck and the condyles are not mirror-symmetric: the fragment that shows one is
fitted, by the same automatic multi-start, as given and mirrored, and when the mirror image
fits clearly better the side is wrong.
A case whose two fragments both end in shaft has nothing to tell the side by.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..anatomy.mirror import reflection
from ..errors import KneenavError
from ..transforms import apply

__all__ = ["OTHER_SIDE_RATIO", "SideCheck", "other_side_rms"]

#: the mirrored fragment must fit at less than this fraction of the RMS of the fragment as
#: given for the side to be called wrong. Chosen on study seeds 0-1 with a first version of
#: the check; measured with this one (``studies/fracture_side_check.py``, seeds 0-4, LHDL
#: and MC22_r atlases, every case run with its side and with the other): the ratio
#: (mirrored / given) of the femoral head 1.01 or more with the right side (92 runs), 0.04-
#: 0.93 with the wrong one; of the condyles (a distal fragment often cut by the field of
#: view, fitted rigidly) 0.82 or more (1.02 or more where the run was accepted; 127 runs)
#: and 0.14-1.24. No right side flagged; the 7 wrong sides that every other check passed
#: flagged (head 0.42-0.46, condyles 0.18-0.71)
OTHER_SIDE_RATIO = {"femoral head": 0.95, "condyles": 0.8}

@dataclass(frozen=True)
class SideCheck:
    """The side given, the fragment end that tells it (``"femoral head"`` or
    ``"condyles"``), and the automatic multi-start's RMS (mm) of that fragment as given and
    mirrored."""

    side: str
    end: str
    given_rms_mm: float
    mirrored_rms_mm: float

    @property
    def other_side(self) -> bool:
        """True when the mirrored fragment fits clearly better: the side given is wrong."""
        return bool(self.mirrored_rms_mm < OTHER_SIDE_RATIO[self.end] * self.given_rms_mm)

    def reason(self) -> str:
        other = {"left": "right", "right": "left"}.get(self.side, "other")
        return (f"the {self.end} in view fit the atlas mirrored ({self.mirrored_rms_mm:.2f} "
                f"mm RMS) better than as given ({self.given_rms_mm:.2f} mm): this looks like "
                f"a {other} femur, not a {self.side} one; check --side")

    def to_dict(self) -> dict:
        return {"side": self.side, "end": self.end, "given_rms_mm": self.given_rms_mm,
                "mirrored_rms_mm": self.mirrored_rms_mm, "other_side": self.other_side}


def other_side_rms(search: Callable, points: np.ndarray, away_from) -> float:
    """The RMS (mm) of ``search(points, away_from)``, the automatic multi-start that fitted
    the fragment as given (``align.starts`` and ``align.multistart``: it returns their
    fits, lowest RMS first), run on the fragment mirrored (x -> -x); NaN when no start
    registers it."""
    M = reflection((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    try:
        return float(search(apply(M, points), apply(M, np.asarray(away_from, float)[None])[0])
                     [0][0].rms)
    except KneenavError:
        return float("nan")
