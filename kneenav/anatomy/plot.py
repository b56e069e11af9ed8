"""Landmark check plot: anterior, lateral and distal orthographic views in the anatomical frame."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import KneenavError  # noqa: E402
from ..surface import Surface  # noqa: E402
from .landmarks import POINT_FIELDS, FemurLandmarks  # noqa: E402

__all__ = ["plot_landmarks"]

_COLORS = {
    "hip_center": "tab:red",
    "knee_center": "tab:red",
    "medial_epicondyle": "tab:blue",
    "lateral_epicondyle": "tab:orange",
    "medial_posterior_condyle": "tab:cyan",
    "lateral_posterior_condyle": "gold",
    "trochlear_groove": "tab:green",
    "intercondylar_notch": "tab:purple",
    "anatomic_axis_point": "tab:brown",
}


def plot_path(path) -> Path:
    """Check a picture's target before any work: a writable file of a format matplotlib
    writes (.png, .pdf, .svg, ...); KneenavError otherwise."""
    from ..io import output_file

    p = output_file(path, "plot file")
    _check_format(p)
    return p


def _check_format(p: Path) -> None:
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    if p.suffix.lower().lstrip(".") not in formats:
        raise KneenavError(
            f"plot file {p.name}: unknown picture format {p.suffix or '(none)'}; use one of "
            + ", ".join(f".{k}" for k in sorted(formats))
        )


def plot_landmarks(surface: Surface, landmarks: FemurLandmarks, path, *, title: str = "") -> Path:
    """Write a PNG with three views of the femur and its landmarks and axes.

    Views, all in the anatomical frame with lateral drawn to the right on both sides:
    *anterior* (frontal plane, whole bone: mechanical axis red, anatomic axis brown),
    *lateral* (sagittal plane of the distal femur, anterior to the right) and *distal*
    (transverse plane looking up the mechanical axis, anterior up: epicondylar axis
    blue, posterior condylar line cyan, Whiteside AP axis green).
    """
    if not isinstance(surface, Surface):
        raise KneenavError("plot_landmarks needs a kneenav Surface")
    out = Path(path)
    _check_format(out)
    rng = np.random.default_rng(0)
    P = landmarks.to_frame(surface.sample(60000, rng))
    P[:, 0] *= landmarks.side_sign  # lateral to the right on both sides
    lm = {n: landmarks.to_frame(getattr(landmarks, n)[None])[0] * [landmarks.side_sign, 1, 1]
          for n in POINT_FIELDS}
    aa = landmarks.anatomic_axis_direction @ landmarks.frame()[:3, :3] * [landmarks.side_sign, 1, 1]
    zmax_d = max(lm["medial_epicondyle"][2], lm["lateral_epicondyle"][2]) + 45.0
    distal = P[:, 2] < zmax_d

    fig, axes = plt.subplots(1, 3, figsize=(15, 7), gridspec_kw={"width_ratios": [1, 1.3, 1.3]})
    views = [
        ("anterior view (frontal plane)", 0, 2, 1, np.ones(len(P), bool), "lateral (mm)"),
        ("lateral view (sagittal plane, distal)", 1, 2, 0, distal, "anterior (mm)"),
        ("distal view (transverse plane)", 0, 1, 2, distal, "lateral (mm)"),
    ]
    for ax, (name, i, j, k, mask, xl) in zip(axes, views, strict=True):
        Q = P[mask]
        if len(Q) > 30000:
            Q = Q[rng.choice(len(Q), 30000, replace=False)]
        # depth-shaded point cloud: nearer to the viewer is lighter
        depth = Q[:, k] if k != 2 else -Q[:, k]
        if name.startswith("lateral"):
            depth = Q[:, 0]
        order = np.argsort(depth)
        ax.scatter(Q[order, i], Q[order, j], c=depth[order], cmap="Greys_r", s=0.6,
                   alpha=0.6, linewidths=0, rasterized=True)
        for n, p in lm.items():
            if not mask.all() and p[2] > zmax_d:
                continue
            ax.plot(p[i], p[j], "o", color=_COLORS[n], ms=6, mec="k", label=n.replace("_", " "))

        def seg(a, b, color, label=None, ax=ax, i=i, j=j):
            ax.plot([a[i], b[i]], [a[j], b[j]], "-", color=color, lw=1.5, label=label)

        if mask.all():
            seg(lm["knee_center"], lm["hip_center"], "tab:red", "mechanical axis")
            a0 = lm["anatomic_axis_point"]
            seg(a0 - 200 * aa, a0 + 150 * aa, "tab:brown", "anatomic axis")
        else:
            seg(lm["medial_epicondyle"], lm["lateral_epicondyle"], "tab:blue", "epicondylar axis")
            seg(lm["medial_posterior_condyle"], lm["lateral_posterior_condyle"], "tab:cyan",
                "posterior condylar line")
            seg(lm["intercondylar_notch"], lm["trochlear_groove"], "tab:green", "AP axis")
            if name.startswith("lateral"):
                a0 = lm["anatomic_axis_point"]
                t = (zmax_d - a0[2]) / aa[2]
                seg(a0 + (-a0[2] / aa[2]) * aa, a0 + t * aa, "tab:brown")
                seg(lm["knee_center"], lm["knee_center"] + [0, 0, zmax_d], "tab:red")
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylabel("proximal (mm)" if j == 2 else "anterior (mm)")
        ax.grid(alpha=0.3)
    handles, labels = axes[1].get_legend_handles_labels()
    h0, l0 = axes[0].get_legend_handles_labels()
    seen = dict(zip(labels + l0, handles + h0, strict=True))
    fig.legend(seen.values(), seen.keys(), loc="lower center", ncol=6, fontsize=8)
    info = landmarks.info
    fig.suptitle(
        (title or "femur landmarks")
        + f" -- {landmarks.side} femur; head r {info.get('head_radius_mm', float('nan')):.1f} mm, "
        f"ML {landmarks.ml_width_mm:.1f} mm, AP {landmarks.ap_depth_mm:.1f} mm, "
        f"mech-anat {landmarks.mechanical_anatomic_angle_deg:.1f} deg"
    )
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
