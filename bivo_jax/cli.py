"""The `bivo` command.

    bivo run [--trials N] [--seed S] [--velocity-function {step,quadratic,natlog}]
             [--reset-point {first,last}] [--slow-hysteresis {off,encounter}]
             [--deadlock-resolution {thesis,swap,defer,defer_swap}] [--preset {thesis,recommended}]
             [--objects N] [--out DIR]
             [--config FILE.toml] [--workers N] [--batch-size N] [--devices N] [--no-progress]

`bivo run` builds a `RunConfig` (config file, then command-line options on
top), runs `bivo_jax.api.run_pick_and_place`, prints the summary and the final
status counts, and writes `trials.parquet`, `trials.csv`, `summary.csv` and
`status_counts.csv` into the output directory. A bad configuration, or an
output directory that cannot be written, exits with status 2 and a one-line
`error: ...` on stderr before anything is computed. Should writing fail after
the trials are computed, the tables go to a fresh temporary directory, which
the error names (exit status 1).

    bivo tune [--config FILE.toml] [--steps N] [--batch-trials N] [--eval-trials N]
              [--optimizer NAME] [--learning-rate LR] [--safety-weight L] [--scenario S]
              [--seed S] [--out DIR] [--workers N] [--no-progress]

`bivo tune` tunes natlog's m and k_scale by gradient descent over fresh trials, the
gradient from the surrogate of `bivo_jax.tune` (docs/tune.md; by default Gaussian
smoothing of its exact objective): the config file's `[tune]` table, then
the options given; it writes `trajectory.*`, `evaluation.*`, `comparison.csv` and
`tuned.toml` into the output directory. Bad input exits with status 2 and one
`error: ...` line naming the field, before anything is computed.

    bivo bench [--sizes B,B,...] [--precision {auto,float32,float64}] [--quick]
               [--out FILE.json] [--markdown [FILE.md]] [--skip-planning] [--skip-e2e]
               [--oracle-trials K] [--e2e-trials N] ...

`bivo bench` measures simulator, oracle, planning and end-to-end throughput
(`bivo_jax.bench`, issue 4), prints a table and writes a JSON report.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

from bivo_jax.config import RunConfig, load_config
from bivo_jax.core.registry import VELOCITY_FUNCTIONS
from bivo_jax.io import check_output_dir
from bivo_jax.params import DEADLOCK_RESOLUTIONS, MAX_OBJECTS, PRESETS, RESET_POINTS, SLOW_HYSTERESES


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bivo", description="Batch evaluator of the two-arm velocity-obstacle framework."
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = commands.add_parser(
        "run",
        help="run a pick-and-place sweep",
        description="Run a pick-and-place sweep. Options given here override the config file.",
    )
    # Defaults are None so that only options actually given override the config file;
    # the effective defaults live in RunConfig / Params.
    run.add_argument("--trials", type=int, metavar="N", help="number of trials (default 1000)")
    run.add_argument("--seed", type=int, metavar="S", help="sweep seed (default 0)")
    run.add_argument("--velocity-function", choices=VELOCITY_FUNCTIONS, help="default natlog")
    run.add_argument("--reset-point", choices=RESET_POINTS, help="default first")
    run.add_argument("--slow-hysteresis", choices=SLOW_HYSTERESES,
                     help="keep the slowed arm while its encounter continues (default off)")
    run.add_argument("--deadlock-resolution", choices=DEADLOCK_RESOLUTIONS,
                     help="a deadlock whose held arm's goal lies inside the volume: unresolved (thesis), the "
                          "stopped arm replanned (swap), the object deferred (defer), defer where it can and "
                          "swap elsewhere (defer_swap); docs/model.md §6.11; default thesis")
    run.add_argument("--preset", choices=tuple(PRESETS),
                     help="named parameter values under the config file's and these options (docs/model.md "
                          "§6.13): thesis (the defaults) or recommended")
    run.add_argument("--objects", type=int, metavar="N", help=f"objects per trial, 1 to {MAX_OBJECTS} (default 6)")
    run.add_argument("--out", metavar="DIR", help="output directory (default runs/latest)")
    run.add_argument("--config", metavar="FILE.toml", help="TOML config file")
    run.add_argument("--workers", type=int, metavar="N", help="host planning processes (default: automatic)")
    run.add_argument("--batch-size", type=int, metavar="N",
                     help="the most trials simulated at once (default: 4096 on the CPU, 131072 per GPU used)")
    run.add_argument("--devices", type=int, metavar="N",
                     help="split each batch over at most N devices (default: all; on the CPU one per core)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    bench = commands.add_parser(
        "bench",
        help="measure throughput: simulator, NumPy oracle, planning, end to end",
        description="Measure simulator, oracle, planning and end-to-end throughput (docs/benchmarks.md).",
    )
    importlib.import_module("bivo_jax.bench").add_arguments(bench)
    tune = commands.add_parser(
        "tune",
        help="tune natlog's m and k_scale by gradient, then check them with the exact simulator",
        description="Tune natlog's m and k_scale by gradient descent over fresh trials of the surrogate "
                    "(docs/tune.md). "
                    "Options given here override the config file's [tune] table.",
    )
    tune.add_argument("--config", metavar="FILE.toml", help="TOML config file ([params], [scene], [planner], [tune])")
    tune.add_argument("--steps", type=int, metavar="N", help="optimizer steps (default 40)")
    tune.add_argument("--batch-trials", type=int, metavar="N", help="fresh trials per step (default 32)")
    tune.add_argument("--eval-trials", type=int, metavar="N", help="held-out trials per setting (default 1000)")
    tune.add_argument("--optimizer", metavar="NAME", help="an optax optimizer (default adam)")
    tune.add_argument("--learning-rate", type=float, metavar="LR", help="the optimizer's learning_rate")
    tune.add_argument("--safety-weight", type=float, metavar="L", help="lambda of time + lambda x penalty (default 1)")
    tune.add_argument("--scenario", metavar="S", help="pick_and_place (default), double_intersection, ...")
    tune.add_argument("--horizon", type=float, metavar="SECONDS", help="the surrogate's horizon (default 15 s)")
    tune.add_argument("--seed", type=int, metavar="S", help="training trials' seed (default 0)")
    tune.add_argument("--eval-seed", type=int, metavar="S", help="held-out trials' seed (default 1)")
    tune.add_argument("--out", metavar="DIR", help="output directory (default runs/tune)")
    tune.add_argument("--workers", type=int, metavar="N", help="host planning processes (default: automatic)")
    tune.add_argument("--no-progress", action="store_true", help="no progress bar")
    commands.add_parser("sweep", help="run a TOML sweep grid (bivo sweep FILE.toml --help)", add_help=False)
    commands.add_parser("report", help="Markdown/HTML report from sweep results (bivo report DIR --help)",
                        add_help=False)
    return parser


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of `bivo run`: the config file, then the options given."""
    return load_config(
        args.config,
        params={
            "velocity_function": args.velocity_function,
            "reset_point": args.reset_point,
            "slow_hysteresis": args.slow_hysteresis,
            "deadlock_resolution": args.deadlock_resolution,
            "n_objects": args.objects,
            "preset": args.preset,
        },
        run={
            "n_trials": args.trials,
            "seed": args.seed,
            "out": args.out,
            "workers": args.workers,
            "batch_size": args.batch_size,
            "devices": args.devices,
        },
    )


