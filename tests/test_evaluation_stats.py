"""t-test and F-test against scipy and a hand computation on a hand-made table."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from kneenav.errors import KneenavError
from kneenav.evaluation import (
    compare_atlases,
    f_test,
    sensitivity_table,
    summary_table,
    t_test,
)

A = [1.0, 2.0, 3.0, 4.0, 5.0]
B = [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]


def test_t_test_by_hand_and_scipy():
    # hand: means 3 and 7, variances 2.5 and 14, pooled variance (4*2.5 + 5*14)/9
    sp2 = (4 * 2.5 + 5 * 14.0) / 9
    t_hand = (3.0 - 7.0) / math.sqrt(sp2 * (1 / 5 + 1 / 6))
    assert t_hand == pytest.approx(-2.215646, abs=1e-6)
    t, p = t_test(A, B)
    assert t == pytest.approx(t_hand, rel=1e-12)
    p_hand = 2 * stats.t.sf(abs(t_hand), 9)
    assert p == pytest.approx(p_hand, rel=1e-12)
    r = stats.ttest_ind(A, B)
    assert (t, p) == pytest.approx((r.statistic, r.pvalue), rel=1e-12)


def test_f_test_by_hand_and_scipy():
    F, p = f_test(A, B)
    assert F == pytest.approx(2.5 / 14.0, rel=1e-12)
    # two-sided: twice the smaller tail, df (4, 5)
    assert p == pytest.approx(2 * stats.f.cdf(2.5 / 14.0, 4, 5), rel=1e-12)
    F2, p2 = f_test(B, A)
    assert F2 == pytest.approx(14.0 / 2.5) and p2 == pytest.approx(p, rel=1e-10)
    # equal-variance samples: F = 1, p = 1
    assert f_test([1, 2, 3], [11, 12, 13]) == pytest.approx((1.0, 1.0))
    with pytest.raises(KneenavError):
        f_test([1.0], B)


def test_compare_atlases_table():
    a = pd.DataFrame({"knee_ml_mm": A, "mech_frontal_deg": [0.1, 0.2, 0.1, 0.3, 0.2]})
    b = pd.DataFrame({"knee_ml_mm": B, "mech_frontal_deg": [0.1, 0.4, 0.2, 0.3, 0.9, 0.0]})
    tab = compare_atlases(a, b, ["knee_ml_mm", "mech_frontal_deg"], names=("default", "p12"))
    row = tab.loc["knee_ml_mm"]
    assert row["t"] == pytest.approx(stats.ttest_ind(A, B).statistic)
    assert row["F"] == pytest.approx(2.5 / 14.0)
    assert row["mean_default"] == 3.0 and row["mean_p12"] == 7.0
    assert not row["means_differ_p<0.01"]  # p = 0.054
    assert bool(row["variances_differ_p<0.02"]) == (row["p_F"] < 0.02)


def test_sensitivity_and_summary_tables():
    df = pd.DataFrame({
        "patient": ["a"] * 3 + ["b"] * 3,
        "knee_ml_mm": [0, 1, 2, 0, 0, 0.5],
        "mech_frontal_deg": [0, 0, 0, 1, 2, 3],
    })
    sd, table = sensitivity_table(df, ["knee_ml_mm", "mech_frontal_deg"])
    assert sd.loc["a", "knee_ml_mm"] == pytest.approx(1.0)
    assert table["mech_frontal_deg"] == pytest.approx(1.0)
    assert table["knee_ml_mm"] == pytest.approx(1.0)
    s = summary_table(df, ["knee_ml_mm"])
    assert s.loc["knee_ml_mm", "max"] == 2.0
    assert s.loc["knee_ml_mm", "std"] == pytest.approx(np.std(df["knee_ml_mm"], ddof=1))
