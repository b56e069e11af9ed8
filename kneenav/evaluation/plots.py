"""Figures (matplotlib, Agg): the published Figure 2 layout of TRE distributions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .tre import TRE_FIELDS, TRE_LABELS

__all__ = ["tre_figure"]


def tre_figure(results: pd.DataFrame, path=None, *, by: str = "atlas", fields=None,
               title: str | None = None):
    """One panel per measurement; in each, one box + strip per group (atlas) side by side.

    Returns the matplotlib Figure (and writes it to ``path`` when given: PNG/PDF/SVG).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fields = list(TRE_FIELDS if fields is None else fields)
    groups = list(dict.fromkeys(results[by])) if by in results.columns else [None]
    ncol = 4
    nrow = int(np.ceil(len(fields) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.0 * nrow), squeeze=False)
    rng = np.random.default_rng(0)  # jitter only
    for ax, f in zip(axes.ravel(), fields, strict=False):
        data = [results[f].to_numpy() if g is None else results.loc[results[by] == g, f]
                .to_numpy() for g in groups]
        ax.boxplot(data, widths=0.5, showfliers=False)
        for i, d in enumerate(data, start=1):
            ax.plot(i + rng.uniform(-0.12, 0.12, len(d)), d, "o", ms=3, alpha=0.6)
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_xticks(range(1, len(groups) + 1))
        ax.set_xticklabels([str(g) for g in groups], rotation=15, fontsize=7)
        ax.set_title(TRE_LABELS.get(f, f), fontsize=8)
    for ax in axes.ravel()[len(fields):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
    return fig
