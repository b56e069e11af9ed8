"""Residual picture of a registration: the atlas with the registered points coloured by their
signed distance from it (anterior, lateral, distal views in the atlas's anatomical frame)
and a per-region bar chart (RMS and largest |residual|)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..anatomy.plot import plot_path  # noqa: E402
from ..anatomy.regions import nearest_regions  # noqa: E402
from ..transforms import apply, as_points, as_transform  # noqa: E402
from .display import point_residuals  # noqa: E402

__all__ = ["plot_residuals", "atlas_regions"]


def atlas_regions(registered, atlas) -> np.ndarray:
    """Labels for registered points that came without any: the same nearest-region rule the
    verdict uses (:func:`kneenav.anatomy.regions.nearest_regions`), so the bars show the
    regions that were judged."""
    return nearest_regions(registered, atlas.surface, atlas.require_landmarks())


def plot_residuals(points, patient_to_atlas, atlas, path, *, labels=None,
                   title: str = "") -> Path:
    """Write the residual picture of ``points`` registered by ``patient_to_atlas`` (4 x 4)
    to ``atlas``; ``labels`` (region per point) default to the nearest atlas region."""
    out = plot_path(path)
    T = as_transform(patient_to_atlas, name="registration")
    P = as_points(points, name="digitized points")
    res = point_residuals(T, P, atlas.surface)
    Q = apply(T, P)
    labels = atlas_regions(Q, atlas) if labels is None else np.asarray(labels).astype(str)
    lm = atlas.require_landmarks()
    sgn = np.array([lm.side_sign, 1.0, 1.0])  # lateral drawn to the right on both sides
    F = lm.to_frame(Q) * sgn
    rng = np.random.default_rng(0)
    A = lm.to_frame(atlas.surface.sample(40000, rng)) * sgn
    A = A[A[:, 2] < F[:, 2].max() + 25.0]  # the distal femur around the points
    lim = max(1.0, float(np.percentile(np.abs(res), 98)))

    fig = plt.figure(figsize=(17, 6))
    grid = fig.add_gridspec(1, 4, width_ratios=[1, 1, 1, 0.9])
    views = (("anterior view", 0, 2, 1, "lateral (mm)", "proximal (mm)"),
             ("lateral view", 1, 2, 0, "anterior (mm)", "proximal (mm)"),
             ("distal view", 0, 1, -2, "lateral (mm)", "anterior (mm)"))
    sc = None
    for g, (name, i, j, k, xl, yl) in enumerate(views):
        ax = fig.add_subplot(grid[0, g])
        depth = np.sign(k) * A[:, abs(k)] if k else A[:, 1]
        o = np.argsort(depth)
        ax.scatter(A[o, i], A[o, j], c=depth[o], cmap="Greys_r", s=0.5, alpha=0.5,
                   linewidths=0, rasterized=True)
        d = np.sign(k) * F[:, abs(k)] if k else F[:, 1]
        o = np.argsort(d)  # the points nearest the viewer drawn last
        sc = ax.scatter(F[o, i], F[o, j], c=res[o], cmap="coolwarm", vmin=-lim, vmax=lim,
                        s=9, edgecolors="k", linewidths=0.2)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    fig.colorbar(sc, cax=fig.add_axes((0.12, 0.08, 0.45, 0.03)), orientation="horizontal",
                 label="residual: signed distance from the atlas (mm, + outside the bone)")
    ax = fig.add_subplot(grid[0, 3])
    names = list(dict.fromkeys(labels))
    rms = [float(np.sqrt(np.mean(res[labels == n] ** 2))) for n in names]
    mx = [float(np.abs(res[labels == n]).max()) for n in names]
    y = np.arange(len(names))
    ax.barh(y - 0.2, rms, 0.4, label="RMS", color="tab:blue")
    ax.barh(y + 0.2, mx, 0.4, label="max |residual|", color="tab:orange")
    ax.set_yticks(y, [f"{n.replace('_', ' ')} ({int((labels == n).sum())})" for n in names],
                  fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("mm")
    ax.set_title("residual per region")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="x")
    total = float(np.sqrt(np.mean(res**2)))
    fig.suptitle((title + " -- " if title else "") + f"{len(P)} points, RMS {total:.2f} mm, "
                 f"max |residual| {np.abs(res).max():.2f} mm (atlas {atlas.name})")
    fig.subplots_adjust(left=0.04, right=0.98, top=0.88, bottom=0.25, wspace=0.75)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
