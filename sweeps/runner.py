"""A resumable sweep runner: a TOML grid of cells, each computed in atomic Parquet parts.

A sweep file:

```toml
[sweep]
name = "table_4_2_4"        # default: the file's stem
description = "..."         # optional, shown in the report
trials = 10000              # trials per cell, indices 0 … trials-1 (default 10000)
chunk = 1000                # trials per part (default 1000)
out = "runs/sweeps"         # output directory (default runs/sweeps), relative to the cwd

[grid]                      # the cross product of these lists gives the cells
model = ["vo"]              # default "vo"
scenario = ["pick_and_place"]   # default "pick_and_place"
seed = [0]                  # default 0
velocity_function = ["step", "quadratic", "natlog"]   # any Params field
reset_point = ["first", "last"]

[params]                    # Params fields fixed for every cell
n_objects = 6

[planner]                   # planners.PlannerSettings fields, fixed for every cell
max_iterations = 5000

[arms]                      # the arm model, fixed for every cell (docs/arms.md; default point arms)
model = "mjx"
prediction = "capsule"

[run]                       # optional
ray = "auto"                # compute the parts on a Ray cluster: "auto" or its address
                            # (`sweeps.cluster`; `bivo sweep --ray [ADDRESS]` overrides it)
```

A grid value that is not a list is one value. A key may be in [grid] or in
[params], not both.

**Cells.** Each grid point is a *spec*, the argument of
`bivo_jax.api.run_cell`: `{"model", "scenario", "seed", "params", "planner"}` (and `"arms"`,
every `[arms]` key given, where the arms are not point arms)
where `params` holds *every* `Params` field: the sweep's values over the
scenario's defaults (`bivo_jax.scenarios.SCENARIO_PARAMS`, e.g. the double
intersection's δc = 0.1) over the `Params` defaults, so that what is hashed is
what runs, and `planner` every `PlannerSettings` field likewise. Its id is a
readable slug of its *key* (the spec with the values that equal the defaults
left out) plus a hash of the whole spec, so that the same cell reached from two
sweep files (e.g. VO/natlog/first in tables 4.2.4 and 4.4.1) has one id and is
computed once when both write to the same `out`, and a changed default of
`Params` or `PlannerSettings` gives every cell it touches a new id instead of
mixing old rows with new. The number of trials is not part of the id. A changed
simulator makes existing cells stale: use a new `out`.

**Files**, under `out`:

| path                                   | what                                               |
|----------------------------------------|----------------------------------------------------|
| `<cell_id>/part-<lo>-<hi>.parquet`     | rows of trials [lo, hi), compute time in metadata  |
| `<cell_id>/spec.json`                  | the cell's spec, written when it starts            |
| `<cell_id>.parquet`                    | the finished cell: all rows, sorted by trial       |
| `<cell_id>.json`                       | its manifest (spec, trials, parts, compute time)   |
| `sweeps/<name>.json`                   | the sweep: its file, cells and runs (wall times)   |

Every file is written to a temporary file in its directory and renamed into
place, and a cell's manifest is written last (with the SHA-256 of its Parquet
file; parts carry Parquet page checksums): a cell is finished exactly when
its manifest says so, with at least the trials asked for (a cell is never
shrunk: a sweep asking 2,000 trials of a cell another sweep ran with 10,000
uses all 10,000; one asking more extends it). A rerun skips finished cells
and the parts already written, so a killed sweep resumes without losing or
duplicating a row (rows are deterministic per (spec, trial), docs/model.md §11). Part
files are kept after consolidation (a run with more trials reuses them when
the chunk is the same). A part or a finished cell that is unreadable or fails
its checksum counts as not computed: `--dry-run` lists it as corrupt, a rerun
names it and computes it again, and `load_results` refuses it by name. One
sweep process at a time per `out` (a lock file says so).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import hashlib
import importlib
import itertools
import json
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from bivo_jax.arms_config import ArmsConfig
from bivo_jax.config import check_planner
from bivo_jax.io import atomic_write, atomic_write_text, check_output_dir, load_toml
from bivo_jax.params import FIELD_KINDS, Params, coerce_value, with_preset
from bivo_jax.progress import Progress

TABLES = ("sweep", "grid", "params", "planner", "arms", "run")
SWEEP_KEYS = ("name", "description", "trials", "chunk", "out")
RUN_KEYS = ("ray",)
SPECIAL_KEYS = ("model", "scenario", "seed")
SPECIAL_DEFAULTS = {"model": "vo", "scenario": "pick_and_place", "seed": 0}
DEFAULT_TRIALS = 10_000
DEFAULT_CHUNK = 1000
DEFAULT_OUT = "runs/sweeps"
CELL_FORMAT = "bivo-sweep-cell/1"
PARTIAL_FORMAT = "bivo-sweep-partial/1"
SWEEP_FORMAT = "bivo-sweep/1"
PART_META_KEY = b"bivo_sweep_part"
LOCK_NAME = ".sweep.lock"
HASH_CHARS = 10
SLUG_MAX = 96

RunCell = Callable[..., pd.DataFrame]


class SweepError(RuntimeError):
    """A cell could not be computed or its rows are not what was asked for."""


# ---- Params fields --------------------------------------------------------------------------


PARAM_FIELDS = tuple(FIELD_KINDS)


# ---- cells ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Cell:
    """One grid point.

    spec: what `run_cell` gets (every Params and PlannerSettings field; what the id
    hashes). key: the spec without default-valued fields (what the slug shows).
    cell_id: slug + hash.
    """

    spec: Mapping[str, Any]
    key: Mapping[str, Any]
    cell_id: str

    @property
    def model(self) -> str:
        return self.spec["model"]

    @property
    def scenario(self) -> str:
        return self.spec["scenario"]


def _canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))  # inf is a valid cost_factor


def _slug_value(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _resolved_planner(planner: Mapping[str, Any]) -> dict[str, Any]:
    """Every `PlannerSettings` field, the given ones over the defaults, sorted by name
    (`PlannerSettings` makes the integers of its float fields floats, so TOML's 1 for
    1.0 hashes alike). Without the planners package (a sweep file checked on a machine
    without OMPL) the given fields alone.
    """
    try:
        from planners import PlannerSettings
    except ImportError:
        return {k: planner[k] for k in sorted(planner)}
    full = PlannerSettings(**planner).to_dict()
    return {k: full[k] for k in sorted(full)}


def make_cell(model: str, scenario: str, seed: int, params: Mapping[str, Any], planner: Mapping[str, Any],
              arms: Mapping[str, Any] | None = None) -> Cell:
    """The cell of one grid point; `params` are the given Params fields (validated here).

    The scenario's own defaults (`scenario_defaults`, e.g. δc = 0.1 for the
    double intersection) apply under the given values, then Params defaults;
    the spec holds the result, every field. Raises ValueError (naming the
    field) when the parameters are invalid. `arms`: an `[arms]` table (docs/arms.md); only a
    table other than point arms enters the spec (so the cells of point arms keep their ids).
    """
    params = {**scenario_defaults(scenario), **params}
    full = Params.from_mapping(params).to_dict()
    defaults = Params().to_dict()
    changed = {k: full[k] for k in PARAM_FIELDS if full[k] != defaults[k]}
    planner_full, planner_defaults = _resolved_planner(planner), _resolved_planner({})
    planner_changed = {k: v for k, v in planner_full.items() if v != planner_defaults.get(k)}
    spec = {"model": model, "scenario": scenario, "seed": int(seed), "params": full, "planner": planner_full}
    key = {"model": model, "scenario": scenario, "seed": int(seed), "params": changed, "planner": planner_changed}
    arms_config = ArmsConfig.from_mapping(dict(arms or {}))
    if arms_config.model != "point":
        spec["arms"] = key["arms"] = json.loads(json.dumps(arms_config.spec()))  # ports as lists, as TOML gives them
    digest = hashlib.sha256(_canonical_json(spec).encode()).hexdigest()[:HASH_CHARS]
    parts = [scenario, model, f"s{seed}"] + [f"{k}={_slug_value(v)}" for k, v in changed.items()]
    if planner_changed:
        parts.append("planner")
    if "arms" in spec:
        parts.append(f"arms={arms_config.prediction}" + ("+actuated" if arms_config.actuated else ""))
    slug = re.sub(r"[^A-Za-z0-9._=+-]+", "_", "-".join(parts))[:SLUG_MAX].rstrip("-_")
    return Cell(spec=spec, key=key, cell_id=f"{slug}-{digest}")


def part_ranges(trials: int, chunk: int) -> list[tuple[int, int]]:
    """[(0, chunk), (chunk, 2 chunk), …, (…, trials)]."""
    return [(lo, min(lo + chunk, trials)) for lo in range(0, trials, chunk)]


# ---- sweep files ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A validated sweep: its cells and how to compute them."""

    name: str
    description: str
    trials: int
    chunk: int
    out: Path
    cells: tuple[Cell, ...]
    source: str = "<mapping>"
    document: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    ray: str | None = None  # [run] ray: a Ray cluster's address, or "auto" (`sweeps.cluster`)


