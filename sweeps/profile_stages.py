"""Where the simulator's time goes, by docs/model.md §6 stage: the JAX profiler's trace of the jitted
loop, each XLA op's time given to the stage whose `jax.named_scope` it was traced in.

    python -m sweeps.profile_stages --batch 10000 [--precision float64] [--iters 50]

Runs `batch.run_chunk` on the default pick-and-place trials (`bench.build_trials`,
repeated up to the batch size) for `--warm` iterations, then `--iters` more under
`jax.profiler.trace` (`bivo_jax.profiling.trace_ops`), and prints ms per iteration of

| stage       | the ops in the named scopes of                                         |
|-------------|------------------------------------------------------------------------|
| bookkeeping | `core.bookkeeping.bookkeeping`                                         |
| prediction  | `core.predict` (setup, collision run, response), `batch.quick`         |
| motion      | `core.advance.advance`, `batch.fast_forward.quiet_ticks`               |
| control     | the rest: the slots' gathers and scatters, the loop's tests            |

(`bivo_jax.profiling.SCOPES`). The program profiled is the one `runner.simulate` runs:
nothing is replaced. Ops that XLA fused across stages count for the fusion's own scope.
`sweeps.profile_ops` gives the same trace by function and source line.
"""

from __future__ import annotations

import argparse

import jax

from bivo_jax.profiling import by_scope, trace_ops


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.profile_stages", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float64")
    parser.add_argument("--iters", type=int, default=50, help="profiled iterations (default 50)")
    parser.add_argument("--warm", type=int, default=300, help="warm-up iterations (default 300)")
    parser.add_argument("--unique", type=int, default=2000, help="distinct trials built (default 2000)")
    parser.add_argument("--max-skip", type=int, default=1, help="SimConfig.max_skip (default 1: tick by tick)")
    args = parser.parse_args(argv)
    from bivo_jax import bench

    _, arrs, _ = bench.build_trials(min(args.batch, args.unique))
    hlo, events = trace_ops(arrs, args.batch, args.precision, args.iters, args.warm, args.max_skip)
    stages = by_scope(hlo, events, args.iters)
    total = sum(stages.values())
    print(f"device {jax.devices()[0].device_kind}, B = {args.batch}, {args.precision}, {args.iters} iterations "
          f"after {args.warm}, max_skip {args.max_skip}: {total:.3f} ms per iteration in attributed ops")
    for name, ms in stages.items():
        print(f"  {name:12s} {ms:8.3f} ms  {ms / total if total > 0 else 0:6.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
