"""Where the simulator's time goes: each stage of the loop iteration knocked out in turn.

    python -m sweeps.profile_stages --batch 10000 [--precision float64] [--iters 400]

Runs the jitted core (`runner._prepare` + `sim.run_chunk`) on the default
pick-and-place trials (`bench.build_trials`, repeated up to the batch size) and
times `--iters` loop iterations after `--warm` warm-up iterations, once as it
is and once with each stage replaced by a no-op:

| variant       | replaced                                                    |
|---------------|-------------------------------------------------------------|
| full          | nothing                                                     |
| no-bookkeeping| `sim.bookkeeping` only marks the tick booked (arms never start legs, so the other stages then see idle arms) |
| no-prediction | the slots' searches find no run and a prediction only clears the request (`sim._search_slots`, `sim._predict_apply`) |
| no-motion     | `sim.advance` only moves the clock                         |
| no-slots      | `sim._on_slots` (the gathered bookkeeping + prediction) is skipped |

A knocked-out stage changes what the others do (no bookkeeping: no leg ever
starts), so the differences are an upper bound on each stage's share, not a
decomposition; they tell which stage to work on. Output: ms per iteration and
trial-ticks/s per variant, one line each.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

VARIANTS = ("full", "no-bookkeeping", "no-prediction", "no-motion", "no-slots")


def _patched(variant: str):
    from bivo_jax import sim

    saved = {name: getattr(sim, name) for name in ("bookkeeping", "_search_slots", "_predict_apply", "advance",
                                                   "_on_slots")}
    if variant == "no-bookkeeping":
        sim.bookkeeping = lambda s, *a, **k: s.replace(booked=jnp.asarray(True))
    elif variant == "no-prediction":
        sim._search_slots = lambda cfg, sp, tasks, pre, rows, due: (jnp.zeros_like(due),) + (
            jnp.zeros(due.shape, jnp.int32),) * 2
        sim._predict_apply = lambda s, *a, **k: s
    elif variant == "no-motion":
        sim.advance = lambda s, *a, **k: s.replace(t=s.t + 1, booked=jnp.asarray(False))
    elif variant == "no-slots":
        sim._on_slots = lambda fn, state, due, k: state
    elif variant != "full":
        raise ValueError(f"variant {variant!r}: one of {', '.join(VARIANTS)}")
    return saved


def prepared_batch(arrs, batch: int, dtype):
    """`runner._prepare` on `arrs` (default parameters and scene), its trials repeated up to
    `batch` rows: (sp, tasks, cfg, state), as the profiling sweeps run the core."""
    from bivo_jax import runner
    from bivo_jax.params import Params
    from bivo_jax.scene import DEFAULT_SCENE

    sp, tasks, cfg, state = runner._prepare(arrs, Params(), DEFAULT_SCENE.obstacles, dtype, None,
                                            arrs.legs_pts.shape[2] + 2)
    idx = jnp.arange(batch) % arrs.n_trials
    return sp, jax.tree.map(lambda x: x[idx], tasks), cfg, jax.tree.map(lambda x: x[idx], state)


def measure(variant: str, arrs, batch: int, precision: str, iters: int, warm: int, slots: int = 0,
            max_skip: int = 1) -> dict:
    from bivo_jax import sim

    saved = _patched(variant)
    try:
        jax.clear_caches()
        sp, tasks, cfg, state = prepared_batch(arrs, batch, jnp.dtype(precision))
        cfg = dataclasses.replace(cfg, predict_slots=slots, max_skip=max_skip)
        compiled = sim.run_chunk.lower(cfg, sp, tasks, state, iters).compile()
        state = compiled(sp, tasks, state, warm)
        jax.block_until_ready(state)
        t_before = np.asarray(state.t).astype(np.int64).sum()
        t0 = time.perf_counter()
        state = compiled(sp, tasks, state, iters)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t0
        ticks = int(np.asarray(state.t).astype(np.int64).sum() - t_before)
    finally:
        for name, fn in saved.items():
            setattr(sim, name, fn)
        jax.clear_caches()
    return {"variant": variant, "batch": batch, "slots": cfg.slots(batch), "ms_per_iteration": wall / iters * 1e3, "trial_ticks_per_s": ticks / wall}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.profile_stages", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float64")
    parser.add_argument("--iters", type=int, default=400, help="timed iterations (default 400)")
    parser.add_argument("--warm", type=int, default=300, help="warm-up iterations (default 300)")
    parser.add_argument("--unique", type=int, default=2000, help="distinct trials built (default 2000)")
    parser.add_argument("--slots", type=int, default=0, help="SimConfig.predict_slots (default 0: the backend's, sim.AUTO_SCHEDULE)")
    parser.add_argument("--max-skip", type=int, default=1, help="SimConfig.max_skip (default 1: tick by tick)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ", ".join(VARIANTS))
    args = parser.parse_args(argv)
    from bivo_jax import bench

    with jax.enable_x64(args.precision == "float64"):
        _, arrs, _ = bench.build_trials(min(args.batch, args.unique))
        print(f"device {jax.devices()[0].device_kind}, B = {args.batch}, {args.precision}, {args.iters} iterations "
              f"after {args.warm}, slots {args.slots or 'auto'}, max_skip {args.max_skip}")
        for variant in args.variants.split(","):
            r = measure(variant.strip(), arrs, args.batch, args.precision, args.iters, args.warm, args.slots,
                        args.max_skip)
            print(f"{r['variant']:15s} {r['ms_per_iteration']:8.2f} ms/iteration  {r['trial_ticks_per_s']:.3g} trial-ticks/s",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