def _known_names(kind: str) -> tuple[str, ...] | None:
    """The models (`bivo_jax.core.coordination.MODELS`) or scenarios (`bivo_jax.scenarios.SCENARIOS`) the simulator knows.

    None when that module is unimportable here: run_cell then checks the name.
    """
    module, attr = {"model": ("bivo_jax.core.coordination", "MODELS"), "scenario": ("bivo_jax.scenarios", "SCENARIOS")}[kind]
    try:
        names = getattr(importlib.import_module(module), attr, None)
    except Exception:
        return None
    return tuple(names) if names else None


def scenario_defaults(scenario: str) -> dict[str, Any]:
    """Parameter values a scenario changes (`bivo_jax.scenarios.SCENARIO_PARAMS`, docs/model.md §9), if known."""
    try:
        from bivo_jax.scenarios import SCENARIO_PARAMS
    except Exception:
        return {}
    return dict(SCENARIO_PARAMS.get(scenario, {}))


def _int_option(where: str, name: str, value: Any, lo: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"{where}: {name} = {value!r}: must be an integer >= {lo}")
    return value


def sweep_from_mapping(
    document: Mapping[str, Any],
    *,
    where: str = "<mapping>",
    default_name: str = "sweep",
    trials: int | None = None,
    chunk: int | None = None,
    out: str | os.PathLike | None = None,
    check_names: bool = True,
) -> SweepConfig:
    """Validate a parsed sweep file and expand its grid into cells.

    `trials`, `chunk` and `out`, when given, override the file. Every error is
    a ValueError that names `where` and the offending table, key or value.
    """
    for table in document:
        if table not in TABLES:
            raise ValueError(f"{where}: unknown table {table!r}; known tables: {', '.join(TABLES)}")
        if not isinstance(document[table], Mapping):
            raise ValueError(f"{where}: {table} must be a table ([{table}])")
    sweep = dict(document.get("sweep", {}))
    for key in sweep:
        if key not in SWEEP_KEYS:
            raise ValueError(f"{where}: unknown key {key!r} in [sweep]; known keys: {', '.join(SWEEP_KEYS)}")
    name = sweep.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ValueError(f"{where}: name = {name!r}: must be letters, digits, '.', '_' or '-'")
    description = sweep.get("description", "")
    if not isinstance(description, str):
        raise ValueError(f"{where}: description = {description!r}: must be a string")
    n_trials = _int_option(where, "trials", trials if trials is not None else sweep.get("trials", DEFAULT_TRIALS))
    n_chunk = _int_option(where, "chunk", chunk if chunk is not None else sweep.get("chunk", DEFAULT_CHUNK))
    out_dir = out if out is not None else sweep.get("out", DEFAULT_OUT)
    if not isinstance(out_dir, (str, os.PathLike)) or str(out_dir) == "":
        raise ValueError(f"{where}: out = {out_dir!r}: must be a directory path")
    run = dict(document.get("run", {}))
    for key in run:
        if key not in RUN_KEYS:
            raise ValueError(f"{where}: unknown key {key!r} in [run]; known keys: {', '.join(RUN_KEYS)}")
    ray = run.get("ray")
    if ray is not None and (not isinstance(ray, str) or not ray.strip()):
        raise ValueError(f"{where}: ray = {ray!r}: must be \"auto\" or a Ray cluster's address")

    grid = dict(document.get("grid", {}))
    try:
        fixed = with_preset(document.get("params", {}))
    except ValueError as exc:
        raise ValueError(f"{where}: [params] {exc}") from None
    planner = dict(document.get("planner", {}))
    arms = dict(document.get("arms", {}))
    try:
        ArmsConfig.from_mapping(arms)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: [arms] {exc}") from None
    for key in [*grid, *fixed]:
        if key not in PARAM_FIELDS and key not in SPECIAL_KEYS:
            raise ValueError(
                f"{where}: unknown key {key!r}; grid keys are model, scenario, seed or a Params field "
                f"({', '.join(PARAM_FIELDS)})"
            )
    for key in fixed:
        if key in SPECIAL_KEYS:
            raise ValueError(f"{where}: {key!r} belongs in [grid], not [params]")
        if key in grid:
            raise ValueError(f"{where}: {key!r} is both in [grid] and in [params]")
    axes: dict[str, list[Any]] = {}
    for key, values in grid.items():
        values = list(values) if isinstance(values, list) else [values]
        if not values:
            raise ValueError(f"{where}: grid {key} = []: needs at least one value")
        values = [coerce_value(key, v) for v in values]  # so that 1 and 1.0 are one value
        if len({_canonical_json(v) for v in values}) != len(values):
            raise ValueError(f"{where}: grid {key} = {values!r}: repeated value")
        axes[key] = values
    for key in SPECIAL_KEYS:
        axes.setdefault(key, [SPECIAL_DEFAULTS[key]])
    for value in axes["model"] + axes["scenario"]:
        if not isinstance(value, str) or not value:
            raise ValueError(f"{where}: model/scenario {value!r}: must be a non-empty string")
    for value in axes["seed"]:
        _int_option(where, "seed", value, lo=0)
    if check_names:
        for key in ("model", "scenario"):
            known = _known_names(key)
            for value in axes[key] if known else []:
                if value not in known:
                    raise ValueError(f"{where}: {key} = {value!r}: known {key}s are {', '.join(known)}")
    if planner:
        check_planner(planner, where)

    keys = list(axes)
    cells: list[Cell] = []
    seen: dict[str, dict] = {}
    for combo in itertools.product(*(axes[k] for k in keys)):
        point = dict(zip(keys, combo))
        params = {**fixed, **{k: v for k, v in point.items() if k in PARAM_FIELDS}}
        try:
            cell = make_cell(point["model"], point["scenario"], point["seed"], params, planner, arms)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{where}: grid point {point}: {exc}") from None
        if cell.cell_id in seen:
            raise ValueError(f"{where}: grid points {seen[cell.cell_id]} and {point} are the same cell")
        seen[cell.cell_id] = point
        cells.append(cell)
    return SweepConfig(
        name=name, description=description, trials=n_trials, chunk=n_chunk, out=Path(out_dir),
        cells=tuple(cells), source=where, document=json.loads(json.dumps(document, default=str)), ray=ray,
    )


