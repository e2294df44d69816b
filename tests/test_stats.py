"""bivo_jax.stats: bootstrap intervals and paired tests, against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from bivo_jax import stats


# ---- bootstrap ----------------------------------------------------------------------------


def test_bootstrap_constant_and_empty_samples():
    assert stats.bootstrap_mean_ci([2.5, 2.5, 2.5, 2.5]) == (2.5, 2.5)
    lo, hi = stats.bootstrap_mean_ci([])
    assert math.isnan(lo) and math.isnan(hi)
    # NaNs are dropped, not propagated.
    assert stats.bootstrap_mean_ci([1.0, float("nan"), 1.0]) == (1.0, 1.0)


def test_bootstrap_two_point_sample_by_hand():
    # Resample means of {0, 1} (n = 2): 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4,
    # so the 2.5 % and 97.5 % quantiles of 2000 of them are 0 and 1.
    means = stats.bootstrap_means([0.0, 1.0], n_resamples=2000, seed=1)
    assert set(np.unique(means)) == {0.0, 0.5, 1.0}
    assert abs(np.mean(means == 0.5) - 0.5) < 0.05
    assert stats.bootstrap_mean_ci([0.0, 1.0], seed=1) == (0.0, 1.0)


def test_bootstrap_is_seeded_and_independent_of_block_size(monkeypatch):
    x = np.random.default_rng(3).normal(size=1001)
    a = stats.bootstrap_means(x, n_resamples=50, seed=4)
    assert np.array_equal(a, stats.bootstrap_means(x, n_resamples=50, seed=4))
    assert not np.array_equal(a, stats.bootstrap_means(x, n_resamples=50, seed=5))
    monkeypatch.setattr(stats, "_BLOCK_ELEMENTS", 1001 * 7)  # 8 blocks instead of one
    assert np.array_equal(a, stats.bootstrap_means(x, n_resamples=50, seed=4))


def test_bootstrap_ci_width_matches_normal_theory():
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 2.0, size=400)  # continuous: index resampling
    lo, hi = stats.bootstrap_mean_ci(x, seed=2)
    assert lo < x.mean() < hi
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.12)
    y = (rng.random(500) < 0.3).astype(float)  # two values: multinomial resampling
    lo, hi = stats.bootstrap_mean_ci(y, seed=2)
    p = y.mean()
    assert (hi - lo) / 2 == pytest.approx(1.96 * math.sqrt(p * (1 - p) / y.size), rel=0.12)
    assert lo < p < hi


def test_bootstrap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_resamples"):
        stats.bootstrap_means([1.0, 2.0], n_resamples=0)
    with pytest.raises(ValueError, match="confidence"):
        stats.bootstrap_mean_ci([1.0, 2.0], confidence=1.0)


def test_summarize_bootstrap_groups_and_columns():
    df = pd.DataFrame({"g": ["a", "a", "b", "b", "b"], "x": [1.0, 3.0, 2.0, 2.0, 2.0]})
    out = stats.summarize_bootstrap(df, ["x"], ["g"], n_resamples=200)
    assert list(out.columns) == ["g", *stats.DESCRIBE_COLUMNS]
    a = out.loc[out["g"] == "a"].iloc[0]
    b = out.loc[out["g"] == "b"].iloc[0]
    assert (a["n"], a["mean"], a["sd"]) == (2, 2.0, pytest.approx(math.sqrt(2)))
    assert (b["ci_low"], b["ci_high"], b["sd"]) == (2.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="nope"):
        stats.summarize_bootstrap(df, ["nope"], ["g"])


# ---- t interval ---------------------------------------------------------------------------------


def test_t_half_width_by_hand():
    # t quantiles: t_{0.975, 9} = 2.262157, t_{0.975, 1} = 12.706205, t_{0.95, 4} = 2.131847.
    assert stats.t_half_width(1.0, 10) == pytest.approx(2.262157 / math.sqrt(10), rel=1e-6)
    assert stats.t_half_width(3.0, 2) == pytest.approx(12.706205 * 3.0 / math.sqrt(2), rel=1e-6)
    assert stats.t_half_width(2.0, 5, confidence=0.90) == pytest.approx(2.131847 * 2.0 / math.sqrt(5), rel=1e-6)
    assert math.isnan(stats.t_half_width(1.0, 1)) and math.isnan(stats.t_half_width(math.nan, 0))
    with pytest.raises(ValueError, match="confidence"):
        stats.t_half_width(1.0, 10, confidence=95)


# ---- Wilcoxon signed rank --------------------------------------------------------------------


def test_wilcoxon_no_ties_by_hand():
    # |d| ranks 1..6; positives at ranks 1, 3, 4, 6: W+ = 14, W- = 7.
    # E = 6·7/4 = 10.5, Var = 6·7·13/24 = 22.75, z = 3.5/√22.75.
    w = stats.wilcoxon_signed_rank([1, -2, 3, 4, -5, 6])
    assert (w.w_plus, w.w_minus, w.n, w.n_zero) == (14.0, 7.0, 6, 0)
    z = 3.5 / math.sqrt(22.75)
    assert w.z == pytest.approx(z, rel=1e-12)
    assert w.p_value == pytest.approx(math.erfc(z / math.sqrt(2)), rel=1e-12)
    assert w.rank_biserial == pytest.approx(7 / 21)
    wc = stats.wilcoxon_signed_rank([1, -2, 3, 4, -5, 6], continuity=True)
    assert wc.z == pytest.approx(3.0 / math.sqrt(22.75), rel=1e-12)


def test_wilcoxon_zeros_and_ties_by_hand():
    # Zero dropped; |d| = 1, 1, 2, 2, 3 -> ranks 1.5, 1.5, 3.5, 3.5, 5; W+ = 1.5 + 3.5 + 3.5 = 8.5.
    # Var = 5·6·11/24 - ((2³-2) + (2³-2))/48 = 13.75 - 0.25 = 13.5; z = (8.5 - 7.5)/√13.5.
    w = stats.wilcoxon_signed_rank([0, 1, -1, 2, 2, -3])
    assert (w.w_plus, w.w_minus, w.n, w.n_zero) == (8.5, 6.5, 5, 1)
    assert w.z == pytest.approx(1 / math.sqrt(13.5), rel=1e-12)
    assert w.p_value == pytest.approx(math.erfc(1 / math.sqrt(13.5) / math.sqrt(2)), rel=1e-12)


def test_wilcoxon_sign_symmetry_and_degenerate_cases():
    d = np.array([0.5, -1.2, 2.0, 3.1, 0.7, -0.2, 1.5])
    w, m = stats.wilcoxon_signed_rank(d), stats.wilcoxon_signed_rank(-d)
    assert m.z == pytest.approx(-w.z) and m.p_value == pytest.approx(w.p_value)
    zeros = stats.wilcoxon_signed_rank([0.0, 0.0, 0.0])
    assert (zeros.n, zeros.n_zero, zeros.p_value) == (0, 3, 1.0)
    ties = stats.wilcoxon_signed_rank([2.0] * 12)  # one tie group: variance stays positive
    assert ties.z > 0 and ties.p_value < 0.01


# ---- paired t ----------------------------------------------------------------------------------


def test_paired_t_by_hand():
    # d = 1, 2, 4: mean 7/3, sd √(7/3), t = √7 with 2 dof; p = 1 - √7/3 (closed form for dof 2).
    r = stats.paired_t_test([1.0, 2.0, 4.0])
    assert (r.n, r.dof) == (3, 2)
    assert r.t == pytest.approx(math.sqrt(7), rel=1e-12)
    assert r.p_value == pytest.approx(1 - math.sqrt(7) / 3, rel=1e-10)
    # d = 1, 3: t = 2 with 1 dof; p = 1 - 2 atan(2)/pi.
    r = stats.paired_t_test([1.0, 3.0])
    assert r.p_value == pytest.approx(1 - 2 * math.atan(2) / math.pi, rel=1e-10)


def test_paired_t_degenerate_cases():
    assert math.isnan(stats.paired_t_test([1.0]).p_value)
    same = stats.paired_t_test([0.5, 0.5, 0.5])
    assert same.t == math.inf and same.p_value == 0.0
    zero = stats.paired_t_test([0.0, 0.0])
    assert (zero.t, zero.p_value) == (0.0, 1.0)
    assert stats.cohens_dz([1.0, 2.0, 4.0]) == pytest.approx((7 / 3) / math.sqrt(7 / 3))


# ---- pairing rows ---------------------------------------------------------------------------------


def _two_models() -> pd.DataFrame:
    a = pd.DataFrame({"model": "vo", "seed": 0, "trial": [0, 1, 2, 3], "x": [10.0, 11.0, 12.0, 13.0]})
    b = pd.DataFrame({"model": "fsm", "seed": 0, "trial": [3, 2, 1, 0, 9], "x": [12.5, 11.0, 9.0, 9.5, 1.0]})
    return pd.concat([a, b], ignore_index=True)


def test_pair_samples_matches_on_seed_and_trial_not_row_order():
    pairs = stats.pair_samples(_two_models(), "model", "vo", "fsm", "x")
    assert pairs["trial"].tolist() == [0, 1, 2, 3]  # trial 9 has no partner
    assert (pairs["a"] - pairs["b"]).tolist() == [0.5, 2.0, 1.0, 0.5]


def test_paired_difference_by_hand():
    r = stats.paired_difference(_two_models(), "model", "vo", "fsm", "x", n_resamples=500)
    d = np.array([0.5, 2.0, 1.0, 0.5])
    assert r["n_pairs"] == 4
    assert r["mean_diff"] == pytest.approx(d.mean())
    assert r["median_diff"] == pytest.approx(0.75)
    assert r["ci_low"] <= d.mean() <= r["ci_high"]
    assert r["t_p"] == pytest.approx(stats.paired_t_test(d).p_value)
    # |d| = 0.5, 0.5, 1, 2 all positive: W+ = 10, E = 5, Var = 4·5·9/24 - 6/48 = 7.375.
    assert r["wilcoxon_z"] == pytest.approx(5 / math.sqrt(7.375))
    assert r["rank_biserial"] == 1.0


def test_pairing_refuses_ambiguous_keys_and_skips_absent_levels():
    df = pd.concat([_two_models(), pd.DataFrame({"model": ["vo"], "seed": [0], "trial": [1], "x": [0.0]})])
    with pytest.raises(ValueError, match="more than one row"):
        stats.pair_samples(df, "model", "vo", "fsm", "x")
    table = stats.paired_table(_two_models(), "model", [("vo", "fsm"), ("vo", "hcsm")], ["x"], n_resamples=100)
    assert table[["a", "b"]].values.tolist() == [["vo", "fsm"]]
    assert list(table.columns) == list(stats.PAIRED_COLUMNS)


def test_format_p():
    assert stats.format_p(0.04321) == "0.043"
    assert stats.format_p(2.5e-7) == "2.5e-07"
    assert stats.format_p(0.0) == "< 1e-16"
    assert stats.format_p(float("nan")) == "–"
