"""The measurements behind docs/tune.md: the surrogate against the exact simulator, the
gradient estimators side by side, the exact objective's landscape over (m, k_scale) with
the optimiser's path on it, and the tuned parameters against the thesis' defaults and the
best point of a grid, on held-out trials.

    python -m sweeps.tune_study [--out DIR] [--batch N] [--grid N] [--grid-trials N]
                                [--steps N] [--step-trials N] [--eval-trials N] [--horizon S]

Stages, each written to DIR (default docs/tune):

1. `temperature.csv`, `fig_temperature.png`: on one batch of `--batch` trials, each
   relaxed term's largest per-trial distance from the exact one, and the gradient, at
   temperatures from 1 cm to 1 µm.
2. `estimators.csv`: at the thesis' parameters, d objective / d log(K/μ − 1) by the
   straight-through and relaxed surrogate, by Gaussian smoothing of the exact objective
   (antithetic pairs), and the reference slope (a least-squares line through the exact
   objective at 9 points ± 0.5 around it); with each one's cost in forward passes.
3. `landscape.csv`: the exact simulator (`api.run_cell`, real replans) at `--grid` gains
   K/μ, `--grid-trials` trials each (seed 2); and at three (m, k_scale) pairs of one gain,
   to show that the rows depend on the gain only.
4. `trajectory.csv`: `bivo tune`'s loop (`--steps` × `--step-trials` fresh trials, seed 0);
   stage 6, `trajectory_smoothing.csv`: the same loop with Gaussian smoothing of the exact
   objective (`tuner.Smoothing`, 2 antithetic pairs, σ = 0.25) as its gradient.
5. `comparison.csv`, `evaluation.parquet`: tuned (both ways), defaults and the grid's best on
   `--eval-trials` held-out trials (seed 1), paired.
7. with `--final-trials N`, `final_summary.csv`, `final_comparison.csv`: smoothing's tuned
   point, the grid's best and the defaults on N held-out trials each (seed 1), paired.
8. `fig_landscape.png`: the exact objective over (m, k_scale) (it is the landscape over
   the gain, drawn on the plane) with the optimiser's path; `study.json`: the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

LAM = 1.0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sweeps.tune_study", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/tune")
    ap.add_argument("--batch", type=int, default=8, help="trials of the fixed batch (stages 1-2)")
    ap.add_argument("--grid", type=int, default=7, help="gains K/mu on the grid")
    ap.add_argument("--grid-trials", type=int, default=300)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--step-trials", type=int, default=16)
    ap.add_argument("--eval-trials", type=int, default=500)
    ap.add_argument("--horizon", type=float, default=10.0, help="the surrogate's horizon, s")
    ap.add_argument("--learning-rate", type=float, default=0.3, help="Adam's learning rate")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--final-trials", type=int, default=0,
                    help="stage 7: held-out trials per setting of the final check (0: none)")
    ap.add_argument("--skip", default="", help="comma-separated stages to skip (1-6)")
    args = ap.parse_args(argv)

    import jax
    import pandas as pd

    from bivo_jax import results
    from bivo_jax.batch import SimConfig
    from bivo_jax.config import load_config
    from bivo_jax.params import Params
    from bivo_jax.scene import DEFAULT_SCENE
    from bivo_jax.tasks import PICK_AND_PLACE, stack_tasks
    from bivo_jax.tune import Surrogate, descend, make_optimizer, prepare_batch, to_unconstrained
    from bivo_jax.tune.run import build_tasks, check_tune, evaluate
    from bivo_jax.tune.tuner import mean_objective

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    skip = {int(s) for s in args.skip.split(",") if s}
    p = Params()
    run = load_config(None)
    ticks = int(round(args.horizon / p.tau))
    previous = json.load(open(out / "study.json")) if (out / "study.json").exists() else {}
    # a stage skipped keeps an earlier run's results
    study: dict = {**previous, **dict(machine=_machine(), horizon_s=args.horizon, lam=LAM)}
    z0 = to_unconstrained(p.m, p.k_scale)
    clock = time.perf_counter()

    def stamp(name):
        study.setdefault("wall_s", {})[name] = round(time.perf_counter() - clock, 1)
        print(f"[{time.perf_counter() - clock:7.1f} s] {name}", flush=True)
        json.dump(study, open(out / "study.json", "w"), indent=1, default=float)

    def batch_of(seed, ids):
        tasks = build_tasks("pick_and_place", run, p, seed, ids, args.workers)
        return prepare_batch(stack_tasks(tasks, 8), p, DEFAULT_SCENE.obstacles, np.float64)

    with jax.enable_x64(True):
        sur = Surrogate(SimConfig(mode=PICK_AND_PLACE), ticks, p.tau)
        fixed_batch = batch_of(0, range(10_000, 10_000 + args.batch))
        # 1. the relaxed terms against the exact ones, by temperature
        if 1 not in skip:
            rows = []
            for temp in (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 1e-5, 1e-6):
                t0 = time.perf_counter()
                loss, grad, terms = sur(z0, fixed_batch, LAM, temp)
                row = dict(temperature_m=temp, grad_log_gain_excess=float(grad[1]), wall_s=time.perf_counter() - t0,
                           objective_exact=mean_objective(terms, LAM, "exact"),
                           objective_relaxed=mean_objective(terms, LAM, "relaxed"))
                for k in ("time_s", "emergency_stops", "separation_short"):
                    row[f"max_abs_{k}"] = float(np.max(np.abs(terms[f"relaxed.{k}"] - terms[f"exact.{k}"])))
                rows.append(row)
                print(row, flush=True)
            temperature = pd.DataFrame(rows)
            results.write_csv(temperature, out / "temperature.csv")
            _plot_temperature(temperature, out / "fig_temperature.png")
            study["temperature"] = rows
            stamp("temperature curve")
        # 2. estimators at the thesis' parameters
        if 2 not in skip:
            est = []
            t0 = time.perf_counter()
            _, grad_st, _ = sur(z0, fixed_batch, LAM, 2e-3)
            est.append(dict(estimator="straight_through (T = 2 mm)", d_dz1=float(grad_st[1]),
                            wall_s=time.perf_counter() - t0))
            exact = lambda z: mean_objective(sur.values(z, fixed_batch, LAM, 2e-3)[1], LAM, "exact")
            exact(z0)  # compile
            t0 = time.perf_counter()
            offsets = np.linspace(-0.5, 0.5, 9)
            values = [exact(z0 + np.array([0, o])) for o in offsets]
            slope = float(np.polyfit(offsets, values, 1)[0])
            est.append(dict(estimator="reference: LSQ slope, 9 exact points in +-0.5", d_dz1=slope,
                            wall_s=time.perf_counter() - t0, forward_passes=9))
            rng = np.random.default_rng(0)
            for n, sigma in ((4, 0.25), (8, 0.25)):
                t0 = time.perf_counter()
                eps = rng.normal(size=n)
                g = np.mean([(exact(z0 + np.array([0, sigma * e])) - exact(z0 - np.array([0, sigma * e]))) / (2 * sigma) * e
                             for e in eps])
                est.append(dict(estimator=f"Gaussian smoothing, {n} antithetic pairs, sigma {sigma}", d_dz1=float(g),
                                wall_s=time.perf_counter() - t0, forward_passes=2 * n))
            estimators = pd.DataFrame(est)
            results.write_csv(estimators, out / "estimators.csv")
            study["estimators"] = est
            study["landscape_batch"] = dict(offsets=offsets.tolist(), objective=values)
            print(estimators, flush=True)
            stamp("estimators")
        # 4. the tuning loop
        if 4 not in skip:
            t0 = time.perf_counter()
            cfg = check_tune(dict(steps=args.steps, batch_trials=args.step_trials, horizon_s=args.horizon,
                                  hyper={"learning_rate": args.learning_rate}), p, "study")
            rows = descend(sur, lambda i: batch_of(0, range(i * args.step_trials, (i + 1) * args.step_trials)), z0,
                           args.steps, make_optimizer(cfg.optimizer, cfg.hyper), LAM, cfg.temperature,
                           lambda r: print({k: r[k] for k in ("step", "gain_ratio", "loss", "grad_log_gain_excess")},
                                           flush=True))
            trajectory = pd.DataFrame(rows)
            results.write_csv(trajectory, out / "trajectory.csv")
            study["tuning"] = dict(steps=args.steps, step_trials=args.step_trials, wall_s=time.perf_counter() - t0,
                                   hyper=cfg.hyper, tuned=rows[-1])
            stamp("tuning")
        # 6. the same loop with the baseline estimator: Gaussian smoothing of the exact objective
        if 6 not in skip:
            from bivo_jax.tune.tuner import Smoothing

            t0 = time.perf_counter()
            cfg = check_tune(dict(steps=args.steps, batch_trials=args.step_trials, horizon_s=args.horizon,
                                  hyper={"learning_rate": args.learning_rate}), p, "study")
            smooth = Smoothing(sur, sigma=0.25, pairs=2)
            rows = descend(smooth, lambda i: batch_of(0, range(i * args.step_trials, (i + 1) * args.step_trials)),
                           z0, args.steps, make_optimizer(cfg.optimizer, cfg.hyper), LAM, cfg.temperature,
                           lambda r: print({k: r[k] for k in ("step", "gain_ratio", "loss", "grad_log_gain_excess")},
                                           flush=True))
            results.write_csv(pd.DataFrame(rows), out / "trajectory_smoothing.csv")
            study["tuning_smoothing"] = dict(steps=args.steps, step_trials=args.step_trials, sigma=0.25, pairs=2,
                                             wall_s=time.perf_counter() - t0, tuned=rows[-1])
            stamp("tuning by smoothing")
    # 3. the exact landscape (real replans)
    if 3 not in skip:
        gains = 1 + np.exp(np.linspace(math.log(0.002), math.log(2.0), args.grid))
        cfg = check_tune(dict(eval_seed=2, eval_trials=args.grid_trials), p, "study")
        settings = {f"gain={g:.5g}": (p.m, g / (1 + p.m)) for g in gains}
        g_ref = 1 + p.m  # the thesis' gain, by three (m, k_scale) pairs
        settings.update({"defaults": (p.m, p.k_scale), "same gain m=0.2": (0.2, g_ref / 1.2),
                         "same gain m=0.002": (0.002, g_ref / 1.002)})
        df, _ = evaluate(run, cfg, {}, settings, workers=args.workers)
        df["gain_ratio"] = df["k_scale"] * (1 + df["m"])
        land = df.groupby("setting", sort=False).agg(m=("m", "first"), k_scale=("k_scale", "first"),
                                                     gain_ratio=("gain_ratio", "first"),
                                                     objective=("objective", "mean"),
                                                     objective_sd=("objective", "std"),
                                                     completion_time_s=("completion_time_s", "mean"),
                                                     task_error=("task_error", "mean"),
                                                     emergency_stops=("emergency_stops", "mean"),
                                                     n=("objective", "size")).reset_index()
        land["objective_ci"] = 1.96 * land["objective_sd"] / np.sqrt(land["n"])
        # each grid point against the defaults on the same trials: the landscape's shape, without the
        # trials' own spread
        from bivo_jax.stats import paired_difference

        paired = [paired_difference(df, "setting", name, "defaults", "objective") for name in land["setting"]]
        land["diff_vs_defaults"] = [r["mean_diff"] for r in paired]
        land["diff_ci_low"] = [r["ci_low"] for r in paired]
        land["diff_ci_high"] = [r["ci_high"] for r in paired]
        results.write_csv(land, out / "landscape.csv")
        same = df[df["setting"].isin(["defaults", "same gain m=0.2", "same gain m=0.002"])]
        cols = ["status", "completion_time_s", "emergency_stops", "unresolved_deadlocks", "min_separation_m"]
        by = {name: g.sort_values("trial")[cols].reset_index(drop=True) for name, g in same.groupby("setting")}
        # K = k_scale · mu · (1 + m) rounds differently for each pair: rows may differ by a tick
        study["same_gain_vs_defaults"] = {
            name: dict(rows_identical=float(np.mean(np.all(by[name].to_numpy() == by["defaults"].to_numpy(), axis=1))),
                       max_abs_time_s=float(np.max(np.abs(by[name]["completion_time_s"]
                                                          - by["defaults"]["completion_time_s"]))))
            for name in by if name != "defaults"}
        study["landscape"] = land.to_dict("records")
        study["grid_trials_total"] = int(len(df[df["setting"].str.startswith("gain=")]))
        print(land, flush=True)
        stamp("landscape")
    elif (out / "landscape.csv").exists():  # skipped: the landscape of an earlier run (the exact simulator's)
        study["landscape"] = pd.read_csv(out / "landscape.csv").to_dict("records")
        study["grid_trials_total"] = int(sum(r["n"] for r in study["landscape"] if r["setting"].startswith("gain=")))
        if "same_gain_vs_defaults" in previous:
            study["same_gain_vs_defaults"] = previous["same_gain_vs_defaults"]
    # 5. held-out comparison
    if 5 not in skip and "landscape" in study and "tuning" in study:
        land = pd.DataFrame(study["landscape"])
        grid = land[land["setting"].str.startswith("gain=")]
        best = grid.loc[grid["objective"].idxmin()]
        tuned = study["tuning"]["tuned"]
        cfg = check_tune(dict(eval_seed=1, eval_trials=args.eval_trials), p, "study")
        settings = {"tuned": (tuned["m"], min(tuned["k_scale"], 100.0)), "grid_best": (best["m"], best["k_scale"]),
                    "defaults": (p.m, p.k_scale)}
        if "tuning_smoothing" in study:
            ts = study["tuning_smoothing"]["tuned"]
            settings["tuned_smoothing"] = (ts["m"], min(ts["k_scale"], 100.0))
        df, comparison = evaluate(run, cfg, {}, settings, workers=args.workers)
        from bivo_jax.stats import paired_table

        comparison = pd.concat([comparison, paired_table(df, "setting", [("tuned", "grid_best"),
                                                                         ("tuned_smoothing", "grid_best")],
                                                         ["objective", "completion_time_s", "task_error"])])
        results.write_results(df, out, stem="evaluation")
        results.write_csv(comparison, out / "comparison.csv")
        summary = df.groupby("setting").agg(objective=("objective", "mean"), sd=("objective", "std"),
                                            n=("objective", "size"), task_error=("task_error", "mean"),
                                            completion_time_s=("completion_time_s", "mean")).reset_index()
        summary["ci"] = 1.96 * summary["sd"] / np.sqrt(summary["n"])
        study["heldout"] = summary.to_dict("records")
        study["comparison"] = comparison.to_dict("records")
        study["trials_simulated"] = dict(tuner=args.steps * args.step_trials, grid=study["grid_trials_total"])
        print(summary, flush=True)
        print(comparison, flush=True)
        stamp("held-out comparison")
    # 7. the final check at the size: smoothing's tuned point, the grid's best, the defaults
    if args.final_trials and "tuning_smoothing" in study and "landscape" in study:
        from bivo_jax.stats import paired_table

        land = pd.DataFrame(study["landscape"])
        grid = land[land["setting"].str.startswith("gain=")]
        best = grid.loc[grid["objective"].idxmin()]
        ts = study["tuning_smoothing"]["tuned"]
        cfg = check_tune(dict(eval_seed=1, eval_trials=args.final_trials), p, "study")
        settings = {"tuned_smoothing": (ts["m"], ts["k_scale"]), "grid_best": (best["m"], best["k_scale"]),
                    "defaults": (p.m, p.k_scale)}
        df, comparison = evaluate(run, cfg, {}, settings, workers=args.workers)
        metrics = ["objective", "completion_time_s", "task_error", "emergency_stops", "unresolved_deadlocks"]
        comparison = pd.concat([comparison, paired_table(df, "setting", [("tuned_smoothing", "grid_best")], metrics)])
        results.write_csv(comparison, out / "final_comparison.csv")
        summary = df.groupby("setting").agg(objective=("objective", "mean"), sd=("objective", "std"),
                                            n=("objective", "size"), task_error=("task_error", "mean"),
                                            completion_time_s=("completion_time_s", "mean")).reset_index()
        summary["ci"] = 1.96 * summary["sd"] / np.sqrt(summary["n"])
        results.write_csv(summary, out / "final_summary.csv")
        study["final"] = dict(summary=summary.to_dict("records"), comparison=comparison.to_dict("records"))
        print(summary, flush=True)
        stamp("final check")
    if "landscape" in study:
        traj = pd.read_csv(out / "trajectory.csv") if (out / "trajectory.csv").exists() else None
        _plot_landscape(pd.DataFrame(study["landscape"]), traj, out / "fig_landscape.png")
    stamp("done")
    return 0


def _machine() -> str:
    from bivo_jax.machine import machine_label

    return machine_label()


def _plot_temperature(df, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, label in (("emergency_stops", "e-stops"), ("separation_short", "separation shortfall"),
                     ("time_s", "completion time, s")):
        ax[0].loglog(df["temperature_m"], np.maximum(df[f"max_abs_{k}"], 1e-18), "o-", label=label)
    ax[0].set_xlabel("temperature T, m")
    ax[0].set_ylabel("largest |relaxed − exact| per trial")
    ax[0].legend()
    ax[0].set_title("relaxed terms → exact as T → 0")
    ax[1].semilogx(df["temperature_m"], df["grad_log_gain_excess"], "o-")
    ax[1].set_xlabel("temperature T, m")
    ax[1].set_ylabel("d objective / d log(K/μ − 1)")
    ax[1].set_title("the gradient by temperature")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _plot_landscape(land, traj, path):
    import matplotlib
    from pandas import read_csv as pd_read

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = land[land["setting"].str.startswith("gain=")].sort_values("gain_ratio")
    paired = "diff_vs_defaults" in grid.columns
    x = np.log(grid["gain_ratio"].to_numpy() - 1)
    y = grid["diff_vs_defaults" if paired else "objective"].to_numpy()
    label = "exact objective − defaults', s (paired)" if paired else "exact objective, s"
    ms = np.geomspace(1e-3, 1.0, 300)
    ks = np.geomspace(0.5, 3.0, 300)
    mm, kk = np.meshgrid(ms, ks)
    gain = kk * (1 + mm)
    zz = np.where(gain > 1, np.interp(np.log(np.maximum(gain - 1, 1e-12)), x, y, left=np.nan, right=np.nan), np.nan)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.6))
    pcm = ax[0].pcolormesh(mm, kk, zz, shading="auto", cmap="viridis")
    fig.colorbar(pcm, ax=ax[0], label=label)
    ax[0].contour(mm, kk, gain, levels=sorted(set(np.round(grid["gain_ratio"], 4))), colors="w", linewidths=0.4)
    ax[0].contour(mm, kk, gain, levels=[1.0], colors="k", linewidths=1.5)
    ax[0].plot(0.02, 1.0, "r*", ms=14, label="thesis (m = 0.02, k_scale = 1)")
    smooth = path.parent / "trajectory_smoothing.csv"
    smooth = pd_read(smooth) if smooth.exists() else None
    for t, color, name in ((traj, "orange", "straight-through"), (smooth, "magenta", "smoothing")):
        if t is not None:
            ax[0].plot(t["m"], t["k_scale"], "o-", color=color, ms=4, lw=1.5, label=f"optimiser path ({name})")
            ax[0].plot(t["m"].iloc[-1], t["k_scale"].iloc[-1], "s", color=color, ms=8)
    best = grid.loc[grid["objective"].idxmin()]
    ax[0].plot(best["m"], best["k_scale"], "wD", ms=7, label="grid's best")
    ax[0].set_xscale("log")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("m")
    ax[0].set_ylabel("k_scale")
    ax[0].set_title("over (m, k_scale): constant along k_scale (1 + m) = K/μ\n(white: the grid's gains; black: K/μ = 1)",
                    fontsize=9)
    ax[0].legend(loc="upper right", fontsize=7)
    if paired:
        ax[1].errorbar(grid["gain_ratio"] - 1, y, yerr=[y - grid["diff_ci_low"], grid["diff_ci_high"] - y], fmt="o-",
                       label="grid − defaults (95 % bootstrap CI)")
        ax[1].axhline(0, color="gray", lw=0.8)
    else:
        ax[1].errorbar(grid["gain_ratio"] - 1, y, yerr=grid["objective_ci"], fmt="o-", label="grid (exact simulator)")
    for t, color, name in ((traj, "orange", "straight-through"), (smooth, "magenta", "smoothing")):
        if t is not None:
            ax[1].axvline(t["gain_ratio"].iloc[-1] - 1, color=color, label=f"tuned ({name})")
    ax[1].axvline(0.02, color="r", ls=":", label="thesis")
    ax[1].set_xscale("log")
    ax[1].set_xlabel("K/μ − 1 = k_scale (1 + m) − 1")
    ax[1].set_ylabel(label)
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