def _error(message: object) -> int:
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def _run(args: argparse.Namespace) -> int:
    from bivo_jax import results

    start = time.perf_counter()
    try:
        config = config_from_args(args)
        if config.devices is not None:  # more devices than JAX has: say so before planning anything
            importlib.import_module("bivo_jax.runner").devices_for(0, config.devices)
        check_output_dir(config.out, "--out" if args.out is not None or args.config is None else args.config)
    except ValueError as exc:
        return _error(exc)
    p = config.params
    print(
        f"bivo run: {config.n_trials} trials, seed {config.seed}, scene {config.scene.name}, "
        f"{p.velocity_function}/{p.reset_point}, {p.n_objects} objects"
        + (f", preset {args.preset}" if args.preset else "") + f" -> {config.out}",
        flush=True,
    )

    # Imported here: the api pulls in JAX and OMPL, which `bivo --help` doesn't need.
    importlib.import_module("bivo_jax.xla_cache").enable()
    api = importlib.import_module("bivo_jax.api")
    df = api.run_pick_and_place(config, progress=not args.no_progress)

    by = ["model"] if "model" in df.columns else None
    summary = results.summarize(df, by=by)
    counts = results.status_counts(df, by=by)
    print(results.format_summary(summary, counts))

    try:
        paths = _write_run(results, df, summary, counts, Path(config.out))
    except OSError as exc:
        # the rows took the whole run to compute: keep them where they can be written
        saved = _write_run(results, df, summary, counts, Path(tempfile.mkdtemp(prefix="bivo-run-")))
        print(f"error: {config.out}: cannot write the results ({exc.strerror or exc}); "
              f"they are in {saved['parquet'].parent} instead", file=sys.stderr)
        return 1
    print()
    print(f"wrote {', '.join(str(path) for path in paths.values())}")
    print(f"wall time {time.perf_counter() - start:.1f} s")
    return 0


