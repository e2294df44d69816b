"""The project's statistics: t intervals, bootstrap intervals and paired model comparisons.

Host-side NumPy and SciPy (`scipy.stats` gives the distributions and the ranks; no
JAX). Everything that draws random numbers takes a `seed`, so a report is the same
every time it is regenerated.

| function                 | does                                                            |
|--------------------------|-----------------------------------------------------------------|
| `t_half_width`           | half width of the Student t CI of a mean (`results.summarize`)  |
| `bootstrap_mean_ci`      | percentile bootstrap CI of the mean (vectorised, seeded)        |
| `describe`               | n, mean, sd, bootstrap CI of one sample                         |
| `summarize_bootstrap`    | `describe` per group and metric, as a long table                |
| `wilcoxon_signed_rank`   | paired rank test, normal approximation with tie correction      |
| `paired_t_test`          | paired (one-sample) Student t test, exact p from the t CDF      |
| `pair_samples`           | align two conditions on the same (seed, trial)                  |
| `paired_difference`      | the whole comparison of two conditions on one metric            |
| `paired_table`           | `paired_difference` for several pairs and metrics               |

Conventions: a difference is always `a − b` (first named minus second);
p-values are two-sided; NaN values are dropped (pairs with a NaN on either
side are dropped). The effect sizes are Cohen's d_z (mean difference over the
sd of the differences) and the matched-pairs rank-biserial correlation
r = (W+ − W−) / (W+ + W−), in [−1, 1].
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
import scipy.stats

DEFAULT_RESAMPLES = 2000
DEFAULT_CONFIDENCE = 0.95
# Elements of the (resamples × n) index block drawn at once: bounds memory
# whatever n is; the block size depends on n only, so the result for a given
# (x, seed) does not depend on anything else.
_BLOCK_ELEMENTS = 1 << 23
# Samples with at most this many distinct values are resampled by multinomial counts.
_FEW_VALUES = 64


def _clean(x) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64).ravel()
    return arr[~np.isnan(arr)]


# ---- bootstrap ------------------------------------------------------------------


def bootstrap_means(x, *, n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> np.ndarray:
    """Means of `n_resamples` resamples (with replacement) of the non-NaN values of x.

    A sample with few distinct values (counters) is resampled through the
    multinomial counts of its values, which has the same distribution as
    drawing indices and costs O(resamples × distinct values); otherwise
    indices are drawn in blocks. Returns a (n_resamples,) array; empty when x
    has no values.
    """
    x = _clean(x)
    n = x.size
    if isinstance(n_resamples, bool) or int(n_resamples) != n_resamples or n_resamples < 1:
        raise ValueError(f"n_resamples = {n_resamples!r}: must be an integer >= 1")
    n_resamples = int(n_resamples)
    if n == 0:
        return np.empty(0)
    rng = np.random.default_rng(seed)
    values, counts = np.unique(x, return_counts=True)
    if values.size <= _FEW_VALUES:
        draws = rng.multinomial(n, counts / n, size=n_resamples)
        return draws @ values / n
    block = max(1, _BLOCK_ELEMENTS // n)
    out = np.empty(n_resamples)
    for start in range(0, n_resamples, block):
        stop = min(n_resamples, start + block)
        idx = rng.integers(0, n, size=(stop - start, n), dtype=np.int32 if n < 2**31 else np.int64)
        out[start:stop] = np.take(x, idx).sum(axis=1) / n
    return out


def bootstrap_mean_ci(
    x,
    *,
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of x.

    Resamples x (NaNs dropped) `n_resamples` times with replacement from a
    generator seeded with `seed`, and returns the (1−c)/2 and (1+c)/2
    quantiles (linear interpolation) of the resample means. A constant sample
    gives (c, c); an empty one (nan, nan).

    >>> bootstrap_mean_ci([2.0, 2.0, 2.0])
    (2.0, 2.0)
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r}: must be in (0, 1)")
    means = bootstrap_means(x, n_resamples=n_resamples, seed=seed)
    if means.size == 0:
        return (math.nan, math.nan)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def describe(
    x, *, n_resamples: int = DEFAULT_RESAMPLES, confidence: float = DEFAULT_CONFIDENCE, seed: int = 0
) -> dict[str, float]:
    """n, mean, sd (ddof=1), bootstrap CI of the mean (`ci_low`, `ci_high`), min, max."""
    x = _clean(x)
    n = int(x.size)
    nan = math.nan
    lo, hi = bootstrap_mean_ci(x, n_resamples=n_resamples, confidence=confidence, seed=seed)
    return {
        "n": n,
        "mean": float(x.mean()) if n else nan,
        "sd": float(x.std(ddof=1)) if n >= 2 else nan,
        "ci_low": lo,
        "ci_high": hi,
        "min": float(x.min()) if n else nan,
        "max": float(x.max()) if n else nan,
    }


DESCRIBE_COLUMNS = ("metric", "n", "mean", "sd", "ci_low", "ci_high", "min", "max")


def summarize_bootstrap(
    df: pd.DataFrame,
    metrics: Sequence[str],
    by: Sequence[str] | None = None,
    *,
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> pd.DataFrame:
    """`describe` of each metric per group of `by`: the `by` columns then `DESCRIBE_COLUMNS`.

    Every group and metric uses the same seed, so adding a group does not
    change the intervals of the others.
    """
    by = list(by or [])
    missing = [c for c in [*by, *metrics] if c not in df.columns]
    if missing:
        raise ValueError(f"column(s) {', '.join(missing)} not in the table")
    groups = df.groupby(by, sort=True, observed=True, dropna=False) if by else [((), df)]
    rows = []
    for key, group in groups:
        key = key if isinstance(key, tuple) else (key,)
        for metric in metrics:
            values = pd.to_numeric(group[metric], errors="coerce").to_numpy(dtype=np.float64)
            rows.append({**dict(zip(by, key)), "metric": metric,
                         **describe(values, n_resamples=n_resamples, confidence=confidence, seed=seed)})
    out = pd.DataFrame(rows, columns=[*by, *DESCRIBE_COLUMNS])
    return out.astype({"n": np.int64})


# ---- t interval ------------------------------------------------------------------


def t_half_width(sd: float, n: int, confidence: float = DEFAULT_CONFIDENCE) -> float:
    """Half width of the Student t confidence interval of a mean: t_{(1+c)/2, n−1} · sd / √n.

    NaN where n < 2 (no sd). A sample of 10 with sd 1: 2.262 / √10.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r}: must be in (0, 1)")
    if n < 2:
        return math.nan
    return float(scipy.stats.t.ppf((1.0 + confidence) / 2.0, n - 1)) * sd / math.sqrt(n)