def load_sweep(
    path: str | os.PathLike,
    *,
    trials: int | None = None,
    chunk: int | None = None,
    out: str | os.PathLike | None = None,
    check_names: bool = True,
) -> SweepConfig:
    """Read and validate a sweep file (see the module docstring); ValueError names the file."""
    path = Path(path)
    document = load_toml(path, "sweep file")
    return sweep_from_mapping(document, where=str(path), default_name=path.stem, trials=trials, chunk=chunk,
                              out=out, check_names=check_names)


# ---- files ----------------------------------------------------------------------------------


def _write_json(path: Path, obj: Any) -> Path:
    text = json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n"
    return atomic_write_text(path, text, make_parents=True)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _write_parquet(path: Path, df: pd.DataFrame, meta: Mapping[str, Any] | None = None) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    def write(tmp: Path):
        table = pa.Table.from_pandas(df, preserve_index=False)
        if meta is not None:
            schema_meta = dict(table.schema.metadata or {})
            schema_meta[PART_META_KEY] = json.dumps(meta).encode()
            table = table.replace_schema_metadata(schema_meta)
        pq.write_table(table, tmp, write_page_checksum=True)  # verified on read: `part_problem`

    return atomic_write(path, write, make_parents=True)


def read_part(path: Path) -> pd.DataFrame:
    """A Parquet file's rows, its page checksums (where written) verified."""
    import pyarrow.parquet as pq

    return pq.read_table(path, page_checksum_verification=True).to_pandas()


