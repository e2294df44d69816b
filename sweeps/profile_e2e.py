"""Where the end-to-end time of `bivo run` goes: its stages, timed as the job records them.

    python -m sweeps.profile_e2e --trials 2000 [--workers W] [--repeat 2] [--batch-size B]

Runs `api.run_pick_and_place` (default parameters, scene and planner, the seed 0
trials) `--repeat` times in one process (the first compiles; a plan cache of its
own, empty at first, so that later runs find the OMPL answers the first one wrote), then
writes its table as `bivo run` does (`results.write_results`, into a temporary
directory). Each run prints one line of JSON: the wall time of the whole call and
the stages that `run_cell` records (`api.tally`, summed over the batches):

| key                | what it is                                                         |
|--------------------|--------------------------------------------------------------------|
| sample_s           | scene sampling: each trial's objects and its legs' endpoints       |
| shortcut_s         | the straight shortcut decided for every leg at once                |
| ompl_s             | the legs that need OMPL: seeds, the cache, the planner processes   |
| stack_s            | the trials padded and stacked into arrays                          |
| simulate_s         | `runner.simulate`: device calls, host serving, waiting for escapes |
| replan_wait_s      | of which waiting for deadlock escapes (and DONE-arm replans)       |
| device_and_serving_s | simulate_s - replan_wait_s                                       |
| replan_planner_s   | the escapes' own planner time, summed over requests                |
| replans, trials_replanned | requests and the trials that made them                      |
| tabulate_s         | the trial table (`results.to_dataframe`)                           |
| write_s            | the table written as parquet and CSV                               |
| host_s             | every stage but simulate_s: the host's own share                   |

Numbers are from this machine as it is; compare two commits by running each in
turn (A B A B) on the same machine, and quote ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time


def profile_once(n_trials: int, workers, batch_size) -> dict:
    from bivo_jax import api
    from bivo_jax.config import load_config
    from bivo_jax.results import write_results

    config = load_config(run={"n_trials": n_trials, "workers": workers, "batch_size": batch_size})
    timings: dict = {}
    t0 = time.perf_counter()
    table = api.run_pick_and_place(config, progress=False, timings=timings)
    timings["run_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        write_results(table, out, stem="trials")
        timings["write_s"] = time.perf_counter() - t0
    timings["device_and_serving_s"] = timings["simulate_s"] - timings["replan_wait_s"]
    timings["host_s"] = timings["run_s"] - timings["simulate_s"] + timings["write_s"]
    return timings


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sweeps.profile_e2e", description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=None, help="planner processes (default: one per core)")
    ap.add_argument("--batch-size", type=int, default=None, help="most trials simulated at once (default: bivo run's)")
    ap.add_argument("--repeat", type=int, default=2, help="runs in this process; the first compiles (default 2)")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.repeat < 1:
        ap.error("--trials and --repeat must be at least 1")

    import jax

    with tempfile.TemporaryDirectory() as plans:
        os.environ["BIVO_CACHE_DIR"] = plans  # `PlanCache`'s directory: this call's own, empty at first
        for rep in range(args.repeat):
            t = profile_once(args.trials, args.workers, args.batch_size)
            line = {"repeat": rep, "trials": args.trials, "device": jax.devices()[0].device_kind}
            line.update({k: (round(v, 3) if isinstance(v, float) else v) for k, v in t.items()})
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
