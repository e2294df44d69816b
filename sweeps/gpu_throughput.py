"""Simulator throughput at large batch sizes (for GPU runs; works on CPU too).

    python -m sweeps.gpu_throughput --sizes 10000,100000,1000000 --precision float32

Builds default pick-and-place trials (straight legs, which is what the
default scene's planner returns) with vectorised NumPy, so that 10^6 trials
are ready in seconds, then measures: compile time, steady-state trial-ticks/s
over a fixed number of iterations past the tick-0 prediction burst, and the
wall time of simulating every trial to its end (with a deterministic
stand-in replanner for deadlock escapes), split into device calls and the
host's serving of suspended trials, with the loop iterations it took
(`--log-calls`: every device call, with its ticks per running trial and
iteration). Prints one JSON line per size and configuration.

    python -m sweeps.gpu_throughput --sizes 1000 --precision float32 --no-steady --log-calls
    python -m sweeps.gpu_throughput --sizes 100000 --no-steady --slot-tiers "1;1,4,16"
    python -m sweeps.gpu_throughput --sizes 10000 --precision float64 --no-full --devices 1,2,1,2

`--devices` caps the devices a batch is split over (`runner.devices_for`; default: all,
as `runner.simulate`); on the CPU, `bivo_jax` makes one device per core.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import time

import numpy as np


def vector_trials(b: int, n_obj: int, seed: int = 0):
    """TaskArrays of b straight-leg pick-and-place trials, objects >= 4 cm apart."""
    from bivo_jax.scene import DEFAULT_SCENE as sc
    from bivo_jax.tasks import KIND_TO_BOWL, KIND_TO_HOME, KIND_TO_OBJECT, PICK_AND_PLACE, TaskArrays

    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(sc.object_low), np.asarray(sc.object_high)
    cand = rng.uniform(lo, hi, size=(b, 64, 3))
    objs = np.zeros((b, n_obj, 3))
    count = np.zeros(b, int)
    for c in range(cand.shape[1]):
        p = cand[:, c]
        d = np.linalg.norm(objs - p[:, None], axis=-1)
        ok = np.all((d >= sc.object_spacing) | (np.arange(n_obj)[None] >= count[:, None]), axis=1) & (count < n_obj)
        objs[ok, count[ok]] = p[ok]
        count += ok
        if np.all(count == n_obj):
            break
    assert np.all(count == n_obj), "object sampling ran out of candidates"
    homes, bowl = np.asarray(sc.homes), np.asarray(sc.bowl)
    hb = np.broadcast_to(homes[None], (b, 2, 3))
    bw = np.broadcast_to(bowl, (b, n_obj, 3))
    starts = np.concatenate([np.repeat(hb[:, :1], n_obj, 1), np.repeat(hb[:, 1:], n_obj, 1), objs, bw, bw[:, :2]], 1)
    goals = np.concatenate([objs, objs, bw, objs, hb], 1)
    n_leg = starts.shape[1]
    pts = np.stack([starts, goals], axis=2)
    length = np.linalg.norm(goals - starts, axis=-1)
    cum = np.stack([np.zeros_like(length), length], axis=-1)
    kind = np.array([KIND_TO_OBJECT] * (2 * n_obj) + [KIND_TO_BOWL] * n_obj + [KIND_TO_OBJECT] * n_obj + [KIND_TO_HOME] * 2)
    return TaskArrays(
        legs_pts=pts, legs_cum=cum, legs_len=length, legs_ok=np.ones((b, n_leg), bool),
        leg_kind=np.broadcast_to(kind, (b, n_leg)).astype(np.int32), start=np.broadcast_to(homes, (b, 2, 3)).copy(),
        objects=objs, side=np.where(objs[:, :, 1] >= np.median(objs[:, :, 1], axis=1, keepdims=True), 0, 1).astype(np.int32),
        marks=np.zeros((b, 0, 3)), script_legs=np.full((b, 2, 1), -1, np.int32), script_pauses=np.zeros((b, 2, 1), np.int32),
        initial_pause=np.zeros((b, 2), np.int32), mode=PICK_AND_PLACE,
    ), sc


@functools.lru_cache(maxsize=1)
def _trials(b: int, n_obj: int):
    """`vector_trials`, built once for the configurations tried in turn at one size."""
    return vector_trials(b, n_obj)


def retreat_straight(req):
    """The stand-in replanner: back off 8 cm from the volume's centre, rise 8 cm, go
    over to 8 cm above the goal and down (no planning: the simulator is what is timed)."""
    return RETREAT_STRAIGHT.plan_many([req])[0]


class RetreatStraight:
    """`retreat_straight` for every suspended trial of a device call at once
    (`runner._serve_replans` calls `plan_many`), with whole-array NumPy: from a
    `replan.ReplanBatch`'s arrays where it is given one, and into one (m, 5, 3) array."""

    def __call__(self, req):
        return self.plan_many([req])[0]

    def plan_many(self, reqs):
        from bivo_jax.replan import ReplanBatch

        if not len(reqs):
            return []
        if isinstance(reqs, ReplanBatch):
            start, center, goal = reqs.start, reqs.center, reqs.goal
        else:
            start, center, goal = (np.array([getattr(r, f) for r in reqs], float) for f in ("start", "center", "goal"))
        away = start - center
        norm = np.sqrt(np.sum(away * away, axis=1, keepdims=True))
        away = away / np.where(norm > 0, norm, 1.0)
        up = np.array([0.0, 0.0, 0.08])
        return np.stack([start, start + 0.08 * away, start + 0.08 * away + up, goal + up, goal], axis=1)


