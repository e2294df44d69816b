"""Where the simulator's time goes, op by op: the JAX profiler's trace of the jitted loop
(`batch.run_chunk`), each XLA op's time attributed to what it was traced from. Nothing here
changes the program it measures: it reads the compiled module's HLO text, whose ops name
their stack frames (FileLocations / StackFrames tables) and their `jax.named_scope`
(`op_name` metadata), and the trace's op durations.

| function       | what it gives                                                          |
|----------------|------------------------------------------------------------------------|
| `trace_ops`    | (HLO text, trace events) of `iters` iterations of the loop             |
| `attribute`    | ms per iteration by function, by source line and by op                 |
| `by_stage`     | ms per iteration by part of the iteration (`STAGES`: batch, slots, loop) |
| `by_scope`     | ms per iteration by docs/model.md §6 stage (`SCOPES`, the stages' named scopes) |
| `profile`      | `attribute` of a `trace_ops` run                                       |

`sweeps.profile_ops` and `sweeps.profile_stages` print them; `bench` reports them.
"""

from __future__ import annotations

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
    the slots' gather and scatter (`batch.slots.on_slots`) are slot work whatever their shape; other
    ops whose output has the batch as its first axis run over every trial; the rest with an
    array shape run over the slots."""
    if function.startswith("on_slots") or function.startswith("_gathered"):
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


# The stages' named scopes (`jax.named_scope` in `core` and `batch`), grouped by the docs/model.md §6
# stage they belong to; an op in none of them is loop and slot control.
SCOPES = {
    "bookkeeping": ("bookkeeping",),
    "prediction": ("predict", "predict_setup", "collision_run", "predict_apply", "quick_predictions"),
    "motion": ("advance", "fast_forward"),
}


def scope_map(hlo: str) -> dict[str, tuple[str, ...]]:
    """op name -> the path of scopes in its `op_name` metadata (outermost first)."""
    return {m.group(1): tuple(m.group(2).split("/"))
            for m in re.finditer(r'%([\w.\-]+) = [^\n]*?op_name="([^"]*)"', hlo)}


def by_scope(hlo: str, trace_events: list[dict], iters: int) -> collections.Counter:
    """ms per iteration per docs/model.md §6 stage (`SCOPES`, the innermost that names the op), the rest
    as "control"."""
    where = scope_map(hlo)
    owner = {name: stage for stage, names in SCOPES.items() for name in names}
    out = collections.Counter({name: 0.0 for name in (*SCOPES, "control")})
    for e in trace_events:
        if e.get("ph") != "X" or e.get("name") not in where:
            continue
        stages = [owner[s] for s in where[e["name"]] if s in owner]
        out[stages[-1] if stages else "control"] += e["dur"] / 1e3 / iters
    return out


def prepared_batch(arrs, batch: int, dtype):
    """`runner._prepare` on `arrs` (default parameters and scene), its trials repeated up to
    `batch` rows: (sp, tasks, cfg, state), as the profiling sweeps run the core."""
    from . import runner
    from .params import Params
    from .scene import DEFAULT_SCENE

    sp, tasks, cfg, state = runner._prepare(arrs, Params(), DEFAULT_SCENE.obstacles, dtype, None,
                                            arrs.legs_pts.shape[2] + 2)
    idx = jnp.arange(batch) % arrs.n_trials
    return sp, jax.tree.map(lambda x: x[idx], tasks), cfg, jax.tree.map(lambda x: x[idx], state)


def trace_ops(arrs, batch: int, precision: str, iters: int, warm: int, max_skip: int = 1) -> tuple[str, list]:
    """(the compiled loop's HLO text, the profiler's trace events) of `iters` iterations of
    `batch.run_chunk` on one device, after `warm`, on the trials `arrs` repeated up to `batch`
    rows."""
    from .batch import run_chunk

    with jax.enable_x64(precision == "float64"):
        sp, tasks, cfg, state = prepared_batch(arrs, batch, jnp.dtype(precision))
        cfg = dataclasses.replace(cfg, max_skip=max_skip)
        compiled = run_chunk.lower(cfg, sp, tasks, state, iters).compile()
        state = jax.block_until_ready(compiled(sp, tasks, state, warm))
        with tempfile.TemporaryDirectory() as tmp:
            with jax.profiler.trace(tmp):
                jax.block_until_ready(compiled(sp, tasks, state, iters))
            found = sorted(glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True))
            if not found:
                raise RuntimeError("the JAX profiler wrote no trace (is the profiler plugin available?)")
            with gzip.open(found[-1]) as fh:
                events = json.load(fh)["traceEvents"]
        return compiled.as_text(), events


def profile(arrs, batch: int, precision: str, iters: int, warm: int, max_skip: int = 1):
    """`attribute` of a `trace_ops` run."""
    hlo, events = trace_ops(arrs, batch, precision, iters, warm, max_skip)
    return attribute(hlo, events, iters)