def _tune(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    run_mod = importlib.import_module("bivo_jax.tune.run")
    overrides = {"steps": args.steps, "batch_trials": args.batch_trials, "eval_trials": args.eval_trials,
                 "optimizer": args.optimizer, "safety_weight": args.safety_weight, "scenario": args.scenario,
                 "horizon_s": args.horizon, "seed": args.seed, "eval_seed": args.eval_seed, "out": args.out}
    try:
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers = {args.workers!r}: must be an integer >= 1")
        data = importlib.import_module("bivo_jax.config").read_toml(args.config) if args.config else {}
        if args.learning_rate is not None:
            overrides["hyper"] = {**data.get("tune", {}).get("hyper", {"learning_rate": 0.2}),
                                  "learning_rate": args.learning_rate}
        run, cfg, given = run_mod.load_tune_config(args.config, tune=overrides)
    except ValueError as exc:
        return _error(exc)
    print(f"bivo tune: {cfg.steps} steps x {cfg.batch_trials} trials of {cfg.scenario} (seed {cfg.seed}), "
          f"{cfg.optimizer} {cfg.hyper}, lambda {cfg.safety_weight}, then {cfg.eval_trials} held-out trials "
          f"(seed {cfg.eval_seed}) -> {cfg.out}", flush=True)
    importlib.import_module("bivo_jax.xla_cache").enable()
    run_mod.tune(run, cfg, given, progress=not args.no_progress, workers=args.workers)
    print(f"wall time {time.perf_counter() - start:.1f} s")
    return 0


def _write_run(results, df, summary, counts, out: Path) -> dict[str, Path]:
    paths = results.write_results(df, out, stem="trials")
    paths["summary"] = results.write_csv(summary, out / "summary.csv")
    paths["status_counts"] = results.write_csv(counts, out / "status_counts.csv")
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    # `sweep` and `report` parse their own options
    if argv and argv[0] == "sweep":
        if not {"-h", "--help"} & set(argv[1:]):
            importlib.import_module("bivo_jax.xla_cache").enable()
        return importlib.import_module("sweeps.runner").sweep_main(argv[1:])
    if argv and argv[0] == "report":
        return importlib.import_module("bivo_jax.report").report_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "run":
        return _run(args)
    if args.command == "tune":
        return _tune(args)
    if args.command == "bench":
        args.invocation = ["bivo", *argv]
        return importlib.import_module("bivo_jax.bench").run_from_args(args)
    parser.print_help(sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
