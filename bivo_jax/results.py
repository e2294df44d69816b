"""Result tables (docs/model.md §8): final trial states -> rows -> summaries -> files.

This is the host side of the seam (STYLE §7): it reads NumPy arrays (or
anything `np.asarray` accepts, e.g. device arrays already fetched) and never
imports JAX.

| function          | does                                                           |
|-------------------|----------------------------------------------------------------|
| `to_dataframe`    | per-trial arrays + `Params` -> one self-describing row a trial  |
| `summarize`       | n, mean, sd, 95 % CI of the mean (Student t), min, max a metric |
| `status_counts`   | how many trials ended in each final status                     |
| `format_summary`  | both of the above as a plain-text terminal table               |
| `write_results`   | Parquet + CSV, each written atomically                          |

Row layout (`COLUMNS` then every `Params` field then any extra columns):
`trial, seed, scene, model, status, completion_time_s, velocity_adjustments,
adjustment_updates, emergency_stops, path_recalculations, unresolved_deadlocks,
collisions_arm_arm, collisions_arm_env, task_error, min_separation_m,
planning_time_s`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from bivo_jax import stats
from bivo_jax.io import atomic_write
from bivo_jax.params import FIELD_KINDS, Params
from bivo_jax.status import FINAL_STATUSES, STATUS_NAMES

# Keys `to_dataframe` needs in `final`, with the dtype of their column.
INT_FIELDS = (
    "end_tick",
    "velocity_adjustments",
    "adjustment_updates",
    "emergency_stops",
    "path_recalculations",
    "unresolved_deadlocks",
    "collisions_arm_arm",
    "collisions_arm_env",
)
FLOAT_FIELDS = ("min_separation_m", "planning_time_s")
FINAL_FIELDS = ("status",) + INT_FIELDS + FLOAT_FIELDS

# Columns before the Params fields, in order.
COLUMNS = (
    "trial",
    "seed",
    "scene",
    "model",
    "status",
    "completion_time_s",
    "velocity_adjustments",
    "adjustment_updates",
    "emergency_stops",
    "path_recalculations",
    "unresolved_deadlocks",
    "collisions_arm_arm",
    "collisions_arm_env",
    "task_error",
    "min_separation_m",
    "planning_time_s",
)

# The numeric metrics that `summarize` reports, in this order.
METRICS = COLUMNS[COLUMNS.index("completion_time_s"):]

SUMMARY_COLUMNS = ("metric", "n", "mean", "sd", "ci95_low", "ci95_high", "ci95_half", "min", "max")

# Every status name, in code order: the categories of the `status` column.
STATUS_CATEGORIES = tuple(STATUS_NAMES[code] for code in sorted(STATUS_NAMES))


# ---- rows ---------------------------------------------------------------------


def _integer_column(key: str, values: np.ndarray) -> np.ndarray:
    if values.dtype.kind in "iub":
        return values.astype(np.int64)
    if values.dtype.kind == "f" and np.all(np.isfinite(values)) and np.all(values == np.round(values)):
        return values.astype(np.int64)
    raise ValueError(f"final[{key!r}]: expected integers, got dtype {values.dtype}")


def _constant_str(value: str, n: int) -> pd.Series:
    return pd.Series([value] * n, dtype=str, index=pd.RangeIndex(n))


def _params_columns(params: Params, n: int) -> dict[str, Any]:
    """Every Params field as a constant column; float fields as float64 even if given as int."""
    out: dict[str, Any] = {}
    for name, kind in FIELD_KINDS.items():
        value = getattr(params, name)
        if kind == "float":
            out[name] = np.full(n, float(value), dtype=np.float64)
        elif kind == "int":
            out[name] = np.full(n, int(value), dtype=np.int64)
        elif kind == "bool":
            out[name] = np.full(n, bool(value), dtype=bool)
        else:
            out[name] = _constant_str(str(value), n)
    return out


def to_dataframe(
    final: Mapping[str, np.ndarray],
    params: Params,
    *,
    seed: int,
    trial_index: np.ndarray,
    scene: str,
    model: str = "vo",
    extra: Mapping[str, Any] | None = None,
) -> pd.DataFrame:
    """One row per trial: metrics (docs/model.md §8), then every parameter, then `extra`.

    Args:
      final: per-trial arrays, shape (B,): `status` (codes of `bivo_jax.status`),
        `end_tick` and the integer counters of `INT_FIELDS`, `min_separation_m`
        and `planning_time_s` (float). Other keys are ignored.
      params: the parameters the trials ran with (one value per column).
      seed: the sweep seed.
      trial_index: (B,) trial indices within the sweep (docs/model.md §11).
      scene: scene name; model: coordination model (`vo`, `fsm`, `hcsm`, ...).
      extra: more columns, each a scalar or a (B,) array; names must not clash.

    Returns:
      DataFrame with columns `COLUMNS`, then the `Params` fields, then `extra`.
      `completion_time_s = end_tick * tau`; `task_error = collisions_arm_arm +
      collisions_arm_env + unresolved_deadlocks`. Counters are int64, times and
      distances float64, `status` a categorical of status names.

    Raises:
      ValueError naming the key when a field is missing, has the wrong shape or
      dtype, or a status code is unknown.
    """
    trial = np.asarray(trial_index)
    if trial.ndim != 1:
        raise ValueError(f"trial_index: expected shape (B,), got {trial.shape}")
    n = trial.shape[0]
    trial = _integer_column("trial_index", trial)

    cols: dict[str, np.ndarray] = {}
    for key in FINAL_FIELDS:
        if key not in final:
            raise ValueError(f"final is missing {key!r} (needs: {', '.join(FINAL_FIELDS)})")
        values = np.asarray(final[key])
        if values.shape != (n,):
            raise ValueError(f"final[{key!r}]: shape {values.shape} does not match trial_index shape ({n},)")
        cols[key] = values

    codes = _integer_column("status", cols["status"])
    unknown = sorted(set(codes.tolist()) - set(STATUS_NAMES))
    if unknown:
        raise ValueError(f"final['status']: unknown status code(s) {unknown}; known: {sorted(STATUS_NAMES)}")
    status = pd.Categorical([STATUS_NAMES[c] for c in codes.tolist()], categories=STATUS_CATEGORIES)

    ints = {key: _integer_column(key, cols[key]) for key in INT_FIELDS}
    floats = {}
    for key in FLOAT_FIELDS:
        if cols[key].dtype.kind not in "iuf":
            raise ValueError(f"final[{key!r}]: expected numbers, got dtype {cols[key].dtype}")
        floats[key] = cols[key].astype(np.float64)

    data: dict[str, Any] = {
        "trial": trial,
        "seed": np.full(n, int(seed), dtype=np.int64),
        "scene": _constant_str(str(scene), n),
        "model": _constant_str(str(model), n),
        "status": status,
        "completion_time_s": ints["end_tick"].astype(np.float64) * float(params.tau),
        **{key: ints[key] for key in INT_FIELDS if key != "end_tick"},
        "task_error": ints["collisions_arm_arm"] + ints["collisions_arm_env"] + ints["unresolved_deadlocks"],
        **floats,
    }
    data = {key: data[key] for key in COLUMNS}  # fix the order
    for key, values in _params_columns(params, n).items():
        if key in data:
            raise ValueError(f"Params field {key!r} clashes with a metric column")
        data[key] = values
    for key, value in (extra or {}).items():
        if key in data:
            raise ValueError(f"extra column {key!r} clashes with an existing column")
        arr = np.asarray(value)
        if arr.ndim == 0:
            data[key] = [value] * n
        elif arr.shape == (n,):
            data[key] = arr
        else:
            raise ValueError(f"extra[{key!r}]: shape {arr.shape} is neither a scalar nor ({n},)")

    return pd.DataFrame(data, index=pd.RangeIndex(n))


# ---- statistics -----------------------------------------------------------------


def _describe(x: np.ndarray) -> dict[str, float]:
    x = x[~np.isnan(x)]
    n = int(x.size)
    nan = float("nan")
    mean = float(x.mean()) if n else nan
    sd = float(x.std(ddof=1)) if n >= 2 else nan
    half = stats.t_half_width(sd, n, 0.95)
    return {
        "n": n,
        "mean": mean,
        "sd": sd,
        "ci95_low": mean - half,
        "ci95_high": mean + half,
        "ci95_half": half,
        "min": float(x.min()) if n else nan,
        "max": float(x.max()) if n else nan,
    }


def _groups(df: pd.DataFrame, by: Sequence[str] | None):
    """Yield (dict of group key values, sub-frame); one group with no keys if by is empty."""
    by = list(by or [])
    missing = [c for c in by if c not in df.columns]
    if missing:
        raise ValueError(f"group column(s) {', '.join(missing)} not in the table")
    if not by:
        yield {}, df
        return
    for key, group in df.groupby(by, sort=True, observed=True, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        yield dict(zip(by, key)), group


def summarize(
    df: pd.DataFrame, by: Sequence[str] | None = None, *, metrics: Sequence[str] = METRICS
) -> pd.DataFrame:
    """Per metric (and per group of `by`): n, mean, sd (ddof=1), 95 % CI, min, max.

    The CI is mean ± t_{0.975, n-1} · sd / √n. NaN values are left out of n;
    with n < 2, sd and the CI are NaN. All rows count, whatever their status:
    filter `df` first for, e.g., completion times of `ok` trials only.

    Returns a long table: the `by` columns, then `SUMMARY_COLUMNS`, one row per
    (group, metric), metrics in the order given.
    """
    missing = [m for m in metrics if m not in df.columns]
    if missing:
        raise ValueError(f"metric column(s) {', '.join(missing)} not in the table")
    by = list(by or [])
    rows = []
    for key, group in _groups(df, by):
        for metric in metrics:
            values = pd.to_numeric(group[metric]).to_numpy(dtype=np.float64)
            rows.append({**key, "metric": metric, **_describe(values)})
    out = pd.DataFrame(rows, columns=[*by, *SUMMARY_COLUMNS])
    return out.astype({"n": np.int64})


def status_counts(df: pd.DataFrame, by: Sequence[str] | None = None) -> pd.DataFrame:
    """Trials per final status (and per group of `by`).

    Columns: the `by` columns, one int64 column per name of `FINAL_STATUSES`
    (zero where none), then any other status present (e.g. `running`), then
    `total`. Without `by`, a single row.
    """
    if "status" not in df.columns:
        raise ValueError("status column not in the table")
    by = list(by or [])
    present = set(df["status"].astype(str))
    names = list(FINAL_STATUSES) + sorted(present - set(FINAL_STATUSES))
    rows = []
    for key, group in _groups(df, by):
        status = group["status"].astype(str)
        counts = {name: int((status == name).sum()) for name in names}
        rows.append({**key, **counts, "total": int(len(group))})
    out = pd.DataFrame(rows, columns=[*by, *names, "total"])
    return out.astype({name: np.int64 for name in [*names, "total"]})


def _fmt(x: Any) -> str:
    if isinstance(x, (float, np.floating)):
        if math.isnan(x):
            return "-"
        return f"{x:.4g}"
    return str(x)


def format_summary(summary: pd.DataFrame, counts: pd.DataFrame | None = None) -> str:
    """A plain-text table of `summarize` (mean ± CI half width) and `status_counts`."""
    def left(values: pd.Series) -> list[str]:  # to_string right-aligns; pad to align left
        text = [str(v) for v in values]
        width = max((len(t) for t in text), default=0)
        return [t.ljust(width) for t in text]

    by = [c for c in summary.columns if c not in SUMMARY_COLUMNS]
    table = pd.DataFrame({c: left(summary[c]) for c in by}, index=summary.index)
    table["metric"] = left(summary["metric"])
    table["n"] = summary["n"].map(str)
    table["mean"] = summary["mean"].map(_fmt)
    table["sd"] = summary["sd"].map(_fmt)
    table["95% CI"] = [
        "-" if math.isnan(lo) else f"[{_fmt(lo)}, {_fmt(hi)}]"
        for lo, hi in zip(summary["ci95_low"], summary["ci95_high"])
    ]
    table["min"] = summary["min"].map(_fmt)
    table["max"] = summary["max"].map(_fmt)
    parts = ["metrics (mean, sd, 95% CI of the mean, min, max)", table.to_string(index=False)]
    if counts is not None:
        parts += ["", "final status counts", counts.to_string(index=False)]
    return "\n".join(parts)


# ---- files ----------------------------------------------------------------------


def write_csv(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """One table as CSV (no index), written atomically; the parent directory is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda tmp: df.to_csv(tmp, index=False))


def write_results(df: pd.DataFrame, out_dir: str | os.PathLike, stem: str = "trials") -> dict[str, Path]:
    """Write `df` as `<stem>.parquet` (pyarrow) and `<stem>.csv` in `out_dir`.

    Each file appears complete or not at all (temporary file in the same
    directory, then `os.replace`). Creates `out_dir`.

    Returns {"parquet": path, "csv": path}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    parquet = atomic_write(out / f"{stem}.parquet", lambda tmp: df.to_parquet(tmp, engine="pyarrow", index=False))
    csv = write_csv(df, out / f"{stem}.csv")
    return {"parquet": parquet, "csv": csv}
