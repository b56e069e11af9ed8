"""Picture of a fracture case: the pieces as scanned and after the measured reduction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

__all__ = ["plot_reduction"]

COLOURS = {"proximal": "tab:blue", "distal": "tab:red", "comminution": "tab:olive"}


def plot_reduction(proximal: trimesh.Trimesh, distal: trimesh.Trimesh, comminution, result,
                   path, title: str = "") -> Path:
    """Frontal and sagittal views (case frame: x right, y anterior, z proximal) of the pieces
    before and after applying the measured reduction to the distal fragment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = np.asarray(result.input_to_frame)
    Rd = np.asarray(result.distal_reduction)
    rng = np.random.default_rng(0)

    def pts(mesh, M, n=2500):
        v = np.asarray(mesh.vertices)
        v = v[rng.choice(len(v), size=min(n, len(v)), replace=False)]
        return trimesh.transform_points(v, M)

    views = [("frontal (x-z)", 0), ("sagittal (y-z)", 1)]
    fig, axes = plt.subplots(1, 4, figsize=(14, 6), sharey=True)
    for j, stage in enumerate(("as scanned", "reduced")):
        clouds = [("proximal", pts(proximal, T)),
                  ("distal", pts(distal, Rd @ T if stage == "reduced" else T))]
        if stage == "as scanned":
            clouds += [("comminution", pts(c, T, 800)) for c in comminution]
        for k, (vname, axis) in enumerate(views):
            ax = axes[2 * j + k]
            for name, P in clouds:
                ax.scatter(P[:, axis], P[:, 2], s=0.5, c=COLOURS[name], label=name)
            ax.set_title(f"{stage}: {vname}")
            ax.set_aspect("equal")
            ax.set_xlabel("mm")
    axes[0].set_ylabel("z (mm, proximal)")
    handles = [plt.Line2D([], [], ls="", marker="o", color=c, label=n) for n, c in COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=3)
    fig.suptitle(title or "fracture: pieces as scanned and after the measured reduction")
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
