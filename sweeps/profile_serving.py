"""The host's share of a full run: moving a batch to the device, and serving replans.

    python -m sweeps.profile_serving --trials 100000 --requests 65536

Builds the vectorised default trials of `sweeps.gpu_throughput`, times
`batch.to_device_tasks` (the path table, padded on the device), then forces
`--requests` trials to ask for a deadlock escape and times, per request, the
stages of one serving as `runner._serve_replans` runs them: reading the requests
(`runner._read_requests`, a `ReplanBatch`), the stand-in replanner's `plan_many`,
and applying the answers (`runner._apply_answers`, of which `padded_polylines` is
timed apart as well). Prints one JSON line per repetition; the first includes
the compiles.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100_000)
    ap.add_argument("--requests", type=int, default=65_536)
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    if not 0 < args.requests <= args.trials:
        ap.error(f"--requests = {args.requests}: must be between 1 and --trials ({args.trials})")

    import jax

    from bivo_jax import runner
    from bivo_jax import status as st
    from bivo_jax.core.types import REQ_DEADLOCK
    from bivo_jax.params import Params
    from bivo_jax.tasks import padded_polylines
    from sweeps.gpu_throughput import RETREAT_STRAIGHT, vector_trials

    p = Params()
    arrs, sc = vector_trials(args.trials, p.n_objects)
    rows = np.sort(np.random.default_rng(0).choice(args.trials, args.requests, replace=False))
    with runner._x64(args.precision):
        for rep in range(args.repeat):
            out = {"trials": args.trials, "requests": args.requests, "precision": args.precision, "repeat": rep,
                   "device": jax.devices()[0].device_kind}
            t0 = time.perf_counter()
            sp, tasks, cfg, state = runner._prepare(arrs, p, sc.obstacles, np.dtype(args.precision), None, 16)
            jax.block_until_ready((tasks, state))
            out["prepare_s"] = round(time.perf_counter() - t0, 3)
            state = state.replace(  # arm 0 replanned around arm 1
                trial=state.trial.replace(status=state.trial.status.at[rows].set(st.SUSPENDED)),
                request=state.request.replace(kind=state.request.kind.at[rows].set(REQ_DEADLOCK)))
            jax.block_until_ready(state)
            us = {}

            def lap(name, t):
                us[name] = round((time.perf_counter() - t) / args.requests * 1e6, 3)
                return time.perf_counter()

            t = time.perf_counter()
            idx = np.nonzero(np.asarray(state.trial.status) == st.SUSPENDED)[0]
            reqs, ticks = runner._read_requests(state, idx, p, idx)
            t = lap("read_us", t)
            paths = RETREAT_STRAIGHT.plan_many(reqs)
            t = lap("plan_us", t)
            padded_polylines(paths, tasks.paths_pts.shape[-2])
            t = lap("padded_polylines_us", t)
            state, tasks = runner._apply_answers(state, tasks, idx, reqs, ticks, paths)
            jax.block_until_ready((state, tasks))
            lap("apply_us", t)
            assert np.all(np.asarray(state.trial.status)[rows] == st.RUNNING), "every forced request was answered"
            out.update(us)
            out["per_request_us"] = round(us["read_us"] + us["plan_us"] + us["apply_us"], 3)
            print(json.dumps(out), flush=True)
            del state, tasks


if __name__ == "__main__":
    main()