def _unreadable(exc: Exception) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:200]


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def part_problem(path: Path, cell: Cell, lo: int, hi: int) -> str | None:
    """Why the part file of trials [lo, hi) of `cell` is not usable (missing, unreadable,
    a checksum that fails, other trials or another cell than its name says), or None."""
    import pyarrow as pa

    if not Path(path).exists():
        return "missing"
    try:
        meta = part_metadata(path)
        trial = read_part(path)["trial"].to_numpy()
    except (OSError, ValueError, KeyError, pa.ArrowException) as exc:
        return f"unreadable ({_unreadable(exc)})"
    if (meta.get("cell_id"), meta.get("lo"), meta.get("hi")) != (cell.cell_id, lo, hi):
        return f"written for {meta.get('cell_id')} trials [{meta.get('lo')}, {meta.get('hi')})"
    if not np.array_equal(trial, np.arange(lo, hi)):
        return f"holds {len(trial)} rows, not trials {lo} … {hi - 1}"
    return None


def _warn_corrupt(path: Path, problem: str) -> None:
    print(f"warning: {path}: {problem}; computing it again", file=sys.stderr, flush=True)


def part_metadata(path: str | os.PathLike) -> dict:
    """The metadata a part file was written with (lo, hi, wall_s, …)."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(PART_META_KEY)
    return json.loads(raw) if raw else {}


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


@contextlib.contextmanager
def _sweep_lock(out: Path):
    """Exclusive lock on `out` for the life of one sweep process (released if it dies)."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    fh = open(out / LOCK_NAME, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"{out}: another sweep is writing to this directory") from None
        yield
    finally:
        fh.close()


# ---- cell state -----------------------------------------------------------------------------


def cell_paths(out: Path, cell: Cell) -> dict[str, Path]:
    out = Path(out)
    return {
        "dir": out / cell.cell_id,
        "parquet": out / f"{cell.cell_id}.parquet",
        "manifest": out / f"{cell.cell_id}.json",
    }


def part_path(out: Path, cell: Cell, lo: int, hi: int) -> Path:
    return Path(out) / cell.cell_id / f"part-{lo}-{hi}.parquet"


