"""`bivo report`: sweep results -> a Markdown and an HTML report beside the thesis' numbers.

    bivo report RESULTS_DIR [--out DIR] [--title TITLE] [--resamples N] [--seed S]

reads every finished sweep cell under RESULTS_DIR (`sweeps.load_results`) and
writes into `--out` (default: a new directory `runs/reports/<UTC time>`, so that no
earlier report is overwritten unless asked). RESULTS_DIR without a finished
cell, or with one whose file is unreadable or fails its checksum, is refused
with an `error:` line naming it (exit status 2).

| file          | what                                                              |
|---------------|-------------------------------------------------------------------|
| `report.md`   | the report; figures referenced as the PNG files next to it        |
| `report.html` | the same, standalone: figures inline as base64 PNG                |
| `fig_*.png`   | the figures (matplotlib, Agg canvas; pyplot is never imported)    |

Sections appear when their data exists and say so when it does not:

| section                | rows it uses                                                        |
|------------------------|---------------------------------------------------------------------|
| Table 4.2.4            | pick_and_place, model vo, every parameter at its default except     |
|                        | velocity_function and reset_point                                   |
| Table 4.4.1            | pick_and_place, every parameter at its default, one group per model |
| Stress scenarios       | double_intersection (with `category`), common_goal, deadlock; the   |
|                        | thesis' deadlock rules                                              |
| Sensitivity            | pick_and_place, defaults except n_objects and collision_distance    |
| Volumetric mode        | MJX arms (`arm_model` mjx, docs/arms.md), every scenario at its     |
|                        | defaults, the shipped arms file, ports and sample period: point     |
|                        | prediction per model, VO's capsule against point prediction paired  |
| Deadlock resolution    | VO on pick_and_place and deadlock, defaults except the deadlock     |
|                        | rules (`RESOLUTION_FIELDS`), each setting paired with the thesis'   |
| Velocity functions     | none (docs/model.md §6 formulas, default parameters)                |
| 3D trace               | `trace.npz` (or `*trace*.npz`) in RESULTS_DIR, see `TRACE_KEYS`     |

"Defaults" are the scenario's (`bivo_jax.scenarios.SCENARIO_PARAMS` over `Params`). Every
section but the volumetric one uses the rows of point arms only.

Statistics (`bivo_jax.stats`): mean ± sd, percentile bootstrap 95 % CI of the
mean (seeded), and for paired comparisons the differences a − b on the same
(seed, trial) with a Wilcoxon signed-rank test and a paired t test. The
thesis' numbers are the one dict `THESIS_REFERENCE`.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import functools
import html
import math
import re
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from bivo_jax import stats
from bivo_jax.arms_config import ArmsConfig
from bivo_jax.io import atomic_write_text, check_output_dir
from bivo_jax.params import PRESETS, Params
from bivo_jax.scenarios import SCENARIO_PARAMS, SCENARIOS

# ---- the thesis' numbers (docs/model.md §9, §10; thesis tables 4.2.4, 4.3.2, 4.3.4, 4.3.6, 4.4.1) ----------
#
# (mean, ±) as printed, 20 trials each. The thesis never says whether ± is a
# standard deviation or a standard error; for the 0/1 unresolved-deadlock
# metric, 0.15 ± 0.09 fits a standard error (√(0.15·0.85/20) = 0.08) rather
# than an sd (0.36). None: the thesis gives no ± (its zeros) or "N/A".
THESIS_REFERENCE: dict[str, Any] = {
    "trials": 20,
    "table_4_2_4": {  # mean completion time (s) by (reset_point, velocity_function)
        ("first", "step"): (13.58, 0.41),
        ("first", "quadratic"): (11.20, 0.62),
        ("first", "natlog"): (10.52, 0.59),
        ("last", "step"): (13.31, 0.37),
        ("last", "quadratic"): (12.98, 0.51),
        ("last", "natlog"): (12.64, 0.48),
    },
    "table_4_4_1": {  # per model and metric
        "vo": {
            "completion_time_s": (10.52, 0.59),
            "velocity_adjustments": (2.8, 0.31),
            "unresolved_deadlocks": (0.15, 0.09),
            "collisions": (0.0, None),
            "task_error": (0.15, 0.09),
        },
        "independent": {
            "completion_time_s": (9.27, 0.79),
            "collisions": (3.2, 0.98),
            "task_error": (3.2, 0.98),
        },
        "hcsm": {
            "completion_time_s": (11.93, 0.72),
            "collisions": (0.95, 0.33),
            "task_error": (0.95, 0.33),
        },
    },
    "double_intersection": {  # table 4.3.2
        "completion_time_s": (5.69, 1.63),
        "collisions_detected": (1.15, 0.34),
        "velocity_adjustments": (0.9, 0.26),
        "emergency_stops": (0.15, 0.11),
        "collisions": (0.0, None),
    },
    "common_goal": {  # table 4.3.4
        "completion_time_s": (4.04, 0.81),
        "emergency_stops": (0.20, 0.08),
        "collisions": (0.0, None),
    },
    "deadlock": {  # table 4.3.6
        "completion_time_s": (3.25, 0.23),
        "unresolved_deadlocks": (0.20, 0.04),
    },
    # Stated in the text of 4.4.2: task error 95.31 % below Independent FSM, 84.21 % below HCSM.
    "task_error_reduction_vs": {"independent": 0.9531, "hcsm": 0.8421},
    # The thesis' chosen setting and its orderings (tables 4.2.4, 4.4.1).
    "velocity_order": ("natlog", "quadratic", "step"),
    "time_order": ("independent", "vo", "hcsm"),
    "collision_order": ("vo", "hcsm", "independent"),
}

MODEL_NAMES = {
    "vo": "VO framework",
    "independent": "Independent FSM",
    "fsm": "Independent FSM",
    "hcsm": "HCSM",
    "sequential": "Sequential",
}
MODEL_ORDER = ("vo", "independent", "fsm", "hcsm", "sequential")
VELOCITY_ORDER = ("step", "quadratic", "natlog")
RESET_ORDER = ("first", "last")
CATEGORY_ORDER = ("Successive", "Resolved", "Single", "None")

METRIC_LABELS = {
    "completion_time_s": "completion time (s)",
    "velocity_adjustments": "velocity adjustments",
    "adjustment_updates": "adjustment updates",
    "emergency_stops": "emergency stops",
    "path_recalculations": "path recalculations",
    "unresolved_deadlocks": "unresolved deadlocks",
    "collisions": "collisions",
    "collisions_arm_arm": "arm-arm collisions",
    "collisions_arm_env": "arm-environment collisions",
    "collisions_detected": "collisions detected",
    "task_error": "task error",
    "min_separation_m": "min separation (m)",
    "planning_time_s": "planning time (s)",
    "shaft_collisions": "shaft-shaft collisions",
    "shaft_env_collisions": "shaft-environment collisions",
    "min_shaft_separation_m": "min shaft separation (m)",
    "unreachable_samples": "unreachable samples",
    "missed_by_point": "share of trials missed by the point model",
}
# Columns the simulator may use for the "collisions detected" of table 4.3.2.
DETECTED_COLUMNS = ("collisions_detected", "detected_collisions", "predicted_collisions")

# What a trace file may hold (only `pos` is required).
TRACE_KEYS = {
    "pos": "(T, 2, 3) tool positions of arm 1 and arm 2, m",
    "t": "(T,) times, s (or tick indices)",
    "collision_points": "(K, 3) or (K, 2, 3) predicted collision points",
    "temp_box_center": "(3,) or (M, 3) centres of temporary deadlock volumes",
    "temp_box_half": "scalar, (M,) or (M, 3) half-extents of those volumes",
    "objects": "(N, 3) object positions",
    "bowl": "(3,) bowl position",
    "homes": "(2, 3) home positions",
    "estop": "(T, 2) bool: arm stopped by the safety rule",
}

PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(Params))
ARM_COLORS = ("tab:blue", "tab:green")
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")


# ---- a tiny document model, rendered twice ------------------------------------------------------


@dataclasses.dataclass
class Block:
    kind: str  # heading, para, bullets, table, figure
    text: str = ""
    level: int = 2
    items: tuple = ()
    table: pd.DataFrame | None = None
    path: Path | None = None


_INLINE = [
    (re.compile(r"`([^`]+)`"), r"<code>\1</code>"),
    (re.compile(r"\*\*([^*]+)\*\*"), r"<strong>\1</strong>"),
    (re.compile(r"(?<![\w*])_([^_]+)_(?![\w*])"), r"<em>\1</em>"),
]


def _inline_html(text: str) -> str:
    out = html.escape(text, quote=False)
    for pattern, repl in _INLINE:
        out = pattern.sub(repl, out)
    return out


def _md_cell(value: Any) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


class Document:
    """Headings, paragraphs, bullet lists, tables and figures; `markdown()` and `html()`."""

    def __init__(self, title: str):
        self.title = title
        self.blocks: list[Block] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.blocks.append(Block("heading", text=text, level=level))

    def para(self, text: str) -> None:
        self.blocks.append(Block("para", text=text))

    def bullets(self, items: Iterable[str]) -> None:
        items = tuple(items)
        if items:
            self.blocks.append(Block("bullets", items=items))

    def table(self, df: pd.DataFrame, caption: str = "") -> None:
        self.blocks.append(Block("table", text=caption, table=df.astype(str)))

    def figure(self, path: Path, caption: str) -> None:
        self.blocks.append(Block("figure", text=caption, path=Path(path)))

    def headings(self) -> list[str]:
        return [b.text for b in self.blocks if b.kind == "heading"]

    def markdown(self) -> str:
        lines = [f"# {self.title}", ""]
        for b in self.blocks:
            if b.kind == "heading":
                lines += ["#" * b.level + " " + b.text, ""]
            elif b.kind == "para":
                lines += [b.text, ""]
            elif b.kind == "bullets":
                lines += [f"- {item}" for item in b.items] + [""]
            elif b.kind == "table":
                df = b.table
                if b.text:
                    lines += [b.text, ""]
                lines.append("| " + " | ".join(_md_cell(c) for c in df.columns) + " |")
                lines.append("|" + "|".join("---" for _ in df.columns) + "|")
                for row in df.itertuples(index=False):
                    lines.append("| " + " | ".join(_md_cell(v) for v in row) + " |")
                lines.append("")
            elif b.kind == "figure":
                lines += [f"![{b.text}]({b.path.name})", "", f"*{b.text}*", ""]
        return "\n".join(lines).rstrip() + "\n"

    def html(self) -> str:
        parts = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{html.escape(self.title)}</title>",
            "<style>body{font-family:sans-serif;max-width:72em;margin:2em auto;padding:0 1em;line-height:1.45}"
            "table{border-collapse:collapse;margin:0.5em 0 1.2em;font-size:0.9em}"
            "th,td{border:1px solid #bbb;padding:0.25em 0.6em;text-align:left}th{background:#eee}"
            "figure{margin:1em 0}img{max-width:100%}figcaption{font-style:italic;color:#444}"
            "code{background:#f3f3f3;padding:0 0.2em}</style>",
            "</head><body>",
            f"<h1>{html.escape(self.title)}</h1>",
        ]
        for b in self.blocks:
            if b.kind == "heading":
                parts.append(f"<h{b.level}>{_inline_html(b.text)}</h{b.level}>")
            elif b.kind == "para":
                parts.append(f"<p>{_inline_html(b.text)}</p>")
            elif b.kind == "bullets":
                parts.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in b.items) + "</ul>")
            elif b.kind == "table":
                df = b.table
                if b.text:
                    parts.append(f"<p>{_inline_html(b.text)}</p>")
                head = "".join(f"<th>{_inline_html(str(c))}</th>" for c in df.columns)
                rows = "".join(
                    "<tr>" + "".join(f"<td>{_inline_html(str(v))}</td>" for v in row) + "</tr>"
                    for row in df.itertuples(index=False)
                )
                parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            elif b.kind == "figure":
                data = base64.b64encode(b.path.read_bytes()).decode("ascii")
                parts.append(
                    f'<figure><img alt="{html.escape(b.text)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{_inline_html(b.text)}</figcaption></figure>"
                )
        parts.append("</body></html>")
        return "\n".join(parts) + "\n"


# ---- numbers --------------------------------------------------------------------------------


def _digits(metric: str) -> int:
    if metric.endswith("_s"):
        return 2
    if metric.endswith("_m"):
        return 4
    return 3


def fmt(x: Any, metric: str = "") -> str:
    """A number for a table: fixed decimals by metric, '–' for NaN/None."""
    if x is None or (isinstance(x, (float, np.floating)) and not np.isfinite(x)):
        return "–"
    return f"{float(x):.{_digits(metric)}f}"


def fmt_mean_sd(mean: float, sd: float | None, metric: str = "") -> str:
    if sd is None or (isinstance(sd, float) and math.isnan(sd)):
        return fmt(mean, metric)
    return f"{fmt(mean, metric)} ± {fmt(sd, metric)}"


def fmt_ci(lo: float, hi: float, metric: str = "") -> str:
    if lo is None or not np.isfinite(lo):
        return "–"
    return f"[{fmt(lo, metric)}, {fmt(hi, metric)}]"


def fmt_thesis(ref: tuple[float, float | None] | None, metric: str = "") -> str:
    if ref is None:
        return "–"
    mean, pm = ref
    return fmt_mean_sd(mean, pm, metric)


def model_name(model: str) -> str:
    return MODEL_NAMES.get(str(model), str(model))


def _ordered(values: Iterable[Any], order: Sequence[Any]) -> list[Any]:
    values = list(dict.fromkeys(values))
    known = [v for v in order if v in values]
    return known + sorted((v for v in values if v not in order), key=str)


# ---- selecting rows -------------------------------------------------------------------------


def prepare(df: pd.DataFrame) -> pd.DataFrame:
    """Derived columns the report uses: `collisions` (arm-arm + arm-environment), `status` as str,
    `arm_model` "point" on the rows of point arms (which carry no such column: docs/arms.md)."""
    df = df.copy()
    df.attrs = {}  # pandas deep-copies attrs on every operation
    if "collisions_arm_arm" in df.columns or "collisions_arm_env" in df.columns:
        df["collisions"] = df.get("collisions_arm_arm", 0) + df.get("collisions_arm_env", 0)
    if "arm_model" in df.columns:
        df["arm_model"] = df["arm_model"].fillna("point").astype(str)
    if "status" in df.columns:
        df["status"] = df["status"].astype(str)
    if "scenario" not in df.columns and "scene" in df.columns:
        df["scenario"] = df["scene"]
    return df


def at_defaults(df: pd.DataFrame, vary: Sequence[str] = (), scenario: str = "pick_and_place") -> pd.Series:
    """Mask of rows whose every Params column not in `vary` holds its default for `scenario`
    (`SCENARIO_PARAMS` over the `Params` defaults)."""
    defaults = {**Params().to_dict(), **SCENARIO_PARAMS.get(scenario, {})}
    mask = pd.Series(True, index=df.index)
    for name in PARAM_FIELDS:
        if name in vary or name not in df.columns:
            continue
        value = defaults[name]
        col = df[name]
        if isinstance(value, (bool, str)):
            mask &= col.astype(str) == str(value)
        else:
            mask &= np.isclose(pd.to_numeric(col, errors="coerce").to_numpy(dtype=float), float(value),
                               rtol=1e-9, atol=0.0)
    return mask


def select(df: pd.DataFrame, scenario: str, *, models: Sequence[str] | None = None,
           vary: Sequence[str] = (), defaults_only: bool = True, arms: str = "point") -> pd.DataFrame:
    """Rows of `scenario` (and `models`), of the arm model `arms` ("point" or "mjx"), with every
    Params field not in `vary` at the scenario's default unless not `defaults_only`."""
    if df.empty or "scenario" not in df.columns:
        return df.iloc[0:0]
    mask = df["scenario"].astype(str) == scenario
    if models is not None and "model" in df.columns:
        mask &= df["model"].astype(str).isin(models)
    arm_model = df["arm_model"] if "arm_model" in df.columns else pd.Series("point", index=df.index)
    mask &= arm_model == arms
    if defaults_only:
        mask &= at_defaults(df, vary, scenario)
    return df.loc[mask]


