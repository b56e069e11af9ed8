"""The outcome of a registration, as a small immutable record."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import polar

from ..errors import KneenavError
from ..transforms import apply, as_transform, invert, is_rigid, linear_singular_values

__all__ = ["RegistrationResult"]


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """A registration of digitized points to a surface.

    ``transform`` maps the input points into surface (atlas) coordinates. ``rms`` is the
    root-mean-square closest-point distance (mm) of the correspondences used at that
    transform; ``rms_history[k]`` is the same at iteration k (``rms_history[0]`` is the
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
        """Carry input-frame points (mm) into surface coordinates."""
        return apply(self.transform, points)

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
        try:
            return cls(
                transform=as_transform(d["transform"]),
                rms=float(d["rms_mm"]),
                iterations=int(d["iterations"]),
                converged=bool(d["converged"]),
                rms_history=tuple(float(x) for x in d["rms_history_mm"]),
                model=str(d["model"]),
                n_points=int(d["n_points"]),
                n_correspondences=int(d["n_correspondences"]),
                p95_distance_mm=float(d.get("p95_distance_mm", "nan")),
                max_distance_mm=float(d.get("max_distance_mm", "nan")),
                time_s=float(d.get("time_s", 0.0)),
                init=as_transform(d["init"]) if "init" in d else np.eye(4),
                rigid_stage=cls.from_dict(d["rigid_stage"]) if d.get("rigid_stage") else None,
            )
        except (KeyError, TypeError, ValueError) as exc:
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
            p = Path(s)
            if not p.is_file():
                raise KneenavError(f"registration file not found: {p}")
            s = p.read_text()
        try:
            d = json.loads(s)
        except json.JSONDecodeError as exc:
            raise KneenavError(f"registration JSON is invalid: {exc}") from None
        return cls.from_dict(d)
