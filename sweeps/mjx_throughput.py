"""Volumetric (MJX) arms beside point arms: trial-ticks/s of the same trials, one run.

    python -m sweeps.mjx_throughput --sizes 100000 --precision float32
    python -m sweeps.mjx_throughput --sizes 1000 --iters 200 --warm 100       # a CPU smoke run
    python -m sweeps.mjx_throughput --sizes 10000 --every 1,5,10,20 --arms capsule
    python -m sweeps.mjx_throughput --sizes 1000 --arms mjx,actuated --substeps 10,1 --full

Builds the default pick-and-place trials of `sweeps.gpu_throughput` (straight legs, vectorised),
then, for each size and arm configuration in turn, on the same device: the compile time and the
steady-state trial-ticks/s over `--iters` loop iterations past `--warm` (as `gpu_throughput`'s
steady measurement; no replans served). Configurations (`--arms`, comma-separated):

| name      | arm model                                                        |
|-----------|------------------------------------------------------------------|
| `point`   | point arms (docs/model.md): the baseline                          |
| `mjx`     | MJX arms, point prediction: the point rules plus volumetric metrics |
| `capsule` | MJX arms, capsule prediction: the rules see the shafts           |
| `actuated`| MJX arms, point prediction, position servos stepped by `mjx.step` (`--substeps` a sample) |

Prints one JSON line per size, configuration, `--every` (MJX sample period, ticks) and, for
`actuated`, `--substeps`, with `ratio_to_point`: its trial-ticks/s over point arms' at that size
(the issue's target: capsule ≥ 0.25 at 10⁵ trials on one GPU). `--full` also runs every trial to
its end (`runner.simulate`, the stand-in replanner) and reports the wall time and the volumetric
columns' means (the tip lags' too, for `actuated`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

# name: (prediction, actuated), None for point arms
CONFIGS = {"point": None, "mjx": ("point", False), "capsule": ("capsule", False), "actuated": ("point", True)}


def _arm_model(name: str, every: int, substeps):
    from bivo_jax.core.mjx_arms import MjxArms

    if CONFIGS[name] is None:
        return None
    prediction, actuated = CONFIGS[name]
    return MjxArms.load(prediction=prediction, sample_every=every, actuated=actuated, substeps=substeps)


def measure(b: int, name: str, every: int, precision: str, iters: int, warm: int, full: bool,
            substeps=None) -> dict:
    import jax

    from bivo_jax import batch, runner
    from bivo_jax.api import VOLUMETRIC_COLUMNS
    from bivo_jax.params import Params

    from .gpu_throughput import RETREAT_STRAIGHT, _steady, _trials

    p = Params()
    arrs, sc = _trials(b, p.n_objects)
    prec = runner.resolve_precision(precision)
    arms = _arm_model(name, every, substeps)
    out = {"trials": b, "arms": name, "sample_every": every if arms is not None else None,
           "substeps": arms.substeps if arms is not None and arms.actuated else None, "precision": prec,
           "device": jax.devices()[0].device_kind}
    with runner._x64(prec):
        cfg = batch.SimConfig(mode=arrs.mode)
        sp, tasks, cfg, state = runner._prepare(arrs, p, sc.obstacles, np.dtype(prec), cfg, arms=arms)
        out["state_bytes_per_trial"] = sum(x.nbytes for x in jax.tree.leaves(state)) / b
        n_dev = runner.devices_for(b)
        cfg, state, tasks, _ = runner._split(cfg, state, tasks, np.arange(b), n_dev)
        out["devices"] = n_dev
    out.update(_steady(cfg, sp, tasks, state, prec, iters, warm, b))
    if full:
        t0 = time.perf_counter()
        fin = runner.simulate(arrs, p, obstacles=sc.obstacles, replanner=RETREAT_STRAIGHT, precision=prec, arms=arms)
        wall = time.perf_counter() - t0
        end = np.asarray(fin["end_tick"], np.int64)
        out.update({"full_run_s": round(wall, 2), "full_trial_ticks_per_s": float(end.sum()) / wall,
                    "mean_completion_s": float(end.mean()) * p.tau,
                    "collisions_arm_arm": float(np.mean(fin["collisions_arm_arm"]))})
        for k in VOLUMETRIC_COLUMNS:
            if k in fin:
                out[k] = float(np.mean(fin[k]))
        if "tip_lag_max_m" in fin:
            out["tip_lag_max_m_max"] = float(np.max(fin["tip_lag_max_m"]))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,100000", help="batch sizes, comma-separated")
    ap.add_argument("--arms", default="point,mjx,capsule", help=f"configurations: {', '.join(CONFIGS)}")
    ap.add_argument("--every", default="10", help="MJX sample periods (ticks) to try, comma-separated")
    ap.add_argument("--substeps", default="", help="actuated: mjx.step calls a sample to try, comma-separated "
                                                    "(default: sample_every, one a tick)")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--warm", type=int, default=1500)
    ap.add_argument("--full", action="store_true", help="also run every trial to its end")
    args = ap.parse_args(argv)
    names = [n for n in args.arms.split(",") if n]
    for n in names:
        if n not in CONFIGS:
            ap.error(f"--arms: {n!r} is not one of {', '.join(CONFIGS)}")
    everies = [int(e) for e in args.every.split(",") if e]
    substeps = [int(n) for n in args.substeps.split(",") if n] or [None]
    for b in (int(s) for s in args.sizes.split(",") if s):
        base = None
        for n in names:
            for every in (everies if CONFIGS[n] is not None else everies[:1]):
                for sub in (substeps if CONFIGS[n] is not None and CONFIGS[n][1] else [None]):
                    row = measure(b, n, every, args.precision, args.iters, args.warm, args.full, sub)
                    if n == "point":
                        base = row["trial_ticks_per_s"]
                    row["ratio_to_point"] = round(row["trial_ticks_per_s"] / base, 3) if base else None
                    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