# ---- paired tests ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WilcoxonResult:
    """Wilcoxon signed-rank test of paired differences (normal approximation).

    w_plus, w_minus: rank sums of the positive and negative differences;
    n: differences left after dropping zeros; n_zero: zeros dropped;
    z: standardised W+ (tie-corrected variance); p_value: two-sided;
    rank_biserial: (W+ − W−) / (W+ + W−).
    """

    w_plus: float
    w_minus: float
    n: int
    n_zero: int
    z: float
    p_value: float
    rank_biserial: float


def wilcoxon_signed_rank(d, *, continuity: bool = False) -> WilcoxonResult:
    """Wilcoxon signed-rank test that the paired differences d are centred on 0.

    Zeros are dropped (Wilcox's method); |d| is ranked with average ranks for
    ties. Under H0, E[W+] = n(n+1)/4 and
    Var[W+] = n(n+1)(2n+1)/24 − Σ_ties (t³ − t)/48,
    z = (W+ − E[W+] − c) / √Var with c = ½·sign(W+ − E) when `continuity`,
    else 0; p = 2·P(Z > |z|). With no non-zero difference, z = 0 and p = 1.
    """
    d = _clean(d)
    nonzero = d[d != 0.0]
    n, n_zero = int(nonzero.size), int(d.size - nonzero.size)
    if n == 0:
        return WilcoxonResult(0.0, 0.0, 0, n_zero, 0.0, 1.0, 0.0)
    absd = np.abs(nonzero)
    ranks = scipy.stats.rankdata(absd, method="average")
    w_plus = float(ranks[nonzero > 0].sum())
    w_minus = float(ranks[nonzero < 0].sum())
    _, counts = np.unique(absd, return_counts=True)
    tie = float(np.sum(counts.astype(np.float64) ** 3 - counts))
    mean = n * (n + 1) / 4.0
    var = n * (n + 1) * (2 * n + 1) / 24.0 - tie / 48.0
    diff = w_plus - mean
    if continuity and diff != 0.0:
        diff -= 0.5 * math.copysign(1.0, diff)
    z = diff / math.sqrt(var)  # var > 0 for n >= 1, even when every |d| ties
    p = min(1.0, 2.0 * float(scipy.stats.norm.sf(abs(z))))
    r = (w_plus - w_minus) / (w_plus + w_minus)
    return WilcoxonResult(w_plus, w_minus, n, n_zero, float(z), float(p), float(r))


@dataclasses.dataclass(frozen=True)
class TTestResult:
    """Paired t test: t = mean(d) / (sd(d)/√n), dof = n − 1, two-sided p."""

    mean: float
    sd: float
    n: int
    t: float
    dof: int
    p_value: float


def paired_t_test(d) -> TTestResult:
    """Student t test that the mean of the paired differences d is 0.

    n < 2 gives NaN t and p. All differences equal: sd = 0, so t = ±inf and
    p = 0 if their mean is non-zero, and t = 0, p = 1 if they are all zero.
    """
    d = _clean(d)
    n = int(d.size)
    nan = math.nan
    if n < 2:
        return TTestResult(float(d.mean()) if n else nan, nan, n, nan, max(n - 1, 0), nan)
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    if sd == 0.0:
        t = 0.0 if mean == 0.0 else math.copysign(math.inf, mean)
    else:
        t = mean / (sd / math.sqrt(n))
    p = 1.0 if t == 0.0 else min(1.0, 2.0 * float(scipy.stats.t.sf(abs(t), n - 1)))
    return TTestResult(mean, sd, n, float(t), n - 1, float(p))