def cell_problem(manifest: Mapping[str, Any], parquet: Path) -> str | None:
    """Why a finished cell's Parquet file does not match its manifest (missing, another
    SHA-256 than the manifest records, unreadable, another row count), or None."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not Path(parquet).exists():
        return "missing"
    digest = manifest.get("sha256")
    try:
        if digest is not None:
            return None if _sha256(parquet) == digest else "its SHA-256 is not the one its manifest records"
        rows = pq.read_metadata(parquet).num_rows  # a manifest written before checksums
    except (OSError, ValueError, pa.ArrowException) as exc:
        return f"unreadable ({_unreadable(exc)})"
    return None if rows == manifest.get("rows") else f"holds {rows} rows, its manifest {manifest.get('rows')}"


def _finished_manifest(out: Path, cell: Cell, trials: int) -> dict | None:
    """The manifest of `cell` when it is consolidated with at least `trials` trials."""
    manifest = _read_json(cell_paths(out, cell)["manifest"])
    ok = (manifest is not None and manifest.get("format") == CELL_FORMAT and manifest.get("cell_id") == cell.cell_id
          and isinstance(manifest.get("trials"), int) and manifest["trials"] >= trials)
    return manifest if ok else None


def cell_finished(out: Path, cell: Cell, trials: int) -> bool:
    """Whether `cell` is consolidated with at least `trials` trials (a cell is never shrunk)
    and its Parquet file is the one its manifest describes (`cell_problem`)."""
    manifest = _finished_manifest(out, cell, trials)
    return manifest is not None and cell_problem(manifest, cell_paths(out, cell)["parquet"]) is None


def corrupt_files(out: Path, cell: Cell, trials: int, chunk: int) -> list[tuple[Path, str]]:
    """The files of `cell` that exist but cannot be used (`cell_problem`, `part_problem`),
    with why; a rerun computes them again."""
    bad = []
    manifest = _finished_manifest(out, cell, trials)
    if manifest is not None:
        parquet = cell_paths(out, cell)["parquet"]
        problem = cell_problem(manifest, parquet)
        if problem is None:
            return []
        bad.append((parquet, problem))
    for lo, hi in part_ranges(trials, chunk):
        path = part_path(out, cell, lo, hi)
        problem = part_problem(path, cell, lo, hi)
        if problem not in (None, "missing"):
            bad.append((path, problem))
    return bad


def cell_progress(out: Path, cell: Cell, trials: int, chunk: int) -> tuple[int, int]:
    """(trials of the first `trials` already computed, trials) for one cell; a part that
    is unreadable or fails its checksum is not computed."""
    if cell_finished(out, cell, trials):
        return trials, trials
    done = sum(hi - lo for lo, hi in part_ranges(trials, chunk)
               if part_problem(part_path(out, cell, lo, hi), cell, lo, hi) is None)
    return done, trials


def _check_part(df: Any, cell: Cell, lo: int, hi: int) -> pd.DataFrame:
    if not isinstance(df, pd.DataFrame):
        raise SweepError(f"{cell.cell_id}: run_cell returned {type(df).__name__}, not a DataFrame")
    if "trial" not in df.columns:
        raise SweepError(f"{cell.cell_id}: run_cell returned no 'trial' column")
    df = df.sort_values("trial", kind="mergesort").reset_index(drop=True)
    got = df["trial"].to_numpy()
    if len(got) != hi - lo or not np.array_equal(got, np.arange(lo, hi)):
        raise SweepError(
            f"{cell.cell_id}: run_cell for trials [{lo}, {hi}) returned {len(got)} rows with trials "
            f"{got[:3].tolist()}…{got[-3:].tolist()}; expected each of {lo} … {hi - 1} once"
        )
    return df


def _spec_columns(df: pd.DataFrame, cell: Cell) -> pd.DataFrame:
    """Add the cell id and any spec value the rows do not carry themselves."""
    df = df.copy()
    n = len(df)
    for key in ("model", "scenario", "seed"):
        if key not in df.columns:
            df[key] = [cell.spec[key]] * n
    for key, value in cell.spec["params"].items():
        if key not in df.columns:
            df[key] = [value] * n
    df["cell_id"] = [cell.cell_id] * n
    return df


def consolidate_cell(out: Path, cell: Cell, trials: int, chunk: int, extra: Mapping[str, Any] | None = None) -> Path:
    """Join a cell's parts into `<cell_id>.parquet` and write its manifest (last).

    Requires every part of `part_ranges(trials, chunk)`. The old manifest is
    removed first, so that no reader sees a manifest that disagrees with the
    data. Returns the consolidated file.
    """
    paths = cell_paths(out, cell)
    frames, parts = [], []
    for lo, hi in part_ranges(trials, chunk):
        path = part_path(out, cell, lo, hi)
        frames.append(read_part(path))
        meta = part_metadata(path)
        parts.append({"lo": lo, "hi": hi, "wall_s": meta.get("wall_s"), "written_at": meta.get("written_at")})
    df = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    trial = df["trial"].to_numpy()
    if not np.array_equal(trial, np.arange(trials)):
        raise SweepError(f"{cell.cell_id}: the parts do not hold trials 0 … {trials - 1} exactly once")
    df = _spec_columns(df, cell)
    paths["manifest"].unlink(missing_ok=True)
    _write_parquet(paths["parquet"], df)
    digest = _sha256(paths["parquet"])
    wall = [p["wall_s"] for p in parts if isinstance(p["wall_s"], (int, float))]
    manifest = {
        "format": CELL_FORMAT,
        "cell_id": cell.cell_id,
        "key": cell.key,
        "spec": cell.spec,
        "trials": trials,
        "chunk": chunk,
        "rows": int(len(df)),
        "sha256": digest,
        "parts": parts,
        "compute_wall_s": float(sum(wall)) if wall else None,
        "finished_at": _utc_now(),
        **dict(extra or {}),
    }
    _write_json(paths["manifest"], manifest)
    return paths["parquet"]


def _resolve_run_cell(run_cell: RunCell | None) -> RunCell:
    if run_cell is not None:
        return run_cell
    api = importlib.import_module("bivo_jax.api")
    fn = getattr(api, "run_cell", None)
    if fn is None:
        raise SweepError("bivo_jax.api has no run_cell yet")
    return fn


Part = tuple[Cell, int, int]  # trials [lo, hi) of one cell
# What an executor gives back for a part: (rows, wall_s, machine or None), or the exception it raised.
Outcome = tuple[pd.DataFrame, float, str | None] | Exception


def compute_part(run_cell: RunCell, cell: Cell, lo: int, hi: int, progress: Any = False) -> tuple[pd.DataFrame, float]:
    """Trials [lo, hi) of `cell`: run_cell's rows, checked (`_check_part`), and its wall time.

    What every executor runs for a part, wherever it runs.
    """
    start = time.perf_counter()
    df = run_cell(dict(cell.spec, params=dict(cell.spec["params"]), planner=dict(cell.spec["planner"])),
                  trial_range=(lo, hi), progress=progress)
    wall = time.perf_counter() - start
    return _check_part(df, cell, lo, hi), wall


def write_part(out: Path, cell: Cell, lo: int, hi: int, df: pd.DataFrame, wall: float) -> Path:
    """Write the rows of trials [lo, hi) of `cell` atomically, with their compute time (the sweep's
    process does this, wherever the part was computed)."""
    return _write_parquet(part_path(out, cell, lo, hi), df,
                          meta={"cell_id": cell.cell_id, "lo": lo, "hi": hi, "wall_s": wall, "written_at": _utc_now()})


class LocalExecutor:
    """Computes parts in this process, one after another, in the order they come (the default
    executor; `sweeps.cluster.RayExecutor` computes them on a Ray cluster)."""

    def __init__(self, run_cell: RunCell | None = None, inner_progress: Any = False):
        self.run_cell, self.inner_progress = run_cell, inner_progress

    def map(self, parts: Iterable[Part]) -> Iterator[tuple[Part, Outcome]]:
        """Each part with its outcome, in turn; a part is taken from `parts` only once the one
        before it is done."""
        fn = None
        for cell, lo, hi in parts:
            fn = fn or _resolve_run_cell(self.run_cell)
            try:
                outcome = (*compute_part(fn, cell, lo, hi, self.inner_progress), None)
            except Exception as exc:
                outcome = exc
            yield (cell, lo, hi), outcome


def compute_cells(
    out: Path,
    cells: Sequence[Cell],
    trials: int,
    chunk: int,
    *,
    executor: Any = None,
    on_part: Callable[[int], None] | None = None,
    on_cell: Callable[[Cell], None] | None = None,
    keep_going: bool = False,
    sweep: str | None = None,
    result: SweepResult | None = None,
) -> SweepResult:
    """Compute the missing parts of `cells` through `executor` (default `LocalExecutor()`; its
    `map(parts)` is a generator of (part, `Outcome`), closed once done or on an error), write
    each part here as it comes back, in whatever order, and consolidate a cell once all its parts
    are written.

    Counts the cells finished before, computed and failed into `result` (a new one unless
    given), also when an error ends the computation, and returns it. A part that fails raises
    a SweepError naming its cell and trials, or with keep_going fails its cell (its later parts
    are not started; the parts written stay, so a rerun resumes).
    `on_part(n)` is called after each part written, with its trial count; `on_cell(cell)` when
    the first part of a cell is handed to the executor.
    """
    executor = executor or LocalExecutor()
    result = result if result is not None else SweepResult(name=sweep or "", out=Path(out), cells=len(cells))
    failed: dict[str, str] = {}
    missing: dict[str, list[tuple[int, int]]] = {}
    machines: dict[str, set[str]] = {}
    for cell in cells:
        if cell_finished(out, cell, trials):
            result.finished_before += 1
            continue
        for path, problem in corrupt_files(out, cell, trials, chunk):
            _warn_corrupt(path, problem)
        paths = cell_paths(out, cell)
        paths["dir"].mkdir(parents=True, exist_ok=True)
        spec_file = paths["dir"] / "spec.json"
        if not spec_file.exists():
            _write_json(spec_file, {"format": PARTIAL_FORMAT, "cell_id": cell.cell_id, "key": cell.key,
                                    "spec": cell.spec})
        missing[cell.cell_id] = [r for r in part_ranges(trials, chunk)
                                 if part_problem(part_path(out, cell, *r), cell, *r) is not None]

    def finish(cell: Cell) -> None:
        extra = {"sweep": sweep} if sweep else {}
        machine = "; ".join(sorted(machines.get(cell.cell_id, ()))) or computed_on()
        consolidate_cell(out, cell, trials, chunk, extra={**extra, "machine": machine})
        result.computed += 1

    def parts() -> Iterator[Part]:
        for cell in cells:
            todo = missing.get(cell.cell_id)
            if todo is None:
                continue
            if not todo:
                finish(cell)
                continue
            if on_cell is not None:
                on_cell(cell)
            for lo, hi in list(todo):
                if cell.cell_id in failed:
                    break
                yield cell, lo, hi

    with contextlib.closing(executor.map(parts())) as outcomes:  # closed at once on an error: no part left running
        for (cell, lo, hi), outcome in outcomes:
            try:
                if isinstance(outcome, Exception):
                    raise outcome
                df, wall, machine = outcome
                write_part(out, cell, lo, hi, df, wall)
            except Exception as exc:
                message = f"trials [{lo}, {hi}): {type(exc).__name__}: {exc}"
                if not keep_going:
                    raise SweepError(f"{cell.cell_id}, {message}") from exc
                if cell.cell_id not in failed:
                    failed[cell.cell_id] = message
                    result.failed.append((cell.cell_id, message))
                continue
            if machine:
                machines.setdefault(cell.cell_id, set()).add(machine)
            if on_part is not None:
                on_part(hi - lo)
            todo = missing[cell.cell_id]
            todo.remove((lo, hi))
            if not todo and cell.cell_id not in failed:
                finish(cell)
    return result


def computed_on() -> str:
    """Where a cell was computed: the machine (`bivo_jax.machine.machine_label`) and the
    simulator's precision there (`precision = "auto"`), e.g. "CPU (2 cores), float64"."""
    from bivo_jax.machine import machine_label
    from bivo_jax.runner import resolve_precision

    return f"{machine_label()}, {resolve_precision('auto')}"


