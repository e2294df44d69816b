"""How coarse may MJX's sample period k be? Collision episodes at k against k = 1, trial by trial.

    python -m sweeps.mjx_every --trials 64 --every 1,5,10,20,50 --models vo,independent

Runs the same straight-leg pick-and-place trials (`sweeps.gpu_throughput.vector_trials`, the
stand-in replanner) to their ends with MJX arms (point prediction: the arms' motion is the
point model's whatever k, so the episodes of every k are of one motion) for each k, and prints
one JSON line per model and k: the episodes found (shaft–shaft, shaft–environment), the trials
where k finds fewer than k = 1 (`trials_missing`, and the episodes missed), the mean minimum
shaft separation's shift from k = 1, and the run's wall time. docs/arms.md reads the default
`sample_every` off it.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

COLUMNS = ("shaft_collisions", "shaft_env_collisions")


def run(trials: int, every: int, model: str, precision: str) -> tuple[dict, float]:
    from bivo_jax import batch, runner
    from bivo_jax.core.coordination import MODELS
    from bivo_jax.core.mjx_arms import MjxArms
    from bivo_jax.params import Params

    from .gpu_throughput import RETREAT_STRAIGHT, vector_trials

    p = Params()
    arrs, sc = vector_trials(trials, p.n_objects)
    arms = MjxArms.load(prediction="point", sample_every=every)
    t0 = time.perf_counter()
    fin = runner.simulate(arrs, p, obstacles=sc.obstacles, replanner=RETREAT_STRAIGHT, precision=precision,
                          cfg=batch.SimConfig(mode=arrs.mode, model=MODELS[model]), arms=arms)
    return fin, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=64)
    ap.add_argument("--every", default="1,5,10,20,50")
    ap.add_argument("--models", default="vo,independent")
    ap.add_argument("--precision", default="auto")
    args = ap.parse_args(argv)
    everies = sorted(int(e) for e in args.every.split(",") if e)
    if everies[0] != 1:
        everies = [1] + everies
    for model in (m for m in args.models.split(",") if m):
        ref = None
        for k in everies:
            fin, wall = run(args.trials, k, model, args.precision)
            row = {"model": model, "sample_every": k, "trials": args.trials, "wall_s": round(wall, 1)}
            for c in COLUMNS:
                row[c] = int(np.sum(fin[c]))
            row["trials_with_shaft_collision"] = int(np.sum(fin["shaft_collisions"] > 0))
            row["mean_min_shaft_separation_m"] = float(np.mean(fin["min_shaft_separation_m"]))
            if ref is None:
                ref = fin
            else:
                short = sum(np.maximum(ref[c] - fin[c], 0) for c in COLUMNS)
                row["trials_missing"] = int(np.sum(short > 0))
                row["episodes_missed"] = int(np.sum(short))
                row["min_shaft_separation_shift_m"] = float(np.max(fin["min_shaft_separation_m"]
                                                                   - ref["min_shaft_separation_m"]))
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
