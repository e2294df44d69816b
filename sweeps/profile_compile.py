"""Where the simulator's compile time goes: each stage of the loop compiled on its own.

    python -m sweeps.profile_compile --batch 1000 [--precision float64] [--repeat 1]

Every `batch.run_chunk` executable (one per batch shape and configuration) is compiled
before it runs: on the 2-core CPU that is seconds per shape, in `bivo run`, in the
benchmark's compile column and in the test suite. This lowers and compiles, for the
default pick-and-place trials (`bench.build_trials`, repeated up to the batch size),
the whole loop and then each stage of one iteration as a program of its own:

| part        | compiled                                                                   |
|-------------|----------------------------------------------------------------------------|
| loop        | `batch.loop._loop`: what `run_chunk` compiles                                     |
| iteration   | `batch.loop._iteration`: one loop body                                            |
| gathered    | `batch.loop._gathered`: the due trials gathered into slots, booked and predicted  |
| slots-book  | the slots' bookkeeping alone, gathered and scattered back (`batch.slots.on_slots`) |
| gather      | the gather into slots and the scatter back alone (an elementwise stand-in for the work) |
| bookkeeping | `core.bookkeeping.bookkeeping` (+ `refresh_segments`) vmapped over the slots, no gather |
| search      | `batch.slots.search_slots` over the slots: the collision search                  |
| motion      | `batch.loop._tick`: one motion tick of every trial                               |

The parts overlap (the loop holds the iteration, which holds the rest), so their times
are not a decomposition; they tell which stage to look at. Output: one line per part
with trace + lowering seconds, XLA compile seconds and the StableHLO op count (the
program's size; deterministic, unlike the times), then one JSON line with all of it.
`XLA_FLAGS` applies as usual, so compiler options can be compared by running this
once per setting.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import time

import jax
import jax.numpy as jnp

PARTS = ("loop", "iteration", "gathered", "slots-book", "gather", "bookkeeping", "search", "motion")


def _programs(cfg, sp, tasks, state):
    """part -> (function, arguments): the stages of `batch.loop._iteration` as programs of their own."""
    from bivo_jax import status as st
    from bivo_jax.batch import loop, slots as batch_slots
    from bivo_jax.core.advance import refresh_segments
    from bivo_jax.core.bookkeeping import bookkeeping
    from bivo_jax.core.predict import predict_setup

    b = state.trial.t.shape[0]
    k = cfg.slots(b)
    due = state.trial.status == st.RUNNING

    def slots(s):
        return jax.tree.map(lambda x: x[:k], s)

    def book(s_, t_, i):
        task = batch_slots.slot_task(t_, i)
        return refresh_segments(bookkeeping(cfg, sp, task, s_), task)

    def bump(x):  # stands in for the slots' work: every leaf changed, nothing computed
        return ~x if x.dtype == jnp.bool_ else x + 1

    return {
        "loop": (lambda t_, s: loop._loop(cfg, sp, t_, s, 100, None), (tasks, state)),
        "iteration": (lambda t_, s: loop._iteration(cfg, sp, t_, s), (tasks, state)),
        "gathered": (lambda t_, s, d: loop._gathered(cfg, sp, t_, s, d), (tasks, state, due)),
        "slots-book": (lambda t_, s, d: batch_slots.on_slots(lambda sub, rows: jax.vmap(lambda a, i: book(a, t_, i))(sub, rows),
                                                      s, d, k), (tasks, state, due)),
        "gather": (lambda s, d: batch_slots.on_slots(lambda sub, rows: jax.tree.map(bump, sub), s, d, k), (state, due)),
        "bookkeeping": (lambda t_, s: jax.vmap(lambda a, i: book(a, t_, i))(slots(s), jnp.arange(k)), (tasks, state)),
        "search": (lambda t_, s, d: batch_slots.search_slots(cfg, sp, t_, jax.vmap(predict_setup)(slots(s)),
                                                      jnp.arange(k), d[:k]), (tasks, state, due)),
        "motion": (lambda t_, s: loop._tick(cfg, sp, t_, s), (tasks, state)),
    }


def _ops(text: str) -> int:
    return len(re.findall(r"= stablehlo\.|^\s*stablehlo\.", text, re.M))


def profile(batch: int, precision: str = "float64", parts=PARTS, repeat: int = 1, ticks_per_iteration: int = 0) -> dict:
    """{part: {"lower_s", "compile_s", "ops"}} (times: the smallest of `repeat` compiles)."""
    from bivo_jax import bench, runner
    from bivo_jax.profiling import prepared_batch

    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise SystemExit(f"--parts: unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    _, arrs, _ = bench.build_trials(min(batch, 64), seed=0)
    out = {}
    with runner._x64(precision):
        sp, tasks, cfg, state = prepared_batch(arrs, batch, jnp.dtype(precision))
        cfg = dataclasses.replace(cfg, ticks_per_iteration=ticks_per_iteration)
        programs = _programs(cfg, sp, tasks, state)
        for part in parts:
            fn, args = programs[part]
            best = None
            for _ in range(max(repeat, 1)):
                t0 = time.perf_counter()
                lowered = jax.jit(fn).lower(*args)  # a new jit each time: nothing is reused
                t1 = time.perf_counter()
                lowered.compile()
                t2 = time.perf_counter()
                if best is None or t2 - t1 < best[1]:
                    best = (t1 - t0, t2 - t1)
            out[part] = {"lower_s": round(best[0], 3), "compile_s": round(best[1], 3), "ops": _ops(lowered.as_text())}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.profile_compile", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000, help="trials in the batch (default 1000)")
    parser.add_argument("--precision", default="float64", choices=("float32", "float64"))
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {', '.join(PARTS)}")
    parser.add_argument("--ticks-per-iteration", type=int, default=0,
                        help="SimConfig.ticks_per_iteration of the loop and iteration parts (default 0: the backend's)")
    parser.add_argument("--repeat", type=int, default=1, help="compile each part this many times; report the fastest")
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error(f"--batch must be at least 1, got {args.batch}")
    if args.ticks_per_iteration < 0:
        parser.error(f"--ticks-per-iteration must be 0 (the backend's) or more, got {args.ticks_per_iteration}")
    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    res = profile(args.batch, args.precision, parts, args.repeat, args.ticks_per_iteration)
    print(f"device {jax.default_backend()}, B = {args.batch}, {args.precision}, ticks per iteration "
          f"{args.ticks_per_iteration or 'auto'}")
    print(f"{'part':12s} {'lower s':>8s} {'compile s':>10s} {'ops':>7s}")
    for part, r in res.items():
        print(f"{part:12s} {r['lower_s']:8.2f} {r['compile_s']:10.2f} {r['ops']:7d}")
    print(json.dumps({"batch": args.batch, "precision": args.precision, "backend": jax.default_backend(),
                      "parts": res}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