# ---- sweeps ---------------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """What one `run_sweep` did."""

    name: str
    out: Path
    cells: int = 0
    finished_before: int = 0
    computed: int = 0
    failed: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    trials_computed: int = 0
    elapsed_s: float = 0.0

    @property
    def trials_per_s(self) -> float:
        return self.trials_computed / self.elapsed_s if self.elapsed_s > 0 else math.nan


def sweep_manifest_path(out: Path, name: str) -> Path:
    return Path(out) / "sweeps" / f"{name}.json"


def run_sweep(
    config: SweepConfig,
    *,
    run_cell: RunCell | None = None,
    progress: bool = True,
    keep_going: bool = False,
    inner_progress: bool = False,
    executor: Any = None,
) -> SweepResult:
    """Compute every unfinished cell of `config` (see the module docstring).

    run_cell: the simulation, `bivo_jax.api.run_cell` unless given (tests pass
    a fake). keep_going: a cell whose run_cell raises is recorded in
    `SweepResult.failed` and the sweep goes on; otherwise the error propagates
    (the parts written so far stay, so a rerun resumes). inner_progress: run_cell
    gets `progress=True` (bars of its own); otherwise, with `progress`, the sweep's one
    bar as a `bivo_jax.progress.Progress` to show its phases in (planning, compiling,
    simulating), the trials being counted part by part. executor: where the parts are
    computed (`compute_cells`; default `LocalExecutor(run_cell, ...)`, e.g.
    `sweeps.cluster.RayExecutor`); this process writes them either way.
    """
    from tqdm.auto import tqdm

    out = Path(config.out)
    result = SweepResult(name=config.name, out=out, cells=len(config.cells))
    started_at, start = _utc_now(), time.perf_counter()
    with _sweep_lock(out):
        manifest_path = sweep_manifest_path(out, config.name)
        manifest = _read_json(manifest_path) or {}
        runs = list(manifest.get("runs", [])) if manifest.get("format") == SWEEP_FORMAT else []
        body = {
            "format": SWEEP_FORMAT,
            "name": config.name,
            "description": config.description,
            "source": config.source,
            "document": config.document,
            "trials": config.trials,
            "chunk": config.chunk,
            "cells": [c.cell_id for c in config.cells],
        }
        _write_json(manifest_path, {**body, "runs": runs})

        done = {c.cell_id: cell_progress(out, c, config.trials, config.chunk)[0] for c in config.cells}
        total = config.trials * len(config.cells)
        bar = tqdm(total=total, initial=sum(done.values()), unit="trial", desc=config.name, disable=not progress,
                   dynamic_ncols=True, smoothing=0.05)

        def on_part(n: int) -> None:
            result.trials_computed += n
            bar.update(n)

        inner = inner_progress or (Progress(bar, prefix=f"{config.name}: ", counts=False) if progress else False)

        try:
            compute_cells(out, config.cells, config.trials, config.chunk,
                          executor=executor or LocalExecutor(run_cell, inner), on_part=on_part,
                          on_cell=lambda cell: bar.set_postfix_str(cell.cell_id, refresh=True),
                          keep_going=keep_going, sweep=config.name, result=result)
        finally:
            bar.close()
            result.elapsed_s = time.perf_counter() - start
            runs.append({
                "started_at": started_at,
                "finished_at": _utc_now(),
                "elapsed_s": result.elapsed_s,
                "trials_computed": result.trials_computed,
                "cells_computed": result.computed,
                "cells_failed": [cid for cid, _ in result.failed],
                "complete": result.computed + result.finished_before == len(config.cells),
            })
            _write_json(manifest_path, {**body, "runs": runs})
    return result


