"""A soak: many randomized trials of every scenario and model, each checked for sanity.

    python -m sweeps.soak --trials N --out DIR [--seed S] [--chunk C] [--workers W] [--no-progress]

Cells: every scenario (`bivo_jax.scenarios.SCENARIOS`) with the models that run on it
(`vo` and `independent` everywhere; `hcsm` and `sequential` on pick_and_place, the one
scenario with objects and a bowl). Each cell's N trials go in chunks of C; each chunk
draws its own seed, velocity function and reset point from `--seed`. Every row must:

| check        | what                                                                 |
|--------------|----------------------------------------------------------------------|
| final status | `status` is a final status (never running or suspended)              |
| in time      | `completion_time_s <= max_time`                                       |
| no NaN       | no numeric column holds a NaN                                         |
| VO safe      | `collisions_arm_arm == 0` for the `vo` model                          |

Each chunk is a sweep cell's part (`sweeps.runner.make_cell`: the chunk's model, scenario,
seed and draws) written atomically to `DIR/parts/` as soon as it is computed; a rerun with
the same options reads the chunks already there (checked as `bivo sweep` checks its parts)
and computes only the rest. Then it writes `DIR/rows.parquet` (every row, with the chunk's
draws) and `DIR/summary.csv` (one line per cell: trials, status counts, failures of each
check), prints the summary, and exits 0 when every check holds, else 1; a bad option exits 2
before anything is computed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from bivo_jax.core.registry import VELOCITY_FUNCTIONS
from bivo_jax.io import check_output_dir
from bivo_jax.params import RESET_POINTS
from bivo_jax.status import FINAL_STATUSES

MODELS_EVERYWHERE = ("vo", "independent")
MODELS_WITH_OBJECTS = ("hcsm", "sequential")
CHECKS = ("not_final", "over_time", "nan", "vo_collisions")


def soak_cells() -> list[tuple[str, str]]:
    """(scenario, model) of every cell of the soak."""
    from bivo_jax.scenarios import SCENARIOS

    cells = [(scenario, model) for scenario in SCENARIOS for model in MODELS_EVERYWHERE]
    return cells + [("pick_and_place", model) for model in MODELS_WITH_OBJECTS]


def chunk_draws(seed: int, n_chunks: int) -> list[dict]:
    """The randomized part of each chunk: its sweep seed, velocity function and reset point."""
    rng = np.random.default_rng(seed)
    return [{"seed": int(rng.integers(0, 2**31)), "velocity_function": str(rng.choice(tuple(VELOCITY_FUNCTIONS))),
             "reset_point": str(rng.choice(RESET_POINTS))} for _ in range(n_chunks)]


def check_rows(df: pd.DataFrame) -> pd.DataFrame:
    """One boolean column per check, True where a row fails it."""
    numeric = df.select_dtypes(include="number")
    return pd.DataFrame({
        "not_final": ~df["status"].astype(str).isin(FINAL_STATUSES),
        "over_time": ~(df["completion_time_s"] <= df["max_time"]),
        "nan": numeric.isna().any(axis=1),
        "vo_collisions": (df["model"] == "vo") & (df["collisions_arm_arm"] != 0),
    })


def summarize_soak(df: pd.DataFrame) -> pd.DataFrame:
    """One line per (scenario, model): trials, status counts, failures of each check."""
    failed = check_rows(df)
    lines = []
    for (scenario, model), rows in df.groupby(["scenario", "model"], sort=False):
        counts = rows["status"].astype(str).value_counts()
        bad = failed.loc[rows.index]
        lines.append({"scenario": scenario, "model": model, "trials": len(rows),
                      **{s: int(counts.get(s, 0)) for s in FINAL_STATUSES},
                      **{c: int(bad[c].sum()) for c in CHECKS}})
    return pd.DataFrame(lines)


def run_soak(trials: int, chunk: int, seed: int, workers: int | None, progress: bool, out: Path,
             run=None) -> pd.DataFrame:
    """Every row of the soak (see the module docstring); chunks already in `out`/parts are read.
    run: what computes a chunk, `api.run_cell`'s signature (default: `api.run_cell` with `workers`)."""
    from functools import partial

    from tqdm.auto import tqdm

    from bivo_jax.api import run_cell
    from sweeps.runner import compute_part, make_cell, part_path, part_problem, part_ranges, read_part, write_part

    ranges = part_ranges(trials, chunk)
    draws = chunk_draws(seed, len(ranges))
    frames = []
    with tqdm(total=trials * len(soak_cells()), unit="trial", desc="soak", disable=not progress,
              dynamic_ncols=True) as bar:
        for scenario, model in soak_cells():
            bar.set_postfix_str(f"{model}/{scenario}")
            for (lo, hi), draw in zip(ranges, draws):
                cell = make_cell(model, scenario, draw["seed"], {k: draw[k] for k in ("velocity_function", "reset_point")},
                                 {})
                path = part_path(Path(out) / "parts", cell, lo, hi)
                if part_problem(path, cell, lo, hi) is None:
                    frames.append(read_part(path))
                else:
                    df, wall = compute_part(run or partial(run_cell, workers=workers), cell, lo, hi)
                    write_part(Path(out) / "parts", cell, lo, hi, df, wall)
                    frames.append(df)
                bar.update(hi - lo)
    return pd.concat(frames, ignore_index=True, sort=False)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sweeps.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=200, metavar="N", help="trials per cell (default 200)")
    parser.add_argument("--chunk", type=int, default=100, metavar="C", help="trials per draw (default 100)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the draws (default 0)")
    parser.add_argument("--workers", type=int, metavar="W", help="planning processes (default: automatic)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        for name in ("trials", "chunk"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name}: {name} = {getattr(args, name)}: must be >= 1")
        if args.seed < 0 or (args.workers is not None and args.workers < 1):
            raise ValueError(f"--seed/--workers: seed = {args.seed}, workers = {args.workers}: must be >= 0 and >= 1")
        out = check_output_dir(args.out, "--out")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from bivo_jax import results, xla_cache

    xla_cache.enable()
    start = time.perf_counter()
    df = run_soak(args.trials, args.chunk, args.seed, args.workers, not args.no_progress, out)
    summary = summarize_soak(df)
    results.write_results(df, out, stem="rows")
    results.write_csv(summary, Path(out) / "summary.csv")
    print(summary.to_string(index=False))
    failures = int(summary[list(CHECKS)].to_numpy().sum())
    print(f"\n{len(df)} trials in {time.perf_counter() - start:.0f} s; {failures} check failures -> {out}")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
