"""Slots: a few trials of the batch gathered, worked on, and scattered back.

| name           | what it does                                                         |
|----------------|----------------------------------------------------------------------|
| `slot_task`    | trial i's task for a slot, its path table read in place (`_TrialRows`) |
| `on_slots`     | `fn` on at most k due trials, gathered into slots and scattered back   |
| `search_slots` | the collision-run search of every slot: SEARCH_TRIPS trips together,   |
|                | then the searches still going in fewer lanes, to their ends           |
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from ..core.predict import FINISHED, search_result, search_start, search_trips
from ..core.types import SimParams, State, Task
from .schedule import SimConfig, auto_schedule


class _TrialRows:
    """Trial i's part of a batched table, read in place: `view[k]` is `table[i][k]`.

    A slot's task reads a few rows of the path table (a leg's arc lengths, a segment's
    two points); gathering the trial's whole table into the slot first would move
    (L + 2) × W points per slot and iteration."""

    def __init__(self, table: jax.Array, i: jax.Array):
        self.table, self.i = table, i

    def __getitem__(self, key):
        return self.table[(self.i, *(key if isinstance(key, tuple) else (key,)))]

    @property
    def shape(self):
        return self.table.shape[1:]

    @property
    def dtype(self):
        return self.table.dtype


def slot_task(tasks: Task, i: jax.Array) -> Task:
    """Trial i's task for a slot: its path points and arc lengths read in place, the rest gathered."""
    big = ("paths_pts", "paths_cum")
    return Task(**{f.name: _TrialRows(getattr(tasks, f.name), i) if f.name in big else getattr(tasks, f.name)[i]
                   for f in dataclasses.fields(Task)})


def on_slots(fn, state, due: jax.Array, k: int, skip_idle: bool = False):
    """Apply `fn(states, rows)` (a batch of trials in, the same batch out) to at most k
    trials where `due` (gathered into slots, scattered back); the others are unchanged.
    `state`: any tree of arrays with the trials first. skip_idle: where no trial is due,
    run none of it (a `lax.cond`; its slots would only gather, compute and drop)."""
    if skip_idle:
        return jax.lax.cond(jnp.any(due), functools.partial(on_slots, fn, k=k), lambda s, _: s, state, due)
    b = due.shape[0]
    (idx,) = jnp.nonzero(due, size=k, fill_value=b)
    safe = jnp.minimum(idx, b - 1)
    gathered = jax.tree.map(lambda x: x[safe], state)
    sub = fn(gathered, safe)
    # a leaf fn left as it was gathered (the same traced value) is not written back
    return jax.tree.map(lambda full, g, part: full if part is g else full.at[idx].set(part.astype(full.dtype),
                                                                                      mode="drop"),
                        state, gathered, sub)


# Every slot's search takes SEARCH_TRIPS trips together; the searches still going then
# go on, gathered into slots / TAIL_DIVISOR lanes (at least the backend's `tail_lanes` of
# `AUTO_SCHEDULE`, where a lane costs nothing until thousands run), to their ends
# (`search_slots`).
SEARCH_TRIPS = 2
TAIL_DIVISOR = 16


def search_slots(cfg: SimConfig, sp: SimParams, tasks: Task, pre: State, rows: jax.Array, due: jax.Array):
    """`collision_run` of every slot where `due` (the slots' states after `predict_setup`).

    Under vmap a loop runs until its longest lane ends, and while most predictions take
    two trips of the search, one in a hundred takes 3 to 22 (a 500-trial full run:
    97 % took 2): over 125 000 slots nearly every iteration would wait for a 20-trip
    search. So every slot takes up to SEARCH_TRIPS trips together, and the searches
    still going are gathered into slots / TAIL_DIVISOR lanes (at least `tail_lanes`) and
    run to their ends (again, until none is left). The trips are each lane's own, so the runs are those
    of `collision_run`.
    """
    with jax.named_scope("collision_run"):
        k = due.shape[0]

        def trips(limit):
            return jax.vmap(lambda p, i, c: search_trips(p, slot_task(tasks, i), sp, c, limit))

        c = jax.vmap(search_start, in_axes=(0, None, 0))(pre, sp, due)
        c = trips(SEARCH_TRIPS)(pre, rows, c)
        k2 = min(k, max(1, k // TAIL_DIVISOR, auto_schedule()["tail_lanes"]))

        def tail(c):  # the searches still going, k2 at a time (lanes `j` of the slots), to their ends
            return on_slots(lambda part, j: trips(None)(jax.tree.map(lambda x: x[j], pre), rows[j], part), c,
                             c[1] != FINISHED, k2)

        c = jax.lax.while_loop(lambda c: jnp.any(c[1] != FINISHED), tail, c)
        return jax.vmap(search_result)(pre, c)