# ---- reading results ---------------------------------------------------------------------------


def load_cells(out_dir: str | os.PathLike) -> list[dict]:
    """Manifests of every finished cell under `out_dir` (any depth), sorted by cell id.

    Each manifest gets a `path` key (its Parquet file). A cell found twice
    (two sweep directories under one root) is listed once: the copy with more
    rows.
    """
    root = Path(out_dir)
    found: dict[str, dict] = {}
    for manifest_path in sorted(root.rglob("*.json")):
        if manifest_path.name.startswith("."):
            continue
        manifest = _read_json(manifest_path)
        if not manifest or manifest.get("format") != CELL_FORMAT:
            continue
        parquet = manifest_path.with_suffix(".parquet")
        if not parquet.exists():
            continue
        manifest = dict(manifest, path=str(parquet))
        prev = found.get(manifest["cell_id"])
        if prev is None or manifest.get("rows", 0) > prev.get("rows", 0):
            found[manifest["cell_id"]] = manifest
    return [found[k] for k in sorted(found)]


def load_sweeps(out_dir: str | os.PathLike) -> list[dict]:
    """Every sweep manifest (`sweeps/<name>.json`) under `out_dir`, sorted by name."""
    root = Path(out_dir)
    sweeps = []
    for path in sorted(root.rglob("sweeps/*.json")):
        manifest = _read_json(path)
        if manifest and manifest.get("format") == SWEEP_FORMAT:
            sweeps.append(dict(manifest, path=str(path)))
    return sorted(sweeps, key=lambda m: (m.get("name", ""), m["path"]))