def cohens_dz(d) -> float:
    """Cohen's d_z: mean of the paired differences over their sd (NaN if n < 2 or sd = 0)."""
    d = _clean(d)
    if d.size < 2:
        return math.nan
    sd = float(d.std(ddof=1))
    return float(d.mean()) / sd if sd > 0 else math.nan


# ---- pairing conditions in a trial table ---------------------------------------------


def pair_samples(
    df: pd.DataFrame,
    factor: str,
    a,
    b,
    metric: str,
    *,
    on: Sequence[str] = ("seed", "trial"),
) -> pd.DataFrame:
    """Rows of condition `a` and `b` of column `factor` matched on the `on` columns.

    Returns a frame with the `on` columns and `a`, `b` (the metric of each
    side), in `on` order. Only keys present on both sides are kept.

    Raises ValueError when a key appears twice within one condition (the
    pairing would be ambiguous: e.g. rows of two parameter settings mixed).
    """
    on = list(on)
    for col in [factor, metric, *on]:
        if col not in df.columns:
            raise ValueError(f"column {col!r} not in the table")
    sides = []
    for level, name in ((a, "a"), (b, "b")):
        sub = df.loc[df[factor] == level, [*on, metric]]
        dup = sub.duplicated(on)
        if dup.any():
            key = sub.loc[dup, on].iloc[0].to_dict()
            raise ValueError(f"{factor} = {level!r}: more than one row for {key}; filter the table first")
        sides.append(sub.rename(columns={metric: name}))
    merged = sides[0].merge(sides[1], on=on, how="inner")
    merged["a"] = pd.to_numeric(merged["a"], errors="coerce").astype(np.float64)
    merged["b"] = pd.to_numeric(merged["b"], errors="coerce").astype(np.float64)
    return merged.sort_values(on, kind="mergesort").reset_index(drop=True)


PAIRED_COLUMNS = (
    "metric", "a", "b", "n_pairs", "mean_a", "mean_b", "mean_diff", "ci_low", "ci_high",
    "median_diff", "wilcoxon_z", "wilcoxon_p", "t", "t_p", "cohens_dz", "rank_biserial",
)


def paired_difference(
    df: pd.DataFrame,
    factor: str,
    a,
    b,
    metric: str,
    *,
    on: Sequence[str] = ("seed", "trial"),
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> dict[str, float]:
    """Compare conditions `a` and `b` on `metric` over the trials they share.

    d = metric(a) − metric(b) per shared (seed, trial). Returns one row of
    `PAIRED_COLUMNS`: pair count, both means, mean of d with its bootstrap CI,
    median of d, the Wilcoxon signed-rank z and p, the paired t and p, and
    the two effect sizes.
    """
    pairs = pair_samples(df, factor, a, b, metric, on=on)
    keep = ~(pairs["a"].isna() | pairs["b"].isna())
    va, vb = pairs.loc[keep, "a"].to_numpy(), pairs.loc[keep, "b"].to_numpy()
    d = va - vb
    nan = math.nan
    n = int(d.size)
    w = wilcoxon_signed_rank(d)
    t = paired_t_test(d)
    lo, hi = bootstrap_mean_ci(d, n_resamples=n_resamples, confidence=confidence, seed=seed)
    return {
        "metric": metric,
        "a": a,
        "b": b,
        "n_pairs": n,
        "mean_a": float(va.mean()) if n else nan,
        "mean_b": float(vb.mean()) if n else nan,
        "mean_diff": float(d.mean()) if n else nan,
        "ci_low": lo,
        "ci_high": hi,
        "median_diff": float(np.median(d)) if n else nan,
        "wilcoxon_z": w.z if n else nan,
        "wilcoxon_p": w.p_value if n else nan,
        "t": t.t,
        "t_p": t.p_value,
        "cohens_dz": cohens_dz(d),
        "rank_biserial": w.rank_biserial if n else nan,
    }


def paired_table(
    df: pd.DataFrame,
    factor: str,
    pairs: Iterable[tuple[object, object]],
    metrics: Sequence[str],
    *,
    on: Sequence[str] = ("seed", "trial"),
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> pd.DataFrame:
    """`paired_difference` for every (a, b) in `pairs` and every metric: one row each.

    Pairs whose levels are not both in `df[factor]` are skipped.
    """
    present = set(df[factor].unique()) if factor in df.columns else set()
    rows = []
    for a, b in pairs:
        if a not in present or b not in present:
            continue
        for metric in metrics:
            if metric not in df.columns:
                continue
            rows.append(paired_difference(df, factor, a, b, metric, on=on, n_resamples=n_resamples,
                                          confidence=confidence, seed=seed))
    return pd.DataFrame(rows, columns=list(PAIRED_COLUMNS))


def format_p(p: float) -> str:
    """A p-value for a table: 3 significant digits, '< 1e-16' below double precision."""
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "–"
    if p < 1e-16:
        return "< 1e-16"
    if p < 1e-3:
        return f"{p:.1e}"
    return f"{p:.3f}"

