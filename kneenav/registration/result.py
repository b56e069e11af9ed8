"""The outcome of a registration, as a small immutable record."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import polar

from ..errors import KneenavError
from ..transforms import apply, as_points, as_transform, invert, is_rigid, linear_singular_values

__all__ = ["RegistrationResult"]

#: model names a stored result may carry
KNOWN_MODELS = ("rigid", "affine", "scaled", "ndt", "point-to-plane")


def _distance(x, name: str, allow_nan: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise KneenavError(f"registration result field {name} must be a number, got {x!r}")
    v = float(x)
    if np.isnan(v) and allow_nan:
        return v
    if not (np.isfinite(v) and v >= 0):
        raise KneenavError(f"registration result field {name} must be >= 0 and finite, got {x!r}")
    return v


def _count(x, name: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise KneenavError(f"registration result field {name} must be a whole number >= 0, "
                           f"got {x!r}")
    return x


def _flag(x, name: str) -> bool:
    if not isinstance(x, bool):
        raise KneenavError(f"registration result field {name} must be true or false, got {x!r}")
    return x


def _list(x, name: str) -> list:
    if not isinstance(x, list) or not x:
        raise KneenavError(f"registration result field {name} must be a non-empty list")
    return x


def _model(x) -> str:
    if x not in KNOWN_MODELS:
        raise KneenavError(f"registration result model must be one of {KNOWN_MODELS}, got {x!r}")
    return x


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """A registration of digitized points to a surface.

    ``transform`` maps the input points into surface (atlas) coordinates. ``rms`` is the
    root-mean-square closest-point distance (mm) of the correspondences used at that
    transform (weighted when the ICP was given point weights; the p95 and maximum are not);
    ``rms_history[k]`` is the same at iteration k (``rms_history[0]`` is the
    start). ``converged`` is False when the iteration cap stopped the run first.
    """

    transform: np.ndarray
    rms: float
    iterations: int
    converged: bool
    rms_history: tuple[float, ...]
    model: str
    n_points: int
    n_correspondences: int
    #: 95th percentile and maximum closest-point distance over *all* points (mm)
    p95_distance_mm: float = float("nan")
    max_distance_mm: float = float("nan")
    time_s: float = 0.0
    #: the start pose this stage began from (identity when none was given)
    init: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    #: for ``register``: the rigid stage that seeded the affine stage
    rigid_stage: RegistrationResult | None = field(default=None, repr=False)

    # ------------------------------------------------------------ derived
    @property
    def update(self) -> np.ndarray:
        """What this stage itself did: ``transform @ inverse(init)``.

        For a rigid stage this is always a proper rigid motion, even when ``init`` (e.g. the
        landmark-based initial alignment, which scales AP and ML) is not.
        """
        return self.transform @ invert(self.init)

    @property
    def update_scales(self) -> np.ndarray:
        """Singular values of the stage's own linear step (1, 1, 1 for a rigid stage)."""
        return linear_singular_values(self.update)

    @property
    def scales(self) -> np.ndarray:
        """Singular values of the linear part (largest first): 1, 1, 1 for a rigid fit."""
        return linear_singular_values(self.transform)

    @property
    def stretch(self) -> np.ndarray:
        """Symmetric stretch S of the polar decomposition A = R S of the linear part.

        Its eigenvalues are ``scales``; its off-diagonal terms are the shear in the
        input-point axes.
        """
        _, S = polar(self.transform[:3, :3], side="right")
        return S

    @property
    def max_shear(self) -> float:
        """Largest off-diagonal term of ``stretch`` (0 for a rigid fit)."""
        S = self.stretch
        return float(np.abs(S - np.diag(np.diag(S))).max())

    @property
    def is_rigid(self) -> bool:
        """True when the whole transform is a proper rotation plus translation."""
        return is_rigid(self.transform)

    @property
    def total_time_s(self) -> float:
        """Wall time of this stage plus the rigid stage that seeded it (s)."""
        return self.time_s + (self.rigid_stage.time_s if self.rigid_stage is not None else 0.0)

    @property
    def total_iterations(self) -> int:
        """Iterations of this stage plus those of the rigid stage that seeded it."""
        prev = self.rigid_stage.iterations if self.rigid_stage is not None else 0
        return self.iterations + prev

    @property
    def inlier_fraction(self) -> float:
        return self.n_correspondences / self.n_points if self.n_points else 0.0

    def apply(self, points) -> np.ndarray:
        """Carry input-frame points (mm; N x 3, or one point of 3) into surface coordinates."""
        P = as_points(points, name="points to map")
        out = apply(self.transform, P)
        return out[0] if np.ndim(points) == 1 else out

    def inverse(self) -> np.ndarray:
        """The 4 x 4 taking surface (atlas) coordinates back to the input frame."""
        return invert(self.transform)

    # ------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        d = {
            "transform": self.transform.tolist(),
            "rms_mm": self.rms,
            "iterations": self.iterations,
            "converged": self.converged,
            "rms_history_mm": list(self.rms_history),
            "model": self.model,
            "n_points": self.n_points,
            "n_correspondences": self.n_correspondences,
            "p95_distance_mm": self.p95_distance_mm,
            "max_distance_mm": self.max_distance_mm,
            "time_s": self.time_s,
            "scales": self.scales.tolist(),
            "init": self.init.tolist(),
        }
        if self.rigid_stage is not None:
            d["rigid_stage"] = self.rigid_stage.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RegistrationResult:
        """A result from :meth:`to_dict`'s layout, every field checked (a damaged or edited
        file is refused, never read as a plausible registration)."""
        if not isinstance(d, dict):
            raise KneenavError(f"not a kneenav registration result: a JSON {type(d).__name__}")
        try:
            return cls(
                transform=as_transform(d["transform"]),
                rms=_distance(d["rms_mm"], "rms_mm"),
                iterations=_count(d["iterations"], "iterations"),
                converged=_flag(d["converged"], "converged"),
                rms_history=tuple(_distance(x, "rms_history_mm") for x in
                                  _list(d["rms_history_mm"], "rms_history_mm")),
                model=_model(d["model"]),
                n_points=_count(d["n_points"], "n_points"),
                n_correspondences=_count(d["n_correspondences"], "n_correspondences"),
                p95_distance_mm=_distance(d.get("p95_distance_mm", "nan"), "p95_distance_mm",
                                          allow_nan=True),
                max_distance_mm=_distance(d.get("max_distance_mm", "nan"), "max_distance_mm",
                                          allow_nan=True),
                time_s=_distance(d.get("time_s", 0.0), "time_s"),
                init=as_transform(d["init"]) if "init" in d else np.eye(4),
                rigid_stage=cls.from_dict(d["rigid_stage"]) if d.get("rigid_stage") else None,
            )
        except KeyError as exc:
            raise KneenavError(f"not a kneenav registration result: no field {exc}") from None
        except (TypeError, ValueError, OverflowError) as exc:
            if isinstance(exc, KneenavError):
                raise
            raise KneenavError(f"not a kneenav registration result: {exc!r}") from None

    def to_json(self, path=None) -> str:
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_json(cls, text_or_path) -> RegistrationResult:
        s = str(text_or_path)
        if not s.lstrip().startswith("{"):
            from ..io import read_json

            return cls.from_dict(read_json(s))
        try:
            d = json.loads(s)
        except (json.JSONDecodeError, RecursionError, ValueError) as exc:
            raise KneenavError(f"registration JSON is invalid: {str(exc)[:200]}") from None
        return cls.from_dict(d)