RETREAT_STRAIGHT = RetreatStraight()


def measure(b: int, precision: str, iters: int, warm: int, full: bool, max_skip=None, slot_divisor=None,
            slot_tiers=None, steady: bool = True, log_calls: bool = False, ticks_per_iteration=None,
            devices=None, quick_divisor=None, chunk=None, skip_idle_slots=None) -> dict:
    import dataclasses

    import jax

    from bivo_jax import batch, runner
    from bivo_jax.params import Params

    p = Params()
    t0 = time.perf_counter()
    arrs, sc = _trials(b, p.n_objects)
    build_s = time.perf_counter() - t0
    prec = runner.resolve_precision(precision)
    out = {"trials": b, "precision": prec, "device": jax.devices()[0].device_kind, "build_s": round(build_s, 2)}
    with runner._x64(prec):
        cfg = batch.SimConfig(mode=arrs.mode)
        if max_skip is not None:
            cfg = dataclasses.replace(cfg, max_skip=max_skip)
        if slot_divisor is not None:
            cfg = dataclasses.replace(cfg, slot_divisor=slot_divisor)
        if slot_tiers is not None:
            cfg = dataclasses.replace(cfg, slot_tiers=slot_tiers)
        if ticks_per_iteration is not None:
            cfg = dataclasses.replace(cfg, ticks_per_iteration=ticks_per_iteration)
        if quick_divisor is not None:
            cfg = dataclasses.replace(cfg, quick_divisor=quick_divisor)
        if skip_idle_slots is not None:
            cfg = dataclasses.replace(cfg, skip_idle_slots=skip_idle_slots)
        out["max_skip"], out["slot_divisor"], out["slot_tiers"] = cfg.max_skip, cfg.divisor(), list(cfg.slot_tiers)
        out["motion_ticks_per_iteration"] = cfg.motion_ticks()
        out["quick_slots"] = cfg.quick_slots(b)
        out["skip_idle_slots"] = cfg.skips_idle_slots()
        out["chunk"] = chunk or batch.auto_schedule()["chunk"]
        sp, tasks, cfg, state = runner._prepare(arrs, p, sc.obstacles, np.dtype(prec), cfg)
        out["state_bytes_per_trial"] = sum(x.nbytes for x in jax.tree.leaves(state)) / b
        out["devices"] = runner.devices_for(b, devices)  # the batch split as `runner.simulate` splits it
        cfg, state, tasks, _ = runner._split(cfg, state, tasks, np.arange(b), out["devices"])
    if steady:
        out.update(_steady(cfg, sp, tasks, state, prec, iters, warm, b))
    if full:
        out.update(_full(arrs, p, sc, prec, cfg, log_calls, devices, chunk))  # simulate splits the batch itself
    return out


