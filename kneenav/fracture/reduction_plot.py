"""Before/after picture of a planned reduction (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_reduction(reduction, path, *, title: str = "", max_points: int = 6000) -> Path:
    """Coronal (x-z) and sagittal (y-z) views of the fragments (and a wedge), scanned and
    reduced (LPS)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..transforms import apply

    rng = np.random.default_rng(0)

    def pts(mesh, T=None):
        V = np.asarray(mesh.vertices)
        V = V if len(V) <= max_points else V[rng.choice(len(V), max_points, replace=False)]
        return V if T is None else apply(T, V)

    prox = pts(reduction.meshes[reduction.proximal])
    dist = reduction.meshes[reduction.distal]
    wedge = getattr(reduction, "wedge", None)
    wmesh = None if wedge is None else reduction.meshes[wedge.label]
    fig, axes = plt.subplots(1, 4, figsize=(14, 6), sharey=True)
    T = reduction.transform
    views = [("before, coronal", 0, None), ("before, sagittal", 1, None),
             ("after, coronal", 0, T), ("after, sagittal", 1, T)]
    for ax, (name, k, M) in zip(axes, views, strict=True):
        d = pts(dist, M)
        ax.scatter(prox[:, k], prox[:, 2], s=0.3, c="tab:blue", label="proximal")
        ax.scatter(d[:, k], d[:, 2], s=0.3, c="tab:orange", label="distal")
        if wmesh is not None:
            w = pts(wmesh, None if M is None else wedge.transform)
            ax.scatter(w[:, k], w[:, 2], s=0.3, c="tab:green", label="wedge")
        ax.set_title(name)
        ax.set_xlabel("x (L, mm)" if k == 0 else "y (P, mm)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("z (S, mm)")
    axes[0].legend(markerscale=10, loc="lower left")
    verdict = getattr(reduction, "verdict", None)
    status = "" if verdict is None else f" ({verdict.status.upper()})"
    fig.suptitle(title or f"planned reduction{status}: interpenetration "
                 f"{reduction.interpenetration_mm:.2f} mm, gap {reduction.gap_mm:.2f} mm")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return p
