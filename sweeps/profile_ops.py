"""Where the simulator's time goes, op by op: the JAX profiler's trace of the jitted
core, each XLA op's time attributed to the `bivo_jax` function and source line it
was traced from.

    python -m sweeps.profile_ops --batch 10000 [--precision float64] [--iters 50] [--top 25]

Runs `batch.run_chunk` on the default pick-and-place trials (`bench.build_trials`,
repeated up to the batch size) for `--warm` iterations, then `--iters` more under
`jax.profiler.trace`. The compiled module's HLO text names, for every op, the
stack frame it came from (its FileLocations / StackFrames tables); the trace
gives every op's duration. Output: ms per loop iteration by part of the iteration
(`STAGES`: ops over the whole batch, over the slots, loop control), by function (the
innermost `bivo_jax` frame) and by source line, largest first, then (`--ops N`)
the N dearest XLA ops themselves (mostly fusions) with their output shapes.
Ops from fusions that XLA merged across functions are attributed to the fusion's root.

Complements `sweeps.profile_stages` (the same trace by docs/model.md §6 stage): that one tells
which stage to work on, this one which lines within it. The attribution is
`bivo_jax.profiling`'s.
"""

from __future__ import annotations

import argparse

import jax

from bivo_jax.profiling import STAGES, by_stage, profile


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.profile_ops", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float64")
    parser.add_argument("--iters", type=int, default=50, help="profiled iterations (default 50)")
    parser.add_argument("--warm", type=int, default=300, help="iterations before the profile (default 300)")
    parser.add_argument("--max-skip", type=int, default=1, help="SimConfig.max_skip (default 1: tick by tick)")
    parser.add_argument("--unique", type=int, default=2000, help="distinct trials built (default 2000)")
    parser.add_argument("--top", type=int, default=25, help="lines shown (default 25)")
    parser.add_argument("--ops", type=int, default=0, help="also the N dearest XLA ops (default 0: none)")
    args = parser.parse_args(argv)
    from bivo_jax import bench

    _, arrs, _ = bench.build_trials(min(args.batch, args.unique))
    total, by_fn, by_line, by_op = profile(arrs, args.batch, args.precision, args.iters, args.warm, args.max_skip)
    print(f"device {jax.devices()[0].device_kind}, B = {args.batch}, {args.precision}: "
          f"{total:.3f} ms per iteration in attributed ops")
    print("by part of the iteration:")
    for name, ms in by_stage(by_op, args.batch).items():
        print(f"  {ms:8.3f} ms  {name}: {STAGES[name]}")
    print("by function:")
    for fn, ms in by_fn.most_common(args.top):
        print(f"  {ms:8.3f} ms  {fn}")
    print("by line:")
    for (fn, line), ms in by_line.most_common(args.top):
        print(f"  {ms:8.3f} ms  {line:16s} {fn}")
    if args.ops:
        print("by XLA op:")
        for (op, shape, where), ms in by_op.most_common(args.ops):
            print(f"  {ms * 1e3:8.1f} us  {op[:40]:40s} {shape[:32]:32s} {where}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