def load_results(out_dir: str | os.PathLike) -> pd.DataFrame:
    """All rows of every finished cell under `out_dir`, with `cell_id` and the spec's columns.

    Cells in progress are left out. `status` is a plain string column. No
    finished cell gives an empty frame. A finished cell whose file is unreadable
    or fails its checksum raises a SweepError naming the file. The cells' manifests (specs, compute
    times) are `load_cells(out_dir)`; they are not put in `df.attrs`, which
    pandas deep-copies on every operation.
    """
    cells = load_cells(out_dir)
    frames = []
    for manifest in cells:
        problem = cell_problem(manifest, Path(manifest["path"]))
        if problem is not None:
            raise SweepError(f"{manifest['path']}: {problem}; rerun its sweep to compute the cell again")
        df = pd.read_parquet(manifest["path"])
        if len(df) != manifest.get("rows", len(df)):
            continue  # rewritten after its manifest was read: skip rather than mix
        if "status" in df.columns:
            df["status"] = df["status"].astype(str)
        frames.append(df)
    return pd.concat(frames, ignore_index=True, sort=False) if frames else pd.DataFrame()


# ---- command line -------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bivo sweep",
        description="Run sweep files: every cell of each grid, resumably (finished cells and parts are skipped).",
    )
    parser.add_argument("files", nargs="+", metavar="FILE.toml", help="sweep file(s)")
    parser.add_argument("--trials", type=int, metavar="N", help="trials per cell (overrides the files)")
    parser.add_argument("--chunk", type=int, metavar="N", help="trials per part (overrides the files)")
    parser.add_argument("--out", metavar="DIR", help="output directory (overrides the files)")
    parser.add_argument("--dry-run", action="store_true", help="list the cells and how far each is; compute nothing")
    parser.add_argument("--keep-going", action="store_true", help="go on with the other cells when one fails")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--ray", nargs="?", const="auto", metavar="ADDRESS",
                        help="compute the parts on a Ray cluster (pip install 'bivo_jax[ray]'): its address, "
                             "or alone (\"auto\") the cluster this machine runs, a new local one if none "
                             "(overrides [run] ray)")
    return parser


def _error(message: object) -> int:
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def sweep_main(argv: Sequence[str] | None = None, *, run_cell: RunCell | None = None) -> int:
    """`bivo sweep FILE.toml [FILE.toml …] [--trials N] [--chunk N] [--out DIR] [--dry-run] …`.

    Exit status 0 when every cell is finished, 1 when some failed
    (`--keep-going`), 2 on a bad sweep file or option, or a Ray cluster that cannot be used
    (`--ray`, `[run] ray`: Ray not installed, nothing answering at the address).
    """
    args = _parser().parse_args(argv)
    try:
        configs = [load_sweep(f, trials=args.trials, chunk=args.chunk, out=args.out) for f in args.files]
    except ValueError as exc:
        return _error(exc)
    # where the parts are computed: None (here), or a Ray cluster's address and what gave it;
    # a cluster that cannot be used stops the sweep before any output directory is made
    rays = [(args.ray, "--ray") if args.ray is not None else (config.ray, f"{file}: [run] ray")
            for file, config in zip(args.files, configs)]
    cluster = None
    if not args.dry_run and any(address for address, _ in rays):
        cluster = importlib.import_module("sweeps.cluster")  # imports no Ray itself
        for address, where in rays:
            if address:
                try:
                    cluster.check_reachable(address)
                except cluster.ClusterUnavailable as exc:
                    return _error(f"{where}: {exc}")
    try:
        for file, config in zip(args.files, configs):
            if not args.dry_run:
                check_output_dir(config.out, "--out" if args.out is not None else file)
    except ValueError as exc:
        return _error(exc)
    status = 0
    for config, (ray, where) in zip(configs, rays):
        if args.dry_run:
            print(f"{config.name}: {len(config.cells)} cells × {config.trials} trials "
                  f"(parts of {config.chunk}) -> {config.out}")
            for cell in config.cells:
                done, total = cell_progress(config.out, cell, config.trials, config.chunk)
                state = "finished" if cell_finished(config.out, cell, config.trials) else f"{done}/{total}"
                print(f"  {state:>13}  {cell.cell_id}")
                for path, problem in corrupt_files(config.out, cell, config.trials, config.chunk):
                    print(f"  {'corrupt':>13}  {path}: {problem}")
            continue
        print(f"{config.name}: {len(config.cells)} cells × {config.trials} trials -> {config.out}", flush=True)
        try:
            with (cluster.RayExecutor(ray, run_cell=run_cell) if ray else contextlib.nullcontext()) as executor:
                result = run_sweep(config, run_cell=run_cell, progress=not args.no_progress,
                                   keep_going=args.keep_going, executor=executor)
        except SweepError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except (cluster.ClusterUnavailable if cluster else ()) as exc:
            return _error(f"{where}: {exc}")
        rate = f", {result.trials_per_s:.1f} trials/s" if result.trials_computed else ""
        print(f"{config.name}: {result.computed} cells computed, {result.finished_before} already finished, "
              f"{len(result.failed)} failed; {result.trials_computed} trials in {result.elapsed_s:.1f} s{rate}")
        for cell_id, message in result.failed:
            print(f"  failed {cell_id}: {message}", file=sys.stderr)
        if result.failed:
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(sweep_main())
