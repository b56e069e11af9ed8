"""Statistics of the published analyses: per-measurement summaries, t-test and F-test."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats as _st

from ..errors import KneenavError
from .tre import TRE_FIELDS

__all__ = [
    "summary_table",
    "sensitivity_table",
    "t_test",
    "f_test",
    "compare_atlases",
    "T_TEST_ALPHA",
    "F_TEST_ALPHA",
]

T_TEST_ALPHA = 0.01  #: published significance level of the two-sample t-test on means
F_TEST_ALPHA = 0.02  #: published significance level of the F-test on variances


def _fields(df: pd.DataFrame, fields: Sequence[str] | None) -> list[str]:
    fields = list(TRE_FIELDS if fields is None else fields)
    missing = [f for f in fields if f not in df.columns]
    if missing:
        raise KneenavError(f"results table lacks the measurement columns {missing}")
    return fields


def summary_table(df: pd.DataFrame, fields: Sequence[str] | None = None, by=None) -> pd.DataFrame:
    """Mean, SD (ddof=1), min, max and count of each measurement (optionally per group)."""
    fields = _fields(df, fields)
    if by is None:
        return df[fields].agg(["mean", "std", "min", "max", "count"]).T
    return df.groupby(by)[fields].agg(["mean", "std", "min", "max", "count"])


def sensitivity_table(trials: pd.DataFrame, fields: Sequence[str] | None = None,
                      by: str = "patient") -> tuple[pd.DataFrame, pd.Series]:
    """(SD of each measurement per patient, largest SD over patients per measurement).

    The second item is the published Table 1 layout (SD, ddof=1).
    """
    fields = _fields(trials, fields)
    sd = trials.groupby(by)[fields].std(ddof=1)
    return sd, sd.max(axis=0).rename("largest SD")


def t_test(a, b, *, equal_var: bool = True) -> tuple[float, float]:
    """Two-sample t-test on the means of ``a`` and ``b``: (t, two-sided p).

    Student's pooled-variance test by default (the published analysis); ``equal_var=False``
    gives Welch's test.
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        raise KneenavError("a t-test needs at least two values in each sample")
    r = _st.ttest_ind(a, b, equal_var=equal_var)
    return float(r.statistic), float(r.pvalue)


def f_test(a, b) -> tuple[float, float]:
    """F-test of equal variances: (F = var(a) / var(b), two-sided p).

    ``p = 2 min(F_cdf(F), F_sf(F))`` with (len(a) - 1, len(b) - 1) degrees of freedom.
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        raise KneenavError("an F-test needs at least two values in each sample")
    va, vb = np.var(a, ddof=1), np.var(b, ddof=1)
    if vb == 0:
        raise KneenavError("F-test: the second sample has zero variance")
    F = va / vb
    d1, d2 = len(a) - 1, len(b) - 1
    p = 2.0 * min(_st.f.cdf(F, d1, d2), _st.f.sf(F, d1, d2))
    return float(F), float(min(p, 1.0))


def compare_atlases(
    a: pd.DataFrame,
    b: pd.DataFrame,
    fields: Sequence[str] | None = None,
    *,
    names: tuple[str, str] = ("A", "B"),
    t_alpha: float = T_TEST_ALPHA,
    f_alpha: float = F_TEST_ALPHA,
    equal_var: bool = True,
) -> pd.DataFrame:
    """Per measurement: means, SDs, t-test on means and F-test on variances of a vs b."""
    fields = _fields(a, fields)
    _fields(b, fields)
    rows = []
    na, nb = names
    for f in fields:
        x, y = a[f].dropna().to_numpy(), b[f].dropna().to_numpy()
        t, pt = t_test(x, y, equal_var=equal_var)
        F, pf = f_test(x, y)
        rows.append({
            "measurement": f,
            f"mean_{na}": x.mean(), f"mean_{nb}": y.mean(),
            f"sd_{na}": x.std(ddof=1), f"sd_{nb}": y.std(ddof=1),
            "t": t, "p_t": pt, f"means_differ_p<{t_alpha:g}": pt < t_alpha,
            "F": F, "p_F": pf, f"variances_differ_p<{f_alpha:g}": pf < f_alpha,
        })
    return pd.DataFrame(rows).set_index("measurement")
