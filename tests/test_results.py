"""bivo_jax.results: rows, statistics, files."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from bivo_jax import status as st
from bivo_jax.params import Params
from bivo_jax.results import (
    COLUMNS,
    METRICS,
    SUMMARY_COLUMNS,
    format_summary,
    status_counts,
    summarize,
    to_dataframe,
    write_results,
)


def make_final(n: int = 4) -> dict[str, np.ndarray]:
    """A hand-made final state of n trials (n <= 4 uses the first rows)."""
    final = {
        "status": np.array([st.OK, st.UNRESOLVED_DEADLOCK, st.TIMEOUT, st.OK], dtype=np.int32),
        "end_tick": np.array([20_000, 5_000, 240_000, 21_000], dtype=np.int32),
        "velocity_adjustments": np.array([3, 1, 0, 2], dtype=np.int32),
        "adjustment_updates": np.array([5, 2, 0, 2], dtype=np.int32),
        "emergency_stops": np.array([0, 1, 0, 1], dtype=np.int32),
        "path_recalculations": np.array([0, 0, 0, 1], dtype=np.int32),
        "unresolved_deadlocks": np.array([0, 1, 0, 0], dtype=np.int32),
        "collisions_arm_arm": np.array([0, 0, 2, 0], dtype=np.int32),
        "collisions_arm_env": np.array([1, 0, 1, 0], dtype=np.int32),
        "min_separation_m": np.array([0.04, 0.029, 0.01, 0.035], dtype=np.float32),
        "planning_time_s": np.array([0.5, 0.25, 1.0, 0.75]),
    }
    return {k: v[:n] for k, v in final.items()}


def make_df(final=None, params=None, **kw) -> pd.DataFrame:
    final = make_final() if final is None else final
    n = len(final["status"])
    args = dict(seed=7, trial_index=np.arange(n) + 10, scene="pick_and_place")
    args.update(kw)
    return to_dataframe(final, params or Params(), **args)


# ---- to_dataframe ---------------------------------------------------------------


def test_columns_in_order_then_params_then_extra():
    df = make_df(extra={"gpu": "h100", "chunk": np.arange(4)})
    param_names = [f.name for f in dataclasses.fields(Params)]
    assert list(df.columns) == [*COLUMNS, *param_names, "gpu", "chunk"]
    assert COLUMNS[:5] == ("trial", "seed", "scene", "model", "status")
    assert len(df) == 4
    assert isinstance(df.index, pd.RangeIndex)


def test_dtypes():
    df = make_df()
    int_cols = [
        "trial", "seed", "velocity_adjustments", "adjustment_updates", "emergency_stops",
        "path_recalculations", "unresolved_deadlocks", "collisions_arm_arm",
        "collisions_arm_env", "task_error", "max_replans", "n_objects",
    ]
    for col in int_cols:
        assert df[col].dtype == np.int64, col
    float_cols = ["completion_time_s", "min_separation_m", "planning_time_s"]
    float_cols += [f.name for f in dataclasses.fields(Params) if f.type == "float"]
    for col in float_cols:
        assert df[col].dtype == np.float64, col
    for col in ["scene", "model", "velocity_function", "reset_point", "deadlock_shape", "deadlock_escape",
                "deadlock_resolution"]:
        assert pd.api.types.is_string_dtype(df[col]), col
    assert isinstance(df["status"].dtype, pd.CategoricalDtype)
    assert set(st.FINAL_STATUSES) <= set(df["status"].cat.categories)


def test_values_status_time_task_error():
    params = Params(tau=0.001, velocity_function="step")
    df = make_df(params=params, model="fsm")
    assert df["status"].astype(str).tolist() == ["ok", "unresolved_deadlock", "timeout", "ok"]
    # completion_time_s = end_tick * tau
    np.testing.assert_allclose(df["completion_time_s"], [20.0, 5.0, 240.0, 21.0], rtol=0, atol=1e-12)
    # task_error = arm-arm + arm-env collisions + unresolved deadlocks
    assert df["task_error"].tolist() == [1, 1, 3, 0]
    assert df["trial"].tolist() == [10, 11, 12, 13]
    assert (df["seed"] == 7).all() and (df["model"] == "fsm").all() and (df["scene"] == "pick_and_place").all()
    assert (df["velocity_function"] == "step").all() and (df["tau"] == 0.001).all()
    assert df["min_separation_m"].tolist() == pytest.approx([0.04, 0.029, 0.01, 0.035], rel=1e-6)


def test_int_param_given_as_float_field_is_float64():
    df = make_df(params=Params(max_time=100))  # an int for a float field
    assert df["max_time"].dtype == np.float64


def test_missing_key_is_named():
    final = make_final()
    del final["emergency_stops"]
    with pytest.raises(ValueError, match="emergency_stops"):
        make_df(final)


def test_shape_mismatch_is_named():
    final = make_final()
    final["planning_time_s"] = final["planning_time_s"][:3]
    with pytest.raises(ValueError, match="planning_time_s"):
        make_df(final)
    with pytest.raises(ValueError, match="trial_index"):
        make_df(trial_index=np.zeros((2, 2), dtype=int))


def test_bad_status_and_extra_are_named():
    final = make_final()
    final["status"] = np.array([1, 99, 1, 1])
    with pytest.raises(ValueError, match="status"):
        make_df(final)
    with pytest.raises(ValueError, match="clash"):
        make_df(extra={"v0": 1.0})
    with pytest.raises(ValueError, match="bad"):
        make_df(extra={"bad": np.arange(3)})


def test_empty_batch():
    final = {k: v[:0] for k, v in make_final().items()}
    df = make_df(final)
    assert len(df) == 0
    assert df["task_error"].dtype == np.int64


# ---- statistics -----------------------------------------------------------------


def ten_trials() -> pd.DataFrame:
    """Completion times 1, 2, ..., 10 s."""
    final = {k: np.resize(v, 10) for k, v in make_final().items()}
    final["end_tick"] = np.arange(1, 11) * 2000  # tau = 0.0005 s
    return make_df(final, trial_index=np.arange(10))


def test_summarize_by_hand():
    s = summarize(ten_trials())
    assert list(s.columns) == list(SUMMARY_COLUMNS)
    assert s["metric"].tolist() == list(METRICS)
    row = s.set_index("metric").loc["completion_time_s"]
    # x = 1..10: mean 5.5, sum of squared deviations 82.5, sd = sqrt(82.5 / 9)
    sd = math.sqrt(82.5 / 9)
    half = 2.262157 * sd / math.sqrt(10)
    assert row["n"] == 10
    assert row["mean"] == pytest.approx(5.5)
    assert row["sd"] == pytest.approx(3.0276504, rel=1e-7)
    assert row["ci95_half"] == pytest.approx(half, rel=1e-6)
    assert row["ci95_low"] == pytest.approx(5.5 - 2.165851, abs=1e-5)
    assert row["ci95_high"] == pytest.approx(5.5 + 2.165851, abs=1e-5)
    assert (row["min"], row["max"]) == (1.0, 10.0)
    assert s["n"].dtype == np.int64


def test_summarize_small_samples():
    s = summarize(make_df(trial_index=np.arange(4))).set_index("metric")
    # task_error = [1, 1, 3, 0]: mean 1.25, sd = sqrt(4.75 / 3)
    row = s.loc["task_error"]
    assert row["mean"] == pytest.approx(1.25)
    assert row["sd"] == pytest.approx(math.sqrt(4.75 / 3))
    assert row["ci95_half"] == pytest.approx(3.182446 * math.sqrt(4.75 / 3) / 2, rel=1e-6)
    one = summarize(make_df({k: v[:1] for k, v in make_final().items()})).set_index("metric")
    assert one.loc["task_error", "n"] == 1 and one.loc["task_error", "mean"] == 1.0
    assert math.isnan(one.loc["task_error", "sd"]) and math.isnan(one.loc["task_error", "ci95_low"])


def test_summarize_grouped():
    a = make_df(model="vo", params=Params(velocity_function="natlog"))
    b = make_df(model="fsm", params=Params(velocity_function="step"))
    s = summarize(pd.concat([a, b], ignore_index=True), by=["model", "velocity_function"])
    assert list(s.columns[:3]) == ["model", "velocity_function", "metric"]
    assert len(s) == 2 * len(METRICS)
    assert set(zip(s["model"], s["velocity_function"])) == {("vo", "natlog"), ("fsm", "step")}
    got = s[(s["model"] == "vo") & (s["metric"] == "completion_time_s")].iloc[0]
    assert got["mean"] == pytest.approx(np.mean([10.0, 2.5, 120.0, 10.5]))
    with pytest.raises(ValueError, match="nope"):
        summarize(a, by=["nope"])


def test_status_counts_include_zeros():
    c = status_counts(make_df())
    assert list(c.columns) == [*st.FINAL_STATUSES, "total"]
    row = c.iloc[0]
    assert row["ok"] == 2 and row["unresolved_deadlock"] == 1 and row["timeout"] == 1
    assert row["planning_failed"] == 0 and row["numerical_error"] == 0 and row["total"] == 4
    a, b = make_df(model="vo"), make_df(model="fsm")
    g = status_counts(pd.concat([a, b], ignore_index=True), by=["model"]).set_index("model")
    assert g.loc["fsm", "ok"] == 2 and g.loc["vo", "planning_failed"] == 0
    assert all(g[name].dtype == np.int64 for name in st.FINAL_STATUSES)


def test_format_summary_is_readable_text():
    df = make_df()
    text = format_summary(summarize(df, by=["model"]), status_counts(df, by=["model"]))
    assert isinstance(text, str)
    for word in ["completion_time_s", "task_error", "95% CI", "unresolved_deadlock", "vo"]:
        assert word in text


# ---- files ----------------------------------------------------------------------


def test_write_results_round_trip_and_no_temp_files(tmp_path):
    df = make_df(extra={"note": "x"})
    out = tmp_path / "a" / "b"
    paths = write_results(df, out)
    assert paths == {"parquet": out / "trials.parquet", "csv": out / "trials.csv"}
    assert sorted(p.name for p in out.iterdir()) == ["trials.csv", "trials.parquet"]
    pd.testing.assert_frame_equal(pd.read_parquet(paths["parquet"]), df)
    back = pd.read_csv(paths["csv"])
    assert list(back.columns) == list(df.columns)
    assert back["status"].tolist() == df["status"].astype(str).tolist()
    np.testing.assert_array_equal(back["task_error"], df["task_error"])
    # Overwriting works and still leaves no temporary files.
    write_results(df.iloc[:2], out)
    assert len(pd.read_parquet(out / "trials.parquet")) == 2
    assert sorted(p.name for p in out.iterdir()) == ["trials.csv", "trials.parquet"]


def test_written_files_get_the_ordinary_mode(tmp_path):
    import os

    umask = os.umask(0o022)
    try:
        paths = write_results(make_df(), tmp_path)
    finally:
        os.umask(umask)
    for path in paths.values():
        assert path.stat().st_mode & 0o777 == 0o644


def test_failed_write_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    df = make_df()
    write_results(df, tmp_path)
    before = (tmp_path / "trials.parquet").read_bytes()

    def broken(self, path, *a, **k):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", broken)
    with pytest.raises(OSError, match="disk full"):
        write_results(df.iloc[:1], tmp_path)
    assert (tmp_path / "trials.parquet").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trials.csv", "trials.parquet"]