# ---- the report context -----------------------------------------------------------------------


@dataclasses.dataclass
class Finding:
    """One thesis claim checked against our rows."""

    claim: str
    thesis: str
    ours: str
    agrees: bool | None  # None: cannot say (e.g. not significant)


@dataclasses.dataclass
class Context:
    df: pd.DataFrame
    out: Path
    doc: Document
    results_dir: Path
    cells: list[dict]
    sweeps: list[dict]
    n_resamples: int = stats.DEFAULT_RESAMPLES
    seed: int = 0
    findings: list[Finding] = dataclasses.field(default_factory=list)
    headline: dict[str, Any] = dataclasses.field(default_factory=dict)
    figures: list[Path] = dataclasses.field(default_factory=list)
    discussion: Path | None = None

    def describe(self, values) -> dict[str, float]:
        return stats.describe(values, n_resamples=self.n_resamples, seed=self.seed)

    def summary(self, df: pd.DataFrame, metrics: Sequence[str], by: Sequence[str]) -> pd.DataFrame:
        metrics = [m for m in metrics if m in df.columns]
        return stats.summarize_bootstrap(df, metrics, by, n_resamples=self.n_resamples, seed=self.seed)

    def paired(self, df, factor, pairs, metrics) -> pd.DataFrame:
        return stats.paired_table(df, factor, pairs, metrics, n_resamples=self.n_resamples, seed=self.seed)

    def save_figure(self, fig, name: str, caption: str) -> Path:
        path = self.out / name
        # Figures lay themselves out (constrained layout); "tight" cropping would draw them twice.
        fig.savefig(path, format="png", metadata={"Software": None})
        self.figures.append(path)
        self.doc.figure(path, caption)
        return path

    def missing(self, what: str, command: str) -> None:
        self.doc.para(f"_No results for {what} in `{self.results_dir}`: run `{command}`._")


