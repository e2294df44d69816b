"""Where the simulator's time goes, op by op: the JAX profiler's trace of the jitted
core, each XLA op's time attributed to the `bivo_jax` function and source line it
was traced from.

    python -m sweeps.profile_ops --batch 10000 [--precision float64] [--iters 50] [--top 25]

Runs `sim.run_chunk` on the default pick-and-place trials (`bench.build_trials`,
repeated up to the batch size) for `--warm` iterations, then `--iters` more under
`jax.profiler.trace`. The compiled module's HLO text names, for every op, the
stack frame it came from (its FileLocations / StackFrames tables); the trace
gives every op's duration. Output: ms per loop iteration by part of the iteration
(`STAGES`: ops over the whole batch, over the slots, loop control), by function (the
innermost `bivo_jax` frame) and by source line, largest first, then (`--ops N`)
the N dearest XLA ops themselves (mostly fusions) with their output shapes.
Ops from fusions that XLA merged across functions are attributed to the fusion's root.

Complements `sweeps.profile_stages` (stages knocked out in turn): that one tells
which stage to work on, this one which lines within it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile

import jax
import jax.numpy as jnp


def _table(hlo: str, title: str) -> list[str]:
    m = re.search(r"^%s\n(.*?)\n\n" % title, hlo, re.S | re.M)
    return m.group(1).splitlines() if m else []


def source_map(hlo: str) -> dict[str, list[tuple[str, str, int]]]:
    """op name -> its stack, innermost frame first, as (file, function, line)."""
    funcs = {int(l.split()[0]): l.split(None, 1)[1].strip('"') for l in _table(hlo, "FunctionNames")}
    files = {int(l.split()[0]): l.split(None, 1)[1].strip('"') for l in _table(hlo, "FileNames")}
    locs, frames = {}, {}
    for line in _table(hlo, "FileLocations"):
        d = dict(re.findall(r"(\w+)=(\d+)", line))
        locs[int(line.split()[0])] = (files[int(d["file_name_id"])], funcs[int(d["function_name_id"])], int(d["line"]))
    for line in _table(hlo, "StackFrames"):
        d = dict(re.findall(r"(\w+)=(\d+)", line))
        frames[int(line.split()[0])] = (int(d["file_location_id"]), int(d["parent_frame_id"]))

    def stack(fid):
        out = []
        while fid in frames and len(out) < 64:
            loc, parent = frames[fid]
            out.append(locs[loc])
            if parent == fid:
                break
            fid = parent
        return out

    return {m.group(1): stack(int(m.group(2))) for m in re.finditer(r"%([\w.\-]+) = .*?stack_frame_id=(\d+)", hlo)}


# The parts of a loop iteration that `stage` tells apart.
STAGES = {
    "whole batch": "ops over every trial: the motion ticks (steps 3-8) and the check for due bookkeeping",
    "slots": "ops over the slots: bookkeeping and predictions of the due trials, their gather and scatter",
    "loop": "loop control and scalars",
}


def stage(function: str, shape: str, batch: int) -> str:
    """The part of an iteration (`STAGES`) an op belongs to, from its function and output shape:
    the slots' gather and scatter (`sim._on_slots`) are slot work whatever their shape; other
    ops whose output has the batch as its first axis run over every trial; the rest with an
    array shape run over the slots."""
    if function.startswith("_on_slots") or function.startswith("_gathered"):
        return "slots"
    lead = re.match(r"\w+\[(\d+)", shape)
    if lead is None:
        return "loop"
    return "whole batch" if int(lead.group(1)) == batch else "slots"


def attribute(hlo: str, trace_events: list[dict], iters: int):
    """(ms per iteration attributed, by function, by function:line, by op) from a trace's
    events; by op: (op name, output shape, function:line) -> ms per iteration."""
    where = source_map(hlo)
    shapes = {m.group(1): m.group(2) for m in re.finditer(r"%([\w.\-]+) = (\S+) ", hlo)}
    by_fn, by_line, by_op = collections.Counter(), collections.Counter(), collections.Counter()
    total = 0.0
    for e in trace_events:
        if e.get("ph") != "X" or e.get("name") not in where:
            continue
        ours = [f for f in where[e["name"]] if os.sep + "bivo_jax" + os.sep in f[0]]
        key = (ours[0][1], f"{os.path.basename(ours[0][0])}:{ours[0][2]}") if ours else ("(outside bivo_jax)", "")
        ms = e["dur"] / 1e3 / iters
        by_fn[key[0]] += ms
        by_line[key] += ms
        by_op[(e["name"], shapes.get(e["name"], "?"), f"{key[1]} {key[0]}")] += ms
        total += ms
    return total, by_fn, by_line, by_op


def by_stage(by_op, batch: int) -> collections.Counter:
    """ms per iteration per part of the iteration (`STAGES`), from `attribute`'s by-op counts."""
    out = collections.Counter({name: 0.0 for name in STAGES})
    for (_, shape, where), ms in by_op.items():
        out[stage(where.split(" ", 1)[-1], shape, batch)] += ms
    return out


def profile(batch: int, precision: str, iters: int, warm: int, max_skip: int = 1, unique: int = 2000, arrs=None):
    """`attribute` of `iters` iterations of `sim.run_chunk` on one device, after `warm`, on the
    default trials (`arrs`: these trials instead), repeated up to `batch` rows."""
    from bivo_jax import bench, sim
    from sweeps.profile_stages import prepared_batch

    with jax.enable_x64(precision == "float64"):
        if arrs is None:
            _, arrs, _ = bench.build_trials(min(batch, unique))
        sp, tasks, cfg, state = prepared_batch(arrs, batch, jnp.dtype(precision))
        cfg = dataclasses.replace(cfg, max_skip=max_skip)
        compiled = sim.run_chunk.lower(cfg, sp, tasks, state, iters).compile()
        state = jax.block_until_ready(compiled(sp, tasks, state, warm))
        with tempfile.TemporaryDirectory() as tmp:
            with jax.profiler.trace(tmp):
                jax.block_until_ready(compiled(sp, tasks, state, iters))
            found = sorted(glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True))
            if not found:
                raise RuntimeError("the JAX profiler wrote no trace (is the profiler plugin available?)")
            with gzip.open(found[-1]) as fh:
                events = json.load(fh)["traceEvents"]
        return attribute(compiled.as_text(), events, iters)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.profile_ops", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float64")
    parser.add_argument("--iters", type=int, default=50, help="profiled iterations (default 50)")
    parser.add_argument("--warm", type=int, default=300, help="iterations before the profile (default 300)")
    parser.add_argument("--max-skip", type=int, default=1, help="SimConfig.max_skip (default 1: tick by tick)")
    parser.add_argument("--top", type=int, default=25, help="lines shown (default 25)")
    parser.add_argument("--ops", type=int, default=0, help="also the N dearest XLA ops (default 0: none)")
    args = parser.parse_args(argv)
    total, by_fn, by_line, by_op = profile(args.batch, args.precision, args.iters, args.warm, args.max_skip)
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