def _steady(cfg, sp, tasks, state, prec, iters, warm, b) -> dict:
    """Compile time and trial-ticks/s over `iters` iterations after `warm` (no replans served)."""
    import jax

    from bivo_jax import batch, runner

    out = {}
    with runner._x64(prec):
        t0 = time.perf_counter()
        state = batch.run_chunk(cfg, sp, tasks, state, 1)
        jax.block_until_ready(state)
        out["compile_s"] = round(time.perf_counter() - t0, 2)
        state = batch.run_chunk(cfg, sp, tasks, state, warm)
        jax.block_until_ready(state)
        before = int(np.asarray(state.trial.t, np.int64).sum())
        t0 = time.perf_counter()
        state = batch.run_chunk(cfg, sp, tasks, state, iters)
        jax.block_until_ready(state)
        el = time.perf_counter() - t0
        ticks = int(np.asarray(state.trial.t, np.int64).sum()) - before
        out["trial_ticks_per_s"] = ticks / el
        out["iterations_per_s"] = iters / el
        out["ticks_per_iteration"] = ticks / (iters * b)
    return out


def _full(arrs, p, sc, prec, cfg, log_calls=False, devices=None, chunk=None) -> dict:
    """Every trial to its end with `runner.simulate` (the stand-in replanner): wall time,
    host serving of suspended trials, device calls, loop iterations, statuses."""
    import jax

    from bivo_jax import batch, bench, runner

    log = runner.CallLog()  # every device call, and the host's moves of the batch to the device and off it
    with bench.serving_timer() as serving, bench.compile_timer() as compiling:
        t0 = time.perf_counter()
        fin = runner.simulate(arrs, p, obstacles=sc.obstacles, replanner=RETREAT_STRAIGHT, precision=prec, cfg=cfg,
                              devices=devices, chunk=chunk, log=log)
        wall = time.perf_counter() - t0
    calls = log.calls
    end = np.asarray(fin["end_tick"], np.int64)
    out = {"full_run_s": round(wall, 2), "serve_s": round(serving["s"], 2), "device_calls": len(calls),
           "prepare_s": round(log.prepare_s, 2), "collect_s": round(log.collect_s, 2),
           "compile_s": round(compiling["s"], 2),
           "compiles": {k: [n, round(t, 2)] for k, (n, t) in
                        sorted(compiling["by_fun"].items(), key=lambda kv: -kv[1][1])[:8]},
           "suspend_share": runner.SUSPEND_SHARE or batch.auto_schedule()["suspend_share"],
           "straggler_max_skip": runner._straggler_cfg(cfg).max_skip,
           "device_s": round(sum(c.seconds for c in calls), 2), "iterations": sum(c.iterations for c in calls),
           "full_trial_ticks_per_s": float(end.sum()) / wall, "mean_ticks_per_trial": float(end.mean()),
           "max_ticks_per_trial": int(end.max()), "predictions_per_trial": float(np.mean(fin["predictions"])),
           "replans_per_trial": float(np.mean(fin["path_recalculations"])),
           "statuses": {int(k): int(v) for k, v in zip(*np.unique(fin["status"], return_counts=True))}}
    try:
        out["peak_bytes"] = jax.devices()[0].memory_stats().get("peak_bytes_in_use")
    except Exception:  # CPU backends keep no stats
        pass
    if log_calls:
        out["calls"] = [{"running": c.running, "rows": c.rows, "iterations": c.iterations, "trial_ticks": c.trial_ticks,
                         "s": round(c.seconds, 3),
                         "ticks_per_running_iteration": round(c.trial_ticks / max(1.0, c.iterations * c.running), 3)}
                        for c in calls]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--warm", type=int, default=1500)
    ap.add_argument("--no-full", action="store_true", help="skip the run-to-the-end timing")
    ap.add_argument("--max-skip", default="", help="SimConfig.max_skip values to try, comma-separated (default: the default)")
    ap.add_argument("--slot-divisor", default="", help="SimConfig.slot_divisor values to try, comma-separated")
    ap.add_argument("--slot-tiers", default="",
                    help="SimConfig.slot_tiers to try, ';'-separated lists of multiples, e.g. '1;1,4,16'")
    ap.add_argument("--ticks-per-iteration", default="",
                    help="SimConfig.ticks_per_iteration values to try, comma-separated")
    ap.add_argument("--quick-divisor", default="",
                    help="SimConfig.quick_divisor values to try, comma-separated (-1: no quick slots)")
    ap.add_argument("--skip-idle-slots", default="",
                    help="SimConfig.skip_idle_slots values to try, comma-separated (1: skip the slots' work in an "
                         "iteration with no trial due; -1: never)")
    ap.add_argument("--chunk", default="",
                    help="iterations per device call of the full run, values to try, comma-separated "
                         "(default: the backend's)")
    ap.add_argument("--suspend-share", default="",
                    help="runner.SUSPEND_SHARE values to try, comma-separated: a device call stops once 1/N of "
                         "the live trials wait for a replan")
    ap.add_argument("--straggler-max-skip", default="",
                    help="runner.STRAGGLER_MAX_SKIP values to try, comma-separated: quiet ticks fast-forwarded at "
                         "once in the compacted batches of stragglers (0: the backend's)")
    ap.add_argument("--devices", default="",
                    help="the most devices a batch is split over, values to try, comma-separated (default: all)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run each configuration this many times in the process (after the first, nothing compiles)")
    ap.add_argument("--compile-cache", action="store_true",
                    help="keep compiled executables on disk as `bivo run` does (bivo_jax.xla_cache, "
                         "$BIVO_XLA_CACHE_DIR): a second process then times the run without most compiles")
    ap.add_argument("--no-steady", action="store_true", help="skip the compile and steady-state timing")
    ap.add_argument("--log-calls", action="store_true",
                    help="list every device call of the full run (running trials, iterations, ticks per iteration)")
    args = ap.parse_args(argv)
    skips = [int(v) for v in args.max_skip.split(",") if v] or [None]
    divisors = [int(v) for v in args.slot_divisor.split(",") if v] or [None]
    tiers = [tuple(int(m) for m in t.split(",")) for t in args.slot_tiers.split(";") if t] or [None]
    per_iter = [int(v) for v in args.ticks_per_iteration.split(",") if v] or [None]
    shares = [int(v) for v in args.suspend_share.split(",") if v] or [None]
    straggler = [int(v) or None for v in args.straggler_max_skip.split(",") if v] or [None]
    split = [int(v) for v in args.devices.split(",") if v] or [None]
    quick = [int(v) for v in args.quick_divisor.split(",") if v] or [None]
    chunks = [int(v) for v in args.chunk.split(",") if v] or [None]
    idle = [int(v) for v in args.skip_idle_slots.split(",") if v] or [None]
    from bivo_jax import runner, xla_cache

    if args.compile_cache and xla_cache.enable() is None:
        ap.error(f"--compile-cache: ${xla_cache.ENV} turns the cache off")

    for b, k, d, t, n, share, ss, q, c, skip, rep, dev in itertools.product(
            [int(v) for v in args.sizes.split(",")], skips, divisors, tiers, per_iter, shares, straggler, quick,
            chunks, idle, range(args.repeat), split):
        runner.SUSPEND_SHARE, runner.STRAGGLER_MAX_SKIP = share, ss
        row = measure(b, args.precision, args.iters, args.warm, not args.no_full, k, d, t, not args.no_steady,
                      args.log_calls, n, dev, q, c, skip)
        row["repeat"] = rep
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