def _figure(width: float, height: float, nrows: int = 1, ncols: int = 1, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _cell(summary: pd.DataFrame, metric: str, **keys) -> dict | None:
    mask = summary["metric"] == metric
    for k, v in keys.items():
        mask &= summary[k] == v
    rows = summary.loc[mask]
    return None if rows.empty else rows.iloc[0].to_dict()


def _status_table(df: pd.DataFrame, by: Sequence[str], rename: Mapping[str, Callable] | None = None) -> pd.DataFrame:
    from bivo_jax.results import status_counts

    counts = status_counts(df, by=list(by))
    for col, fn in (rename or {}).items():
        counts[col] = counts[col].map(fn)
    return counts


def _grouped_bars(ax, summary: pd.DataFrame, metric: str, x_col: str, x_order: Sequence, hue_col: str | None,
                  hue_order: Sequence, thesis: Callable[[Any, Any], float | None] | None = None,
                  label: Callable[[Any], str] = str) -> None:
    """Bars of the mean of `metric` per x (and hue) with bootstrap CI error bars; thesis as diamonds."""
    hues = list(hue_order) if hue_col else [None]
    width = 0.8 / len(hues)
    for j, hue in enumerate(hues):
        means, lo, hi, xs = [], [], [], []
        for i, x in enumerate(x_order):
            keys = {x_col: x} if hue_col is None else {x_col: x, hue_col: hue}
            row = _cell(summary, metric, **keys)
            if row is None:
                continue
            xs.append(i + (j - (len(hues) - 1) / 2) * width)
            means.append(row["mean"])
            lo.append(row["mean"] - row["ci_low"] if np.isfinite(row["ci_low"]) else 0.0)
            hi.append(row["ci_high"] - row["mean"] if np.isfinite(row["ci_high"]) else 0.0)
            ref = thesis(x, hue) if thesis else None
            if ref is not None:
                ax.plot(xs[-1], ref, marker="D", color="black", markersize=4, linestyle="none",
                        label="thesis" if (i == 0 and j == 0) else None)
        ax.bar(xs, means, width=width * 0.95, yerr=[lo, hi], capsize=2, color=PALETTE[j % len(PALETTE)],
               label=str(hue) if hue_col else None)
    ax.set_xticks(range(len(x_order)), [label(x) for x in x_order], rotation=20 if len(x_order) > 3 else 0)
    ax.set_title(METRIC_LABELS.get(metric, metric), fontsize=9)
    ax.tick_params(labelsize=8)


def _metric_columns(summary: pd.DataFrame, metrics: Sequence[str],
                    keys: Sequence[tuple[str, str, Sequence]]) -> pd.DataFrame:
    """One row per combination of the key levels, one "mean ± sd [CI]" column per metric."""
    import itertools

    rows = []
    for levels in itertools.product(*(k[2] for k in keys)):
        where = {k[1]: level for k, level in zip(keys, levels)}
        row = {k[0]: (k[3](level) if len(k) > 3 else level) for k, level in zip(keys, levels)}
        found = False
        for metric in metrics:
            s = _cell(summary, metric, **where)
            found |= s is not None
            row[METRIC_LABELS.get(metric, metric)] = (
                f"{fmt_mean_sd(s['mean'], s['sd'], metric)} {fmt_ci(s['ci_low'], s['ci_high'], metric)}" if s else "–")
        if found:
            rows.append(row)
    return pd.DataFrame(rows)


def _paired_display(table: pd.DataFrame, label: Callable[[Any], str] = str) -> pd.DataFrame:
    rows = []
    for r in table.to_dict("records"):
        m = r["metric"]
        rows.append({
            "a − b": f"{label(r['a'])} − {label(r['b'])}",
            "metric": METRIC_LABELS.get(m, m),
            "pairs": r["n_pairs"],
            "mean a": fmt(r["mean_a"], m),
            "mean b": fmt(r["mean_b"], m),
            "mean diff [95% CI]": f"{fmt(r['mean_diff'], m)} {fmt_ci(r['ci_low'], r['ci_high'], m)}",
            "median diff": fmt(r["median_diff"], m),
            "Wilcoxon z": fmt(r["wilcoxon_z"], "z"),
            "Wilcoxon p": stats.format_p(r["wilcoxon_p"]),
            "t-test p": stats.format_p(r["t_p"]),
            "d_z": fmt(r["cohens_dz"], "z"),
        })
    return pd.DataFrame(rows)


def _significant(paired: pd.DataFrame, a, b, metric: str, alpha: float = 0.05) -> bool | None:
    rows = paired.loc[(paired["metric"] == metric) & (((paired["a"] == a) & (paired["b"] == b))
                                                      | ((paired["a"] == b) & (paired["b"] == a)))]
    if rows.empty or not np.isfinite(rows.iloc[0]["wilcoxon_p"]):
        return None
    return bool(rows.iloc[0]["wilcoxon_p"] < alpha)


def _order_text(means: Mapping[Any, float], paired: pd.DataFrame | None, metric: str,
                label: Callable[[Any], str] = str) -> tuple[list, str]:
    """Levels sorted by mean, and 'a < b ≈ c' (≈ where the paired Wilcoxon p >= 0.05)."""
    order = sorted(means, key=lambda k: means[k])
    text = label(order[0]) if order else ""
    for prev, cur in zip(order, order[1:]):
        sig = _significant(paired, prev, cur, metric) if paired is not None and not paired.empty else None
        text += (" ≈ " if sig is False else " < ") + label(cur)
    return order, text


# ---- sections ---------------------------------------------------------------------------------


def section_overview(ctx: Context) -> None:
    df = ctx.df
    ctx.doc.heading("Results")
    if df.empty:
        ctx.doc.para(f"_No finished sweep cells under `{ctx.results_dir}`._ Run `bivo sweep sweeps/*.toml` first.")
        return
    finished = [c.get("finished_at") for c in ctx.cells if c.get("finished_at")]
    by = ["scenario", "model"]
    if "arm_model" in df.columns and (df["arm_model"] != "point").any():
        arms = df["arm_model"].where(df["arm_model"] == "point", df["arm_model"] + ", " + df["prediction"].astype(str)
                                     + " prediction")
        if "actuated" in df.columns:
            arms = arms.where(df["actuated"].ne(True), arms + ", actuated")
        df, by = df.assign(arms=arms), [*by, "arms"]
    scen = df.groupby(by, observed=True).size().reset_index(name="trials")
    ctx.doc.para(
        f"{len(df):,} trials from {len(ctx.cells)} finished cells under `{ctx.results_dir}` "
        f"(last cell finished {max(finished) if finished else 'unknown'}). Every completion time counts all "
        "trials: a trial that does not end `ok` reports the time it ended at (docs/model.md §8). `collisions` is "
        "arm-arm plus arm-environment collision episodes. ± is one standard deviation; CI is the 95 % "
        f"percentile bootstrap interval of the mean ({ctx.n_resamples} resamples, seed {ctx.seed}). The thesis "
        f"ran {THESIS_REFERENCE['trials']} trials per condition."
    )
    scen["model"] = scen["model"].map(model_name)
    ctx.doc.table(scen, "Trials per scenario and model:")


def section_table_4_2_4(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Table 4.2.4 — velocity function × velocity reset point")
    rows = select(ctx.df, "pick_and_place", models=["vo"], vary=("velocity_function", "reset_point"))
    if rows.empty:
        ctx.missing("table 4.2.4", "bivo sweep sweeps/table_4_2_4.toml")
        return
    rows = rows.assign(condition=rows["velocity_function"].astype(str) + "/" + rows["reset_point"].astype(str))
    metrics = ["completion_time_s", "velocity_adjustments", "emergency_stops", "path_recalculations",
               "unresolved_deadlocks", "collisions", "task_error"]
    summary = ctx.summary(rows, metrics, ["reset_point", "velocity_function"])
    ok = ctx.summary(rows.loc[rows["status"] == "ok"], ["completion_time_s"], ["reset_point", "velocity_function"])
    ref = THESIS_REFERENCE["table_4_2_4"]
    resets = _ordered(rows["reset_point"].unique(), RESET_ORDER)
    vfs = _ordered(rows["velocity_function"].unique(), VELOCITY_ORDER)
    table = []
    for reset in resets:
        for vf in vfs:
            s = _cell(summary, "completion_time_s", reset_point=reset, velocity_function=vf)
            if s is None:
                continue
            o = _cell(ok, "completion_time_s", reset_point=reset, velocity_function=vf)
            table.append({
                "reset point": reset,
                "velocity function": vf,
                "thesis (s)": fmt_thesis(ref.get((reset, vf)), "completion_time_s"),
                "ours (s)": fmt_mean_sd(s["mean"], s["sd"], "completion_time_s"),
                "ours 95% CI": fmt_ci(s["ci_low"], s["ci_high"], "completion_time_s"),
                "n": s["n"],
                "ours, ok trials only (s)": fmt_mean_sd(o["mean"], o["sd"], "completion_time_s") if o else "–",
                "ok": o["n"] if o else 0,
            })
    doc.table(pd.DataFrame(table), "Mean completion time per trial:")

    detail = _metric_columns(summary, [m for m in metrics if m != "completion_time_s"],
                             [("reset point", "reset_point", resets), ("velocity function", "velocity_function", vfs)])
    doc.table(detail, "The other metrics per trial, mean ± sd [95 % CI] (the thesis plots them in figs. "
                      "4.2.6–4.2.8, without numbers):")
    doc.table(_status_table(rows, ["reset_point", "velocity_function"]), "Final status counts:")

    pairs = []
    for reset in resets:
        for a, b in (("natlog", "quadratic"), ("natlog", "step"), ("quadratic", "step")):
            pairs.append((f"{a}/{reset}", f"{b}/{reset}"))
    pairs.append(("natlog/first", "natlog/last"))
    paired = ctx.paired(rows, "condition", pairs, ["completion_time_s", "emergency_stops", "task_error"])
    if not paired.empty:
        doc.table(_paired_display(paired), "Paired differences on the same trials (seed, trial index):")

    fig, axes = _figure(3.0 * min(4, len(metrics)), 2.6 * math.ceil(len(metrics) / 4), math.ceil(len(metrics) / 4),
                        min(4, len(metrics)))
    for ax, metric in zip(axes.flat, metrics):
        _grouped_bars(ax, summary, metric, "velocity_function", vfs, "reset_point", resets,
                      thesis=(lambda x, h: ref.get((h, x), (None,))[0]) if metric == "completion_time_s" else None)
    for ax in list(axes.flat)[len(metrics):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, title="reset point", title_fontsize=7)
    ctx.save_figure(fig, "fig_table_4_2_4_metrics.png",
                    "Metrics by velocity function and reset point, mean with 95 % bootstrap CI; diamonds: thesis "
                    "(figs. 4.2.6–4.2.8)")

    # Findings: the thesis' orderings and its choice.
    for reset in resets:
        means = {}
        for vf in vfs:
            s = _cell(summary, "completion_time_s", reset_point=reset, velocity_function=vf)
            if s is not None:
                means[f"{vf}/{reset}"] = s["mean"]
        if len(means) < 2:
            continue
        order, text = _order_text(means, paired, "completion_time_s", label=lambda c: c.split("/")[0])
        thesis_order = [f"{v}/{reset}" for v in THESIS_REFERENCE["velocity_order"] if f"{v}/{reset}" in means]
        ctx.findings.append(Finding(
            claim=f"completion time by velocity function, {reset} reset point",
            thesis=" < ".join(c.split("/")[0] for c in thesis_order),
            ours=text,
            agrees=order == thesis_order,
        ))
    a = _cell(summary, "completion_time_s", reset_point="first", velocity_function="natlog")
    b = _cell(summary, "completion_time_s", reset_point="last", velocity_function="natlog")
    if a and b:
        ctx.findings.append(Finding(
            claim="natlog: the first reset point is faster than the last",
            thesis="10.52 s < 12.64 s",
            ours=f"{fmt(a['mean'], 'completion_time_s')} s vs {fmt(b['mean'], 'completion_time_s')} s",
            agrees=a["mean"] < b["mean"],
        ))
        da = _cell(summary, "unresolved_deadlocks", reset_point="first", velocity_function="natlog")
        db = _cell(summary, "unresolved_deadlocks", reset_point="last", velocity_function="natlog")
        if da and db:
            ctx.findings.append(Finding(
                claim="natlog: the last reset point leaves more deadlocks unresolved (fig. 4.2.8: in 50 % of trials)",
                thesis="last > first (≈ 0.5 of trials with last)",
                ours=f"{fmt(db['mean'])} vs {fmt(da['mean'])} per trial",
                agrees=db["mean"] > da["mean"],
            ))


def section_table_4_4_1(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Table 4.4.1 — the VO framework against the comparison models")
    rows = select(ctx.df, "pick_and_place")
    if rows.empty or rows["model"].nunique() < 1:
        ctx.missing("table 4.4.1", "bivo sweep sweeps/table_4_4_1.toml")
        return
    models = _ordered(rows["model"].astype(str).unique(), MODEL_ORDER)
    metrics = ["completion_time_s", "velocity_adjustments", "emergency_stops", "path_recalculations",
               "unresolved_deadlocks", "collisions", "collisions_arm_arm", "collisions_arm_env", "task_error"]
    summary = ctx.summary(rows, metrics, ["model"])
    ref = THESIS_REFERENCE["table_4_4_1"]
    shown = ["completion_time_s", "velocity_adjustments", "unresolved_deadlocks", "collisions", "task_error"]
    table = []
    for metric in shown:
        for model in models:
            s = _cell(summary, metric, model=model)
            if s is None:
                continue
            table.append({
                "metric": METRIC_LABELS.get(metric, metric),
                "model": model_name(model),
                "thesis": fmt_thesis(ref.get(model, {}).get(metric), metric),
                "ours mean ± sd": fmt_mean_sd(s["mean"], s["sd"], metric),
                "ours 95% CI": fmt_ci(s["ci_low"], s["ci_high"], metric),
                "n": s["n"],
            })
    doc.table(pd.DataFrame(table), "Per trial (thesis: 20 trials; its “N/A” shown as –):")
    doc.table(_metric_columns(summary, [m for m in metrics if m not in shown],
                              [("model", "model", models, model_name)]),
              "The other metrics per trial, mean ± sd [95 % CI]:")
    doc.table(_status_table(rows, ["model"], {"model": model_name}), "Final status counts:")
    robust = _ok_only_views(rows, models)
    doc.table(robust, "A trial that ends early (an unresolved deadlock) pulls the all-trials mean down, so the "
                      "same metrics on the trials that ended `ok`, and medians over all trials:")

    pairs = [("vo", "independent"), ("vo", "hcsm"), ("vo", "sequential"), ("hcsm", "independent"),
             ("vo", "fsm"), ("hcsm", "fsm")]
    paired = ctx.paired(rows, "model", pairs, ["completion_time_s", "collisions", "task_error", "emergency_stops"])
    if not paired.empty:
        doc.table(_paired_display(paired, model_name),
                  "Paired differences between models on the same trials (same seed and trial index, so the same "
                  "objects and planned legs):")
    elif len(models) < 2:
        doc.para(f"_Only the {model_name(models[0])} in the results: no comparison. Run "
                 "`bivo sweep sweeps/table_4_4_1.toml` for the comparison models._")

    means = {m: _cell(summary, "completion_time_s", model=m)["mean"] for m in models}
    ind = "independent" if "independent" in models else ("fsm" if "fsm" in models else None)
    ratios = []
    for other, thesis_other in ((ind, "independent"), ("hcsm", "hcsm"), ("sequential", None)):
        if "vo" in means and other in means:
            thesis_ratio = (ref["vo"]["completion_time_s"][0] / ref[thesis_other]["completion_time_s"][0]
                            if thesis_other else None)
            ratios.append({"ratio": f"VO / {model_name(other)} completion time",
                           "thesis": fmt(thesis_ratio), "ours": fmt(means["vo"] / means[other])})
            ctx.headline[f"time_ratio_{thesis_other or other}"] = means["vo"] / means[other]
    vo_ok = _ok_keys(rows, "vo")
    for other, thesis_other in ((ind, "independent"), ("hcsm", "hcsm")):
        if "vo" in means and other in means and vo_ok:
            a, b = _mean_on(rows, "vo", vo_ok), _mean_on(rows, other, vo_ok)
            thesis_ratio = ref["vo"]["completion_time_s"][0] / ref[thesis_other]["completion_time_s"][0]
            ratios.append({"ratio": f"VO / {model_name(other)} completion time, on the {len(vo_ok)} trials VO ended ok",
                           "thesis": fmt(thesis_ratio), "ours": fmt(a / b)})
            ctx.headline[f"time_ratio_ok_{thesis_other}"] = a / b
    for other in (ind, "hcsm"):
        te_vo, te_o = _cell(summary, "task_error", model="vo"), _cell(summary, "task_error", model=other)
        if te_vo and te_o and te_o["mean"] > 0:
            key = "independent" if other == ind else other
            ratios.append({"ratio": f"task error reduction of VO vs {model_name(other)}",
                           "thesis": f"{100 * THESIS_REFERENCE['task_error_reduction_vs'][key]:.2f} %",
                           "ours": f"{100 * (1 - te_vo['mean'] / te_o['mean']):.2f} %"})
    if ratios:
        doc.table(pd.DataFrame(ratios), "Ratios (the shape a reproduction must show, docs/model.md §10):")

    bar_metrics = ["completion_time_s", "velocity_adjustments", "emergency_stops", "unresolved_deadlocks",
                   "collisions", "task_error"]
    fig, axes = _figure(12, 5.2, 2, 3)
    for ax, metric in zip(axes.flat, bar_metrics):
        _grouped_bars(ax, summary, metric, "model", models, None, (),
                      thesis=lambda x, h, m=metric: (ref.get(x, {}).get(m) or (None,))[0], label=model_name)
    axes.flat[0].legend(fontsize=7)
    ctx.save_figure(fig, "fig_table_4_4_1_metrics.png",
                    "Metrics per model, mean with 95 % bootstrap CI; diamonds: thesis table 4.4.1")

    fig, axes = _figure(7.5, 3.6)
    ax = axes[0, 0]
    data = [rows.loc[rows["model"] == m, "completion_time_s"].dropna().to_numpy() for m in models]
    keep = [i for i, d in enumerate(data) if d.size]
    if keep:
        ax.violinplot([data[i] for i in keep], positions=keep, showmedians=True, widths=0.8)
        for i in keep:
            r = ref.get(models[i], {}).get("completion_time_s")
            if r:
                ax.errorbar(i + 0.3, r[0], yerr=r[1], fmt="D", color="black", markersize=4, capsize=3,
                            label="thesis mean ± as printed" if i == keep[0] else None)
        ax.set_xticks(range(len(models)), [model_name(m) for m in models])
        ax.set_ylabel("completion time (s)")
        ax.legend(fontsize=7)
    ctx.save_figure(fig, "fig_completion_time_by_model.png",
                    "Distribution of completion time per model (all trials; median marked)")

    # Findings and headline.
    collisions = {m: _cell(summary, "collisions", model=m)["mean"] for m in models}
    task_error = {m: _cell(summary, "task_error", model=m)["mean"] for m in models}
    n_vo = _cell(summary, "collisions", model="vo")
    ctx.headline.update(models=models, time=means, collisions=collisions, task_error=task_error)
    if n_vo:
        vo_rows = rows.loc[rows["model"] == "vo"]
        hit = int((vo_rows["collisions"] > 0).sum())
        ctx.findings.append(Finding(
            claim="the VO framework has no collisions (table 4.4.1)",
            thesis="0",
            ours=f"{fmt(n_vo['mean'])} per trial; {hit} of {len(vo_rows)} trials with a collision",
            agrees=hit == 0,
        ))
    trio = [m for m in ("independent" if ind == "independent" else ind, "vo", "hcsm") if m in means]
    if len(trio) == 3:
        order, text = _order_text({m: means[m] for m in trio}, paired, "completion_time_s", model_name)
        ctx.findings.append(Finding(
            claim="completion time: Independent FSM < VO < HCSM",
            thesis="9.27 < 10.52 < 11.93 s", ours=text, agrees=order == trio))
        order, text = _order_text({m: collisions[m] for m in trio}, paired, "collisions", model_name)
        expect = ["vo", "hcsm", trio[0]]
        ctx.findings.append(Finding(
            claim="collisions: VO < HCSM < Independent FSM",
            thesis="0 < 0.95 < 3.2", ours=text, agrees=order == expect))
        order, text = _order_text({m: task_error[m] for m in trio}, paired, "task_error", model_name)
        ctx.findings.append(Finding(
            claim="task error: VO < HCSM < Independent FSM",
            thesis="0.15 < 0.95 < 3.2", ours=text, agrees=order == expect))


def _ok_keys(rows: pd.DataFrame, model: str) -> set:
    r = rows[(rows["model"].astype(str) == model) & (rows["status"].astype(str) == "ok")]
    return set(zip(r["seed"].astype(int), r["trial"].astype(int)))


def _mean_on(rows: pd.DataFrame, model: str, keys: set, metric: str = "completion_time_s") -> float:
    r = rows[rows["model"].astype(str) == model]
    mask = [k in keys for k in zip(r["seed"].astype(int), r["trial"].astype(int))]
    return float(r.loc[mask, metric].mean())


def _ok_only_views(rows: pd.DataFrame, models: Sequence[str]) -> pd.DataFrame:
    out = []
    for model in models:
        r = rows[rows["model"].astype(str) == model]
        ok = r[r["status"].astype(str) == "ok"]
        t_ok = ok["completion_time_s"]
        out.append({
            "model": model_name(model),
            "ok trials": len(ok),
            "completion time, ok trials (s)": fmt_mean_sd(t_ok.mean(), t_ok.std(), "completion_time_s") if len(ok) else "–",
            "velocity adjustments, ok trials": fmt_mean_sd(ok["velocity_adjustments"].mean(),
                                                           ok["velocity_adjustments"].std(), "velocity_adjustments")
            if len(ok) else "–",
            "median completion time (s)": fmt(r["completion_time_s"].median(), "completion_time_s"),
            "median velocity adjustments": fmt(r["velocity_adjustments"].median(), "velocity_adjustments"),
        })
    return pd.DataFrame(out)


def section_stress(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Stress scenarios (thesis 4.3)")
    detected = next((c for c in DETECTED_COLUMNS if c in ctx.df.columns), None)
    specs = [
        ("double_intersection", "Table 4.3.2 — double intersection",
         ["completion_time_s", detected, "velocity_adjustments", "emergency_stops", "collisions",
          "unresolved_deadlocks"], "sweeps/double_intersection.toml"),
        ("common_goal", "Table 4.3.4 — common goal location",
         ["completion_time_s", "emergency_stops", "velocity_adjustments", "collisions", "unresolved_deadlocks"],
         "sweeps/common_goal.toml"),
        ("deadlock", "Table 4.3.6 — deadlock resolution",
         ["completion_time_s", "unresolved_deadlocks", "path_recalculations", "emergency_stops", "collisions"],
         "sweeps/deadlock.toml"),
    ]
    for scenario, title, metrics, toml in specs:
        doc.heading(title, 3)
        rows = select(ctx.df, scenario, models=["vo"], defaults_only=False)
        # the thesis' deadlock rules only: the other settings have a section of their own
        rows = rows.loc[at_defaults(rows, [f for f in PARAM_FIELDS if f not in RESOLUTION_FIELDS], scenario)]
        if rows.empty:
            ctx.missing(title.split(" — ")[0].lower(), f"bivo sweep {toml}")
            continue
        metrics = [m for m in metrics if m and m in rows.columns]
        by = ["cell_id"] if rows["cell_id"].nunique() > 1 else []
        summary = ctx.summary(rows, metrics, by)
        ref = THESIS_REFERENCE[scenario]
        table = []
        for r in summary.to_dict("records"):
            m = r["metric"]
            key = "collisions_detected" if m == detected else m
            table.append({**({"cell": r["cell_id"]} if by else {}),
                          "metric": METRIC_LABELS.get(m, m),
                          "thesis": fmt_thesis(ref.get(key), m),
                          "ours mean ± sd": fmt_mean_sd(r["mean"], r["sd"], m),
                          "ours 95% CI": fmt_ci(r["ci_low"], r["ci_high"], m), "n": r["n"]})
        doc.table(pd.DataFrame(table))
        if scenario == "double_intersection" and detected is None:
            doc.para("_The rows carry no count of detected collisions (" + ", ".join(DETECTED_COLUMNS)
                     + "): that thesis column is not reproduced._")
        doc.table(_status_table(rows, by), "Final status counts:")
        coll = _cell(summary, "collisions") if not by else None
        if coll is not None and "collisions" in ref:
            hit = int((rows["collisions"] > 0).sum())
            ctx.findings.append(Finding(
                claim=f"{scenario.replace('_', ' ')}: no collisions", thesis="0",
                ours=f"{fmt(coll['mean'])} per trial; {hit} of {len(rows)} trials with a collision",
                agrees=hit == 0))
        if scenario == "deadlock" and not by:
            u = _cell(summary, "unresolved_deadlocks")
            if u is not None:
                ctx.findings.append(Finding(
                    claim="deadlock scenario: unresolved deadlocks per trial", thesis="0.20",
                    ours=fmt(u["mean"]), agrees=None))
        if scenario == "double_intersection" and "category" in rows.columns:
            _double_intersection_categories(ctx, rows)


def _double_intersection_categories(ctx: Context, rows: pd.DataFrame) -> None:
    rows = rows.assign(category=rows["category"].astype(str))
    cats = _ordered(rows["category"].unique(), CATEGORY_ORDER)
    summary = ctx.summary(rows, ["completion_time_s", "velocity_adjustments", "emergency_stops"], ["category"])
    table = []
    for c in _ordered([*CATEGORY_ORDER, *cats], CATEGORY_ORDER):  # the thesis' four, even when empty
        t = _cell(summary, "completion_time_s", category=c)
        v = _cell(summary, "velocity_adjustments", category=c)
        n = t["n"] if t else 0
        table.append({"category": c, "trials": n, "share": f"{100 * n / len(rows):.1f} %",
                      "completion time (s)": fmt_mean_sd(t["mean"], t["sd"], "completion_time_s") if t else "–",
                      "95% CI": fmt_ci(t["ci_low"], t["ci_high"], "completion_time_s") if t else "–",
                      "velocity adjustments": fmt(v["mean"]) if v else "–"})
    ctx.doc.table(pd.DataFrame(table), "Per category (fig. 4.3.4; the thesis gives this only as a chart):")
    fig, axes = _figure(5.5, 3.2)
    _grouped_bars(axes[0, 0], summary, "completion_time_s", "category", cats, None, ())
    for i, c in enumerate(cats):
        n = _cell(summary, "completion_time_s", category=c)["n"]
        axes[0, 0].annotate(f"n={n}", (i, 0), xytext=(0, 3), textcoords="offset points", ha="center", fontsize=7,
                            color="white")
    ctx.save_figure(fig, "fig_double_intersection_categories.png",
                    "Double intersection: completion time per category, mean with 95 % bootstrap CI (fig. 4.3.4)")


def section_sensitivity(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Sensitivity — objects per trial and collision distance")
    rows = select(ctx.df, "pick_and_place", vary=("n_objects", "collision_distance"))
    varying = [c for c in ("n_objects", "collision_distance") if c in rows.columns and rows[c].nunique() > 1]
    if rows.empty or not varying:
        ctx.missing("the sensitivity sweep (more than one n_objects or collision_distance)",
                    "bivo sweep sweeps/sensitivity.toml")
        return
    models = _ordered(rows["model"].astype(str).unique(), MODEL_ORDER)
    by = ["model", "n_objects", "collision_distance"]
    metrics = ["completion_time_s", "collisions", "task_error", "unresolved_deadlocks", "emergency_stops"]
    summary = ctx.summary(rows, metrics, by)
    doc.para(
        "The thesis' text says two objects per trial, its code six (docs/model.md §1); it never defines when two point "
        "arms collide (docs/model.md §2). `collision_distance` changes only what is counted, not how the arms move."
    )
    cds = sorted(rows["collision_distance"].unique())
    objs = sorted(rows["n_objects"].unique())
    table = []
    for model in models:
        for n_obj in objs:
            for cd in cds:
                line = {"model": model_name(model), "objects": int(n_obj), "collision distance (m)": f"{cd:.3f}"}
                found = False
                for metric in ("completion_time_s", "collisions", "task_error", "unresolved_deadlocks"):
                    s = _cell(summary, metric, model=model, n_objects=n_obj, collision_distance=cd)
                    found |= s is not None
                    line[METRIC_LABELS[metric]] = (
                        f"{fmt(s['mean'], metric)} {fmt_ci(s['ci_low'], s['ci_high'], metric)}" if s else "–")
                    line["n"] = max(line.get("n", 0), s["n"] if s else 0)
                line["n"] = line.pop("n", 0)  # last column
                if found:
                    table.append(line)
    doc.table(pd.DataFrame(table), "Mean [95 % bootstrap CI] per trial:")

    fig, axes = _figure(11, 3.4, 1, 3)
    for panel, (metric, xcol, xs, line_col, lines) in enumerate((
            ("collisions", "collision_distance", cds, "n_objects", objs),
            ("task_error", "collision_distance", cds, "n_objects", objs),
            ("completion_time_s", "n_objects", objs, "collision_distance",
             [c for c in cds if np.isclose(c, Params().collision_distance)] or cds[:1]))):
        ax = axes[0, panel]
        for i, model in enumerate(models):
            for j, lv in enumerate(lines):
                pts = [(_cell(summary, metric, model=model, **{xcol: x, line_col: lv}), x) for x in xs]
                pts = [(s, x) for s, x in pts if s is not None]
                if not pts:
                    continue
                x = [p[1] for p in pts]
                y = [p[0]["mean"] for p in pts]
                err = [[p[0]["mean"] - p[0]["ci_low"] for p in pts], [p[0]["ci_high"] - p[0]["mean"] for p in pts]]
                ax.errorbar(x, y, yerr=err, marker="o", markersize=3, capsize=2, color=PALETTE[i % len(PALETTE)],
                            linestyle=("-", "--", ":", "-.")[j % 4],
                            label=f"{model_name(model)}, {line_col.replace('_', ' ')} {lv:g}")
        ax.set_xticks(xs, [f"{x:g}" for x in xs])
        ax.set_xlabel(xcol.replace("_", " ") + (" (m)" if xcol == "collision_distance" else ""))
        ax.set_title(METRIC_LABELS[metric], fontsize=9)
        ax.tick_params(labelsize=8)
    axes[0, 0].legend(fontsize=6)
    ctx.save_figure(fig, "fig_sensitivity.png",
                    "Sensitivity to collision distance and objects per trial, mean with 95 % bootstrap CI")

VOLUMETRIC_SWEEPS = "sweeps/volumetric.toml sweeps/volumetric_stress.toml sweeps/volumetric_capsule.toml"
# What the paired capsule-vs-point comparison shows, per scenario.
CAPSULE_METRICS = ("completion_time_s", "shaft_collisions", "unresolved_deadlocks", "collisions_arm_arm",
                   "emergency_stops")


def _scenario_name(scenario: str) -> str:
    return str(scenario).replace("_", " ")


def volumetric_rows(df: pd.DataFrame) -> pd.DataFrame:
    """Rows of kinematic MJX arms (not `actuated`), each scenario at its defaults, with the shipped arms
    file, its ports and the default sample period (so that the cells of `VOLUMETRIC_SWEEPS` pair trial
    by trial), and
    `missed_by_point` (1 where the shafts collided and the tips did not) and `missed_episodes`
    (those trials' shaft-shaft episodes, 0 elsewhere)."""
    if df.empty or "scenario" not in df.columns:
        return df.iloc[0:0]
    parts = [select(df, s, arms="mjx") for s in _ordered(df["scenario"].astype(str).unique(), SCENARIOS)]
    rows = pd.concat(parts)
    if rows.empty:
        return rows
    shipped = ArmsConfig(model="mjx").columns()
    kinematic = rows["actuated"].ne(True) if "actuated" in rows.columns else True
    rows = rows.loc[(pd.to_numeric(rows["sample_every"]) == shipped["sample_every"])
                    & (rows["arms_file"].astype(str) == shipped["arms_file"])
                    & (rows["arms_ports"].astype(str) == shipped["arms_ports"]) & kinematic]
    missed = (rows["shaft_collisions"] > 0) & (rows["collisions_arm_arm"] == 0)
    return rows.assign(prediction=rows["prediction"].astype(str), missed_by_point=missed.astype(np.int64),
                       missed_episodes=rows["shaft_collisions"].where(missed, 0))


def _mean_ci(s: Mapping | None, metric: str) -> str:
    return f"{fmt(s['mean'], metric)} {fmt_ci(s['ci_low'], s['ci_high'], metric)}" if s else "–"


def _share(count: int, n: int) -> str:
    return f"{count} ({100 * count / n:.1f} %)" if n else "–"


def section_volumetric(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Volumetric mode — instrument shafts (docs/arms.md)")
    rows = volumetric_rows(ctx.df)
    if rows.empty:
        ctx.missing("the volumetric mode (MJX arms)", f"bivo sweep {VOLUMETRIC_SWEEPS}")
        return
    scenarios = _ordered(rows["scenario"].astype(str).unique(), SCENARIOS)
    doc.para(
        "Each arm is an 8 mm instrument shaft through its port (remote centre of motion), measured in MuJoCo MJX "
        f"every {ArmsConfig(model='mjx').sample_every} ticks beside the tips. Under point prediction the rules see "
        "the tips, so the arms move exactly as point arms do and MJX only measures: a shaft-shaft collision is an "
        "episode of the two capsules touching, a tip collision one of the tips closer than `collision_distance` "
        "(docs/model.md §8). A trial is **missed by the point model** when its shafts collided and its tips did "
        "not. Under capsule prediction the VO framework's prediction, e-stop, hold and deadlock timer see the "
        "distance between the shafts' axes inside the ports instead of the tips'."
    )
    point = rows.loc[rows["prediction"] == "point"]
    models = _ordered(point["model"].astype(str).unique(), MODEL_ORDER)
    per_model = _missed_by_point(ctx, point, scenarios, models)
    capsule = _capsule_cost(ctx, rows.loc[rows["model"].astype(str) == "vo"], scenarios)
    panels = ([("shaft_collisions", per_model), ("missed_by_point", per_model)] if per_model is not None else []) \
        + ([("completion_time_s", capsule)] if capsule is not None else [])
    if not panels:
        return
    fig, axes = _figure(4.2 * len(panels), 3.4, 1, len(panels))
    for i, (ax, (metric, summary)) in enumerate(zip(axes.flat, panels)):
        present = [s for s in scenarios if s in set(summary["scenario"])]
        if metric == "completion_time_s":
            _grouped_bars(ax, summary, metric, "scenario", present, "prediction", ["point", "capsule"],
                          label=_scenario_name)
            ax.legend(fontsize=7, title="VO, prediction", title_fontsize=7)
        else:
            _grouped_bars(ax, summary.assign(model=summary["model"].map(model_name)), metric, "scenario", present,
                          "model", [model_name(m) for m in models], label=_scenario_name)
            if i == 0:
                ax.legend(fontsize=7)
    ctx.save_figure(fig, "fig_volumetric.png",
                    "Volumetric mode, mean with 95 % bootstrap CI: shaft-shaft collision episodes and the share of "
                    "trials the point model misses (point prediction, per model), and the VO framework's "
                    "completion time under point and capsule prediction")


def _missed_by_point(ctx: Context, point: pd.DataFrame, scenarios: Sequence[str],
                     models: Sequence[str]) -> pd.DataFrame | None:
    """The tables of what the point model misses, per scenario and model (point prediction); their summary."""
    if point.empty:
        ctx.missing("the volumetric mode under point prediction",
                    "bivo sweep sweeps/volumetric.toml sweeps/volumetric_stress.toml")
        return None
    metrics = ["shaft_collisions", "collisions_arm_arm", "missed_by_point", "min_shaft_separation_m",
               "shaft_env_collisions", "collisions_arm_env"]
    summary = ctx.summary(point, metrics, ["scenario", "model"])
    between, environment = [], []
    for scenario in scenarios:
        for model in models:
            r = point.loc[(point["scenario"] == scenario) & (point["model"].astype(str) == model)]
            if r.empty:
                continue
            n, cell = len(r), functools.partial(_cell, summary, scenario=scenario, model=model)
            keys = {"scenario": _scenario_name(scenario), "model": model_name(model), "trials": n}
            sep = cell("min_shaft_separation_m")
            between.append({
                **keys,
                "shaft-shaft episodes per trial": _mean_ci(cell("shaft_collisions"), "shaft_collisions"),
                "trials with one": _share(int((r["shaft_collisions"] > 0).sum()), n),
                "tip (arm-arm) collisions per trial": _mean_ci(cell("collisions_arm_arm"), "collisions_arm_arm"),
                "missed: trials": _share(int(r["missed_by_point"].sum()), n),
                "missed: episodes": int(r["missed_episodes"].sum()),
                "min shaft separation (m), mean [CI]": _mean_ci(sep, "min_shaft_separation_m"),
                "smallest (m)": fmt(sep["min"], "min_shaft_separation_m"),
            })
            environment.append({
                **keys,
                "shaft-environment episodes per trial": _mean_ci(cell("shaft_env_collisions"), "shaft_env_collisions"),
                "trials with one": _share(int((r["shaft_env_collisions"] > 0).sum()), n),
                "tip-environment collisions per trial": _mean_ci(cell("collisions_arm_env"), "collisions_arm_env"),
                "trials with unreachable samples": _share(int((r["unreachable_samples"] > 0).sum()), n),
            })
    ctx.doc.table(pd.DataFrame(between),
                  "Between the arms, point prediction: mean [95 % bootstrap CI] per trial; missed: the trials with a "
                  "shaft-shaft collision and no tip collision, and the shaft-shaft episodes in them (a negative "
                  "separation is an overlap):")
    ctx.doc.table(pd.DataFrame(environment),
                  "With the environment (table, bowl), point prediction. A sample with a tip outside its arm's joint "
                  "ranges is still taken (docs/arms.md): where many trials have one, the shafts measured there are "
                  "not the shipped arms':")
    return summary


def _capsule_cost(ctx: Context, vo: pd.DataFrame, scenarios: Sequence[str]) -> pd.DataFrame | None:
    """The VO framework's capsule against point prediction, paired per scenario; the completion-time summary
    per scenario and prediction (None where there is nothing to pair)."""
    doc = ctx.doc
    if not (vo["prediction"] == "capsule").any():
        ctx.missing("VO with capsule prediction", "bivo sweep sweeps/volumetric_capsule.toml")
        return None
    if not (vo["prediction"] == "point").any():
        ctx.missing("VO with point prediction, the capsule comparison's other side",
                    "bivo sweep sweeps/volumetric.toml sweeps/volumetric_stress.toml")
        return None
    paired = pd.concat([ctx.paired(vo.loc[vo["scenario"] == s], "prediction", [("capsule", "point")],
                                   CAPSULE_METRICS).assign(scenario=s) for s in scenarios], ignore_index=True)
    paired = paired.loc[paired["n_pairs"] > 0].reset_index(drop=True)
    if paired.empty:
        doc.para("_VO's capsule and point prediction rows share no trial (seed, trial index) of one scenario: "
                 "nothing to pair._")
        return None
    display = _paired_display(paired)
    display.insert(0, "scenario", paired["scenario"].map(_scenario_name))
    ratios, ok_ratios = [], []
    for r in paired.loc[paired["metric"] == "completion_time_s"].to_dict("records"):
        ratios.append(f"{_scenario_name(r['scenario'])} {r['mean_a'] / r['mean_b']:.3f}×")
        by_prediction = vo.loc[vo["scenario"] == r["scenario"]].assign(model=lambda d: d["prediction"])
        ok = _ok_keys(by_prediction, "capsule") & _ok_keys(by_prediction, "point")
        if ok:
            ok_ratios.append(f"{_scenario_name(r['scenario'])} "
                             f"{_mean_on(by_prediction, 'capsule', ok) / _mean_on(by_prediction, 'point', ok):.3f}× "
                             f"({len(ok)} trials)")
    doc.para("What capsule prediction costs the VO framework: its mean completion time over point prediction's on "
             "the same trials, " + ", ".join(ratios) + ". A trial that does not end `ok` counts the time it "
             "ended at (a timeout: `max_time`; an unresolved deadlock: early)"
             + ("; on the trials both predictions ended `ok`: " + ", ".join(ok_ratios) if ok_ratios else "")
             + ".")
    doc.table(display, "VO framework, capsule − point prediction, paired on the same trials (seed, trial index: "
                       "the same objects and planned legs):")
    status = _status_table(vo, ["scenario", "prediction"])
    status = status.sort_values("scenario", key=lambda col: col.map(scenarios.index), kind="stable")
    doc.table(status.assign(scenario=status["scenario"].map(_scenario_name)),
              "VO framework, final status counts by prediction:")
    return ctx.summary(vo, ["completion_time_s"], ["scenario", "prediction"])


# ---- beyond the thesis: deadlock resolution and hysteresis (docs/model.md §6.1, §6.11, §6.13) ----------

# The parameters the resolution section compares; every other one at the scenario's default.
RESOLUTION_FIELDS = ("deadlock_resolution", "slow_hysteresis", "deadlock_escape", "deadlock_shape", "deadlock_box")
RESOLUTION_SWEEPS = ("sweeps/deadlock_resolution.toml sweeps/deadlock_resolution_scenario.toml "
                     "sweeps/deadlock_sphere.toml sweeps/recommended.toml")
RESOLUTION_SCENARIOS = ("pick_and_place", "deadlock")
# issue 36's targets for the recommended configuration, per scenario: unresolved deadlocks per trial
RESOLUTION_TARGETS = {"pick_and_place": 0.01, "deadlock": 0.05}
RECOMMENDED = "recommended"


def resolution_setting(values: Mapping[str, Any], scenario: str) -> str:
    """A short name of one combination of `RESOLUTION_FIELDS`: "thesis", "defer + hysteresis",
    "thesis + sphere δc + retreat_up", ..., or "recommended" (`PRESETS["recommended"]`)."""
    defaults = {**Params().to_dict(), **SCENARIO_PARAMS.get(scenario, {})}
    changed = {k: values[k] for k in RESOLUTION_FIELDS if values[k] != defaults[k]}
    if changed == {k: v for k, v in PRESETS[RECOMMENDED].items() if v != defaults[k]}:
        return RECOMMENDED
    parts = [str(values["deadlock_resolution"])]
    if values["deadlock_shape"] == "sphere":
        parts.append("sphere δc" if values["deadlock_box"] == values["detection_range"]
                     else f"sphere {values['deadlock_box']:g} m")
    elif "deadlock_box" in changed:
        parts.append(f"box {values['deadlock_box']:g} m")
    if "deadlock_escape" in changed:
        parts.append(str(values["deadlock_escape"]))
    if "slow_hysteresis" in changed:
        parts.append("hysteresis")
    return " + ".join(parts)


def resolution_rows(df: pd.DataFrame) -> pd.DataFrame:
    """VO rows of point arms in the default scene and the deadlock scenario, every parameter at
    the scenario's default but `RESOLUTION_FIELDS`, with a `setting` column (`resolution_setting`)."""
    parts = []
    for scenario in RESOLUTION_SCENARIOS:
        rows = select(df, scenario, models=["vo"], vary=RESOLUTION_FIELDS)
        if rows.empty:
            continue
        keys = list(RESOLUTION_FIELDS) + ["detection_range"]
        combos = rows[keys].drop_duplicates()
        names = {tuple(c[k] for k in keys): resolution_setting(c, scenario) for c in combos.to_dict("records")}
        parts.append(rows.assign(setting=[names[k] for k in zip(*(rows[k] for k in keys))]))
    return pd.concat(parts) if parts else df.iloc[0:0]


def _setting_order(settings: Iterable[str]) -> list[str]:
    """thesis first, the recommended configuration last, the rest by name."""
    settings = set(settings)
    middle = sorted(settings - {"thesis", RECOMMENDED})
    return [s for s in ["thesis", *middle, RECOMMENDED] if s in settings]


def _resolution_targets(scenario: str, rows: pd.DataFrame, time_ratio: float | None) -> dict[str, str]:
    """One scenario's row of the recommended configuration's targets: unresolved deadlocks per
    trial (`RESOLUTION_TARGETS`), no arm-arm collision, a mean of velocity adjustments within twice
    their median, and the completion time on the trials both it and the thesis' rules end `ok`
    within 5 % of the thesis'."""
    def mark(ok: bool | None) -> str:
        return "–" if ok is None else ("✓" if ok else "✗")

    unresolved, hits = rows["unresolved_deadlocks"].mean(), int(rows["collisions_arm_arm"].sum())
    mean, median = rows["velocity_adjustments"].mean(), rows["velocity_adjustments"].median()
    return {
        "scenario": _scenario_name(scenario),
        "unresolved deadlocks per trial (target)": f"{unresolved:.4f} (≤ {RESOLUTION_TARGETS[scenario]}) "
                                                   f"{mark(unresolved <= RESOLUTION_TARGETS[scenario])}",
        "arm-arm collisions (0)": f"{hits} {mark(hits == 0)}",
        "velocity adjustments: mean, median (mean ≤ 2 median)": f"{mean:.2f}, {median:g} "
                                                                f"{mark(mean <= 2 * median if median > 0 else None)}",
        "completion time ÷ thesis', both ok (≤ 1.05)": "–" if time_ratio is None
        else f"{time_ratio:.3f} {mark(time_ratio <= 1.05)}",
    }


def section_resolution(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Beyond the thesis — deadlock resolution and slow-arm hysteresis (docs/model.md §6.11, §6.13)")
    rows = resolution_rows(ctx.df)
    if rows.empty or rows["setting"].nunique() < 2 or "thesis" not in set(rows["setting"]):
        ctx.missing("the deadlock resolution strategies beside the thesis' rules", f"bivo sweep {RESOLUTION_SWEEPS}")
        return
    doc.para(
        "The thesis' rules leave many deadlocks unresolved: the held arm's goal lies inside the temporary volume "
        "at the stopped arm, or its retreat runs into the table. Each setting below changes only the rules of "
        "docs/model.md §6.1 and §6.11 it names, on the same trials (seed, trial index: the same objects and "
        "planned legs) as the thesis' rules: `swap` replans the stopped arm, `defer` gives the held arm's object "
        "up for another, `defer_swap` defers where it can and swaps elsewhere, `sphere δc` is the thesis' own "
        "proposal of a sphere of radius δc instead of the 6 cm box, `retreat_up` a retreat that never heads "
        "downwards, `hysteresis` keeps the slowed arm for the whole encounter (`slow_hysteresis = \"encounter\"`). "
        "**recommended** is the preset `bivo run --preset recommended` (" + ", ".join(
            f"`{k} = {v!r}`" for k, v in PRESETS[RECOMMENDED].items()) + "). Completion time is compared on "
        "the trials both settings end `ok` (a trial that ends early in a deadlock would flatter its setting)."
    )
    scenarios = [s for s in RESOLUTION_SCENARIOS if s in set(rows["scenario"])]
    metrics = ["unresolved_deadlocks", "collisions_arm_arm", "emergency_stops", "velocity_adjustments",
               "completion_time_s"]
    summaries, targets = [], []
    for scenario in scenarios:
        r = rows.loc[rows["scenario"] == scenario]
        settings = _setting_order(r["setting"].unique())
        doc.heading(_scenario_name(scenario), 3)
        summary = ctx.summary(r, metrics, ["setting"])
        summaries.append(summary.assign(scenario=scenario))
        by_setting = r.assign(model=r["setting"])
        thesis_ok = _ok_keys(by_setting, "thesis")
        table = []
        for setting in settings:
            g = r.loc[r["setting"] == setting]
            cell = functools.partial(_cell, summary, setting=setting)
            both = thesis_ok & _ok_keys(by_setting, setting)
            ratio = (_mean_on(by_setting, setting, both) / _mean_on(by_setting, "thesis", both)) if both else math.nan
            table.append({
                "setting": setting, "trials": len(g),
                "unresolved deadlocks per trial": _mean_ci(cell("unresolved_deadlocks"), "unresolved_deadlocks"),
                "arm-arm collisions per trial": _mean_ci(cell("collisions_arm_arm"), "collisions_arm_arm"),
                "e-stops per trial": _mean_ci(cell("emergency_stops"), "emergency_stops"),
                "velocity adjustments: mean [CI]": _mean_ci(cell("velocity_adjustments"), "velocity_adjustments"),
                "median": fmt(g["velocity_adjustments"].median(), "velocity_adjustments"),
                "completion time ÷ thesis', both ok": f"{ratio:.3f} ({len(both)})" if both else "–",
            })
            if setting == RECOMMENDED:
                targets.append(_resolution_targets(scenario, g, ratio if both else None))
        doc.table(pd.DataFrame(table), "Per trial, mean [95 % bootstrap CI]; the completion time on the trials both "
                                       "the setting and the thesis' rules end `ok` (how many):")
        paired = ctx.paired(r, "setting", [(s, "thesis") for s in settings if s != "thesis"],
                            ["unresolved_deadlocks", "velocity_adjustments"])
        if not paired.empty:
            doc.table(_paired_display(paired), "Each setting − the thesis' rules, paired on the same trials:")
        doc.table(_status_table(r, ["setting"]).sort_values("setting", key=lambda c: c.map(settings.index)),
                  "Final status counts:")
    if targets:
        doc.table(pd.DataFrame(targets), "The recommended configuration against its targets (✓ met, ✗ not; "
                                         "a median of 0 adjustments leaves their ratio undefined: –):")
    summary = pd.concat(summaries, ignore_index=True)
    order = _setting_order(rows["setting"].unique())
    fig, axes = _figure(5.6 * len(scenarios), 4.4 * 2, 2, len(scenarios))
    for j, scenario in enumerate(scenarios):
        s = summary.loc[summary["scenario"] == scenario]
        present = [o for o in order if o in set(s["setting"])]
        for i, metric in enumerate(("unresolved_deadlocks", "velocity_adjustments")):
            ax = axes[i, j]
            _grouped_bars(ax, s, metric, "setting", present, None, ())
            ax.set_title(f"{_scenario_name(scenario)}: {METRIC_LABELS.get(metric, metric)}", fontsize=9)
            ax.set_xticks(range(len(present)), present, rotation=40, ha="right", fontsize=7)
    ctx.save_figure(fig, "fig_resolution.png",
                    "Deadlock resolution settings, mean per trial with 95 % bootstrap CI: unresolved deadlocks and "
                    "velocity adjustments, in the default scene and the deadlock scenario")


def section_velocity_profiles(ctx: Context, mu: float = 0.05) -> None:
    from bivo_jax.oracle import adjusted_distance

    ctx.doc.heading("Velocity functions (thesis figs. 3.5.4, 4.2.3, 4.2.4)")
    p = Params()
    s0 = p.step_length
    k = p.k_scale * mu * (1 + p.m)
    t_natlog = -1.0 / math.log(1 - s0 / k)
    horizon = int(math.ceil(1.15 * t_natlog * math.log((1 + p.m) / p.m)))
    x = np.arange(horizon + 1)
    fig, axes = _figure(10, 3.4, 1, 2)
    arrivals = {}
    for i, fn in enumerate(VELOCITY_ORDER):
        d = np.array([adjusted_distance(fn, int(xi), mu, p) for xi in x])
        if fn == "step":  # it does not stop by itself: draw it up to the collision point
            stop = int(np.argmax(d >= mu)) if np.any(d >= mu) else len(d) - 1
            d, xs = d[: stop + 1], x[: stop + 1]
        else:
            xs = x
        t = xs * p.tau
        speed = np.diff(d, prepend=d[0]) / p.tau
        speed[0] = speed[1] if len(speed) > 1 else 0.0
        arrivals[fn] = t[int(np.argmax(d >= mu - 1e-12))] if np.any(d >= mu - 1e-12) else math.nan
        axes[0, 0].plot(t, 1000 * d, color=PALETTE[i], label=fn)
        axes[0, 1].plot(t, speed, color=PALETTE[i], label=fn)
    axes[0, 0].axhline(1000 * mu, color="grey", linestyle=":", linewidth=1)
    axes[0, 0].set(xlabel="time since the adjustment began (s)", ylabel="distance moved d (mm)",
                   title=f"distance, μ = {1000 * mu:g} mm")
    axes[0, 1].axhline(p.v0, color="grey", linestyle=":", linewidth=1)
    axes[0, 1].set(xlabel="time since the adjustment began (s)", ylabel="speed (m/s)", title="speed")
    axes[0, 0].legend(fontsize=8)
    ctx.doc.para(
        f"Distance d(x) and speed of the slowed arm for a collision point μ = {1000 * mu:g} mm ahead, default "
        f"parameters (v0 = {p.v0} m/s, τ = {p.tau} s, step speed {p.step_speed} m/s, natlog m = {p.m}), from the "
        "formulas of docs/model.md §6. It reaches μ after "
        + ", ".join(f"{arrivals[f]:.3f} s ({f})" for f in VELOCITY_ORDER)
        + "; the step function does not stop by itself."
    )
    ctx.save_figure(fig, "fig_velocity_functions.png",
                    "Velocity functions: distance and speed against time after an adjustment begins")


def find_trace(results_dir: Path) -> Path | None:
    """`trace.npz` in the results directory, else the first `*trace*.npz` under it."""
    direct = results_dir / "trace.npz"
    if direct.exists():
        return direct
    found = sorted(results_dir.rglob("*trace*.npz"))
    return found[0] if found else None


def _box_edges(center, half):
    c, h = np.asarray(center, float), np.broadcast_to(np.asarray(half, float), (3,))
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(np.abs(corners[i] - corners[j]) > 1e-12) == 1:
                edges.append((corners[i], corners[j]))
    return edges


def _box_halves(half, m: int) -> np.ndarray:
    """Half-extents as (m, 3) from a scalar, (m,), (3,) or (m, 3)."""
    half = np.asarray(half, float)
    if half.ndim == 0:
        return np.full((m, 3), float(half))
    if half.shape == (m,):
        return np.repeat(half[:, None], 3, axis=1)
    if half.size == 3 * m:
        return half.reshape(m, 3)
    if half.shape == (3,):
        return np.tile(half, (m, 1))
    raise ValueError(f"temp_box_half has shape {half.shape}; expected a scalar, ({m},), (3,) or ({m}, 3)")


def section_trace(ctx: Context) -> None:
    path = find_trace(ctx.results_dir)
    ctx.doc.heading("One trial in 3D (thesis figs. 4.2.5, 3.7.1)")
    if path is None:
        ctx.doc.para(f"_No trace file (`trace.npz` with {', '.join(TRACE_KEYS)}) in `{ctx.results_dir}`._")
        return
    try:
        data = np.load(path, allow_pickle=False)
        pos = np.asarray(data["pos"], float)
        if pos.ndim != 3 or pos.shape[1:] != (2, 3):
            raise ValueError(f"pos has shape {pos.shape}, expected (T, 2, 3)")
        if "temp_box_center" in data:
            _box_halves(data["temp_box_half"] if "temp_box_half" in data else 0.0,
                        len(np.asarray(data["temp_box_center"]).reshape(-1, 3)))
    except (OSError, KeyError, ValueError) as exc:
        ctx.doc.para(f"_Trace file `{path}` unreadable: {exc}._")
        return
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 5.5), dpi=110, layout="constrained")
    ax = fig.add_subplot(projection="3d")
    for arm in range(2):
        ax.plot(pos[:, arm, 0], pos[:, arm, 1], pos[:, arm, 2], color=ARM_COLORS[arm], linewidth=1.2,
                label=f"arm {arm + 1}")
        ax.scatter(*pos[0, arm], color=ARM_COLORS[arm], marker="o", s=18)
        ax.scatter(*pos[-1, arm], color=ARM_COLORS[arm], marker="x", s=24)
        if "estop" in data:
            stopped = np.asarray(data["estop"], bool)[:, arm]
            if stopped.any():
                ax.scatter(*pos[stopped, arm].T, color="red", s=6, depthshade=False, label="e-stopped")
    if "collision_points" in data:
        cp = np.asarray(data["collision_points"], float).reshape(-1, 3)
        cp = cp[np.all(np.isfinite(cp), axis=1)]
        cp = np.unique(np.round(cp, 3), axis=0)  # re-predictions repeat points: one marker per millimetre
        if cp.size:
            ax.scatter(*cp.T, color="cyan", edgecolor="teal", linewidth=0.4, s=14, depthshade=False,
                       label=f"collision points ({len(cp)})")
    if "temp_box_center" in data:
        centers = np.asarray(data["temp_box_center"], float).reshape(-1, 3)
        halves = _box_halves(data["temp_box_half"] if "temp_box_half" in data else Params().deadlock_box, len(centers))
        for i, (c, h) in enumerate(zip(centers, halves)):
            for j, (a, b) in enumerate(_box_edges(c, h)):
                ax.plot(*np.stack([a, b]).T, color="grey", linewidth=0.8,
                        label="temporary box" if i == 0 and j == 0 else None)
    if "objects" in data:
        ax.scatter(*np.asarray(data["objects"], float).reshape(-1, 3).T, color="darkred", s=12, label="objects")
    if "bowl" in data:
        ax.scatter(*np.asarray(data["bowl"], float).reshape(3), color="red", s=60, marker="o", alpha=0.4, label="bowl")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    span = np.ptp(pos.reshape(-1, 3), axis=0)
    ax.set_box_aspect(np.maximum(span, 0.2 * max(float(span.max()), 1e-6)))  # metres look like metres
    ax.legend(fontsize=7, loc="upper left")
    duration = ""
    if "t" in data and len(data["t"]):
        duration = f", {len(pos)} samples up to t = {float(np.asarray(data['t'])[-1]):g}"
    ctx.save_figure(fig, "fig_trace_3d.png", f"One traced trial from `{path.name}`{duration}: start o, end x")


def section_differences(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Where ours differs from the thesis")
    if not ctx.findings:
        doc.para("_No thesis claim could be checked: none of its experiments is in the results._")
        return
    agree = sum(1 for f in ctx.findings if f.agrees is True)
    differ = [f for f in ctx.findings if f.agrees is False]
    open_ = len(ctx.findings) - agree - len(differ)
    doc.para(
        f"docs/model.md §10: what a reproduction must show is the shape — orderings, ratios, zeros — not the absolute "
        f"times, which depend on details the thesis leaves out. Of {len(ctx.findings)} thesis claims checked "
        f"here, {agree} agree{f', {open_} ' + ('is' if open_ == 1 else 'are') + ' only reported' if open_ else ''} "
        f"and {len(differ)} "
        + ("differ" if len(differ) != 1 else "differs")
        + (": " + "; ".join(f"{f.claim} (thesis {f.thesis}, ours {f.ours})" for f in differ) + "." if differ else ".")
        + " Orderings are by mean; ≈ marks neighbours whose paired Wilcoxon test on the same trials gives p ≥ 0.05."
    )
    table = pd.DataFrame([{"claim": f.claim, "thesis": f.thesis, "ours": f.ours,
                           "": {True: "agrees", False: "**differs**", None: "–"}[f.agrees]} for f in ctx.findings])
    doc.table(table)


def section_discussion(ctx: Context) -> None:
    """The hand-written discussion (`--discussion FILE.md`), verbatim, under its own heading."""
    if ctx.discussion is None:
        return
    ctx.doc.heading("Discussion")
    add_markdown(ctx.doc, Path(ctx.discussion).read_text(encoding="utf-8"))


def add_markdown(doc: Document, text: str) -> None:
    """Add simple Markdown to `doc`: blank-line separated paragraphs, `- ` bullet
    lists (continuation lines indented) and `###`/`####` headings."""
    for chunk in re.split(r"\n\s*\n", text.strip()):
        lines = [ln.rstrip() for ln in chunk.splitlines() if ln.strip()]
        if not lines:
            continue
        head = re.match(r"^(#{2,6})\s+(.*)$", lines[0])
        if head and len(lines) == 1:
            doc.heading(head.group(2), level=max(3, len(head.group(1))))
        elif lines[0].startswith("- "):
            items: list[str] = []
            for ln in lines:
                if ln.startswith("- "):
                    items.append(ln[2:].strip())
                elif items:
                    items[-1] += " " + ln.strip()
            doc.bullets(items)
        else:
            doc.para(" ".join(ln.strip() for ln in lines))


def section_closing(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Closing note")
    h = ctx.headline
    models = h.get("models", [])
    if "vo" in models and any(m in models for m in ("independent", "fsm", "hcsm")):
        bits = []
        names = [m for m in ("vo", "independent", "fsm", "hcsm") if m in h["models"]]
        ref = THESIS_REFERENCE["table_4_4_1"]
        t_vo = ref["vo"]["completion_time_s"][0]
        if "time_ratio_independent" in h:
            bits.append(f"the VO framework takes {h['time_ratio_independent']:.3f}× the time of the Independent "
                        f"FSM (thesis {t_vo / ref['independent']['completion_time_s'][0]:.3f}×)")
        if "time_ratio_hcsm" in h:
            bits.append(f"{h['time_ratio_hcsm']:.3f}× that of HCSM "
                        f"(thesis {t_vo / ref['hcsm']['completion_time_s'][0]:.3f}×), over all trials")
        ok_bits = [f"{h[f'time_ratio_ok_{m}']:.3f}× that of the {model_name(m)}" for m in ("independent", "hcsm")
                   if f"time_ratio_ok_{m}" in h]
        if ok_bits:
            bits.append("on the trials VO ended ok, " + " and ".join(ok_bits))
        coll = ", ".join(f"{model_name(m)} {h['collisions'][m]:.3f}" for m in names)
        te = ", ".join(f"{model_name(m)} {h['task_error'][m]:.3f}" for m in names)
        doc.para("Headline comparison: " + ("; ".join(bits) + ". " if bits else "")
                 + f"Collisions per trial: {coll} (thesis: VO 0, Independent FSM 3.2, HCSM 0.95). "
                 + f"Task error per trial: {te} (thesis: 0.15, 3.2, 0.95).")
    else:
        doc.para("_No model comparison in the results (table 4.4.1: the VO framework and at least one of "
                 "Independent FSM and HCSM)._")
    rows = sweep_wall_times(ctx.cells, ctx.sweeps)
    if not rows.empty:
        doc.table(rows, "Wall time of each sweep (compute: the run_cell calls of its cells, summed; a cell shared "
                        "by two sweeps is counted in both; elapsed: its `bivo sweep` runs):")


def sweep_wall_times(cells: list[dict], sweeps: list[dict]) -> pd.DataFrame:
    by_id = {c["cell_id"]: c for c in cells}
    out = []
    for sw in sweeps:
        mine = [by_id[c] for c in sw.get("cells", []) if c in by_id]
        if not mine:
            continue
        compute = sum(c.get("compute_wall_s") or 0.0 for c in mine)
        trials = sum(int(c.get("rows", 0)) for c in mine)
        elapsed = sum(r.get("elapsed_s", 0.0) for r in sw.get("runs", []))
        per_cell = sorted({int(c.get("rows", 0)) for c in mine})
        out.append({
            "sweep": sw.get("name", "?"),
            "cells": f"{len(mine)}/{len(sw.get('cells', []))}",
            "trials per cell": "–".join(str(x) for x in (per_cell[0], per_cell[-1])) if len(per_cell) > 1
            else str(per_cell[0]),
            "compute (s)": f"{compute:.1f}",
            "trials/s": f"{trials / compute:.1f}" if compute > 0 else "–",
            "elapsed (s)": f"{elapsed:.1f}",
        })
    return pd.DataFrame(out)


def section_methods(ctx: Context) -> None:
    doc = ctx.doc
    doc.heading("Methods and cells")
    doc.bullets([
        f"Bootstrap: percentile interval of the mean, {ctx.n_resamples} resamples with replacement, seeded "
        f"({ctx.seed}), so the report is the same each time it is generated (`bivo_jax.stats`).",
        "Paired differences: rows of two conditions with the same (seed, trial index) — the same objects and, in "
        "pick and place, the same planned legs — matched, d = a − b. Wilcoxon signed-rank: zeros dropped, average "
        "ranks for ties, normal approximation with the tie-corrected variance, two-sided. Paired t test: exact "
        "Student t tail. d_z: mean(d) / sd(d).",
        "Thesis numbers: the dict `THESIS_REFERENCE` in `bivo_jax/report.py` (tables 4.2.4, 4.3.2, 4.3.4, 4.3.6, "
        "4.4.1; 20 trials each). Its ± is printed without saying whether it is an sd or a standard error; "
        "0.15 ± 0.09 unresolved deadlocks (a 0/1 count) fits a standard error.",
    ])
    if ctx.cells:
        cells = pd.DataFrame([{"cell": c["cell_id"], "scenario": c["spec"]["scenario"],
                               "model": c["spec"]["model"], "trials": c.get("rows"),
                               "compute (s)": fmt(c.get("compute_wall_s"), "_s"),
                               "computed on": c.get("machine", "–")} for c in ctx.cells])
        doc.table(cells, "Cells (id = readable slug of the non-default parameters + hash of the spec):")


SECTIONS = (
    section_overview,
    section_table_4_2_4,
    section_table_4_4_1,
    section_stress,
    section_sensitivity,
    section_volumetric,
    section_resolution,
    section_velocity_profiles,
    section_trace,
    section_differences,
    section_discussion,
    section_closing,
    section_methods,
)


# ---- entry points ---------------------------------------------------------------------------------


DEFAULT_REPORTS = Path("runs") / "reports"


def fresh_report_dir(parent: Path = DEFAULT_REPORTS) -> Path:
    """A directory that does not exist yet under `parent`, named by the UTC time."""
    import datetime

    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    path, n = parent / stamp, 1
    while path.exists():
        n += 1
        path = parent / f"{stamp}-{n}"
    return path


def build_report(
    results_dir: str | Path,
    out: str | Path | None = None,
    *,
    title: str = "bivo_jax: the thesis' experiments reproduced",
    n_resamples: int = stats.DEFAULT_RESAMPLES,
    seed: int = 0,
    df: pd.DataFrame | None = None,
    discussion: str | Path | None = None,
) -> dict[str, Path]:
    """Write report.md, report.html and the figures for the results under `results_dir`.

    `out`: None for a new directory (`fresh_report_dir`). `df` replaces the rows
    read from `results_dir` (its cell and sweep manifests are still read there).
    `discussion`: a Markdown file inserted verbatim as the report's "Discussion"
    section. Returns {"markdown", "html", "figures"}.

    Raises ValueError naming `results_dir` when it holds no finished cell, and
    `sweeps.SweepError` naming a cell file that is unreadable or fails its checksum,
    before anything is written.
    """
    from sweeps.runner import load_cells, load_results, load_sweeps

    results_dir = Path(results_dir)
    rows = load_results(results_dir) if df is None else df
    if rows.empty:
        raise ValueError(f"{results_dir}: no finished sweep cell here (run `bivo sweep FILE.toml` first)")
    out = Path(out) if out is not None else fresh_report_dir()
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(df=prepare(rows), out=out, doc=Document(title), results_dir=results_dir,
                  cells=load_cells(results_dir), sweeps=load_sweeps(results_dir), n_resamples=n_resamples, seed=seed,
                  discussion=Path(discussion) if discussion is not None else None)
    for old in out.glob("fig_*.png"):
        old.unlink()
    for section in SECTIONS:
        section(ctx)
    md, htm = out / "report.md", out / "report.html"
    atomic_write_text(md, ctx.doc.markdown())
    atomic_write_text(htm, ctx.doc.html())
    return {"markdown": md, "html": htm, "figures": list(ctx.figures)}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bivo report",
                                     description="Turn sweep results into a Markdown and an HTML report.")
    parser.add_argument("results", metavar="RESULTS_DIR", help="directory of sweep results (searched recursively)")
    parser.add_argument("--out", metavar="DIR",
                        help=f"output directory (default: a new one under {DEFAULT_REPORTS}/, named by the time)")
    parser.add_argument("--title", default="bivo_jax: the thesis' experiments reproduced", help="report title")
    parser.add_argument("--resamples", type=int, default=stats.DEFAULT_RESAMPLES, metavar="N",
                        help=f"bootstrap resamples (default {stats.DEFAULT_RESAMPLES})")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="bootstrap seed (default 0)")
    parser.add_argument("--discussion", metavar="FILE.md", default=None,
                        help="Markdown file inserted verbatim as the report's Discussion section")
    return parser


def report_main(argv: Sequence[str] | None = None) -> int:
    """`bivo report RESULTS_DIR [--out DIR] [--title T] [--resamples N] [--seed S] [--discussion FILE.md]`;
    exit status 0, or 2."""
    args = _parser().parse_args(argv)
    results = Path(args.results)
    if not results.is_dir():
        print(f"error: {results}: no such results directory", file=sys.stderr)
        return 2
    if args.resamples < 1:
        print(f"error: --resamples {args.resamples}: must be >= 1", file=sys.stderr)
        return 2
    if args.discussion is not None and not Path(args.discussion).is_file():
        print(f"error: --discussion {args.discussion}: no such file", file=sys.stderr)
        return 2
    from sweeps.runner import SweepError

    try:
        if args.out is not None:
            check_output_dir(args.out, "--out")
        paths = build_report(results, args.out, title=args.title, n_resamples=args.resamples, seed=args.seed,
                             discussion=args.discussion)
    except (ValueError, SweepError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(f"wrote {paths['markdown']}, {paths['html']} and {len(paths['figures'])} figures")
    return 0


if __name__ == "__main__":
    sys.exit(report_main())
