"""The batched loop: the batch axis around the core's stages, once.

Predictions are rarer than ticks (hundreds per trial against ~10⁴ ticks) and each
walks a horizon of thousands of ticks, so computing one for every trial on every
tick (which `vmap` of a `cond` would do) is out of the question. Leg ends and pause
ends are rarer still, and bookkeeping touches most of the state. So each iteration
first marks booked every trial whose bookkeeping is a no-op (`booking_due` is a cheap
test), then gathers at most `slots(B)` trials whose bookkeeping or prediction is due,
books and predicts those (`_gathered`, `slots.on_slots`), and scatters them back; a
due trial that found no slot simply does not advance this iteration. Most
predictions, though, need no search (`quick`), and get many more slots of their own.
Then every booked trial with no prediction due moves one tick (`_tick`: the core's
`advance`, by `fast_forward.quiet_ticks` ticks where `SimConfig.max_skip` > 1), and,
where `SimConfig.motion_ticks()` > 1, more ticks while its bookkeeping stays a no-op.
Every trial has its own clock `t`, so waiting changes nothing in its result
(docs/model.md §11): the same mechanism suspends a trial while the host plans a deadlock escape.
An arm model that samples (`ArmModel.sample_every` > 0, e.g. MJX's shafts) is sampled
first, in `SimConfig.sample_slots(B)` slots of its own (`_sample`): a trial due for a
sample that found no slot does not move this iteration.

| function      | what it does                                                        |
|---------------|---------------------------------------------------------------------|
| `init_batch`  | the initial states of a batch                                        |
| `booking_due` | whether a trial's bookkeeping this tick is more than marking it booked |
| `_sample`     | the arm model's samples of the trials due for one, in slots          |
| `_iteration`  | one loop iteration of the batch (up to `motion_ticks()` ticks a trial) |
| `_loop`       | up to `chunk` iterations (`devices.run_chunk` jits it)               |
| `trace_chunk` | the loop, recording every iteration (`runner.trace`)                 |
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from .. import status as st
from ..core.advance import advance, refresh_segments
from ..core.bookkeeping import bookkeeping
from ..core.predict import predict_apply, predict_setup
from ..core.state import init_state, merge
from ..core.step import sample_due
from ..core.coordination import VO, CoordinationModel, start_blocked
from ..core.types import ARRIVAL_TOL, DONE, MOVE, PAUSE, SimParams, State, Task
from .fast_forward import quiet_ticks
from .quick import quick_predictions
from .schedule import SimConfig
from .slots import on_slots, search_slots, slot_task


@functools.partial(jax.jit, static_argnames=("mode",))
def init_batch(tasks: Task, sp: SimParams, mode: int) -> State:
    """Initial states of a batch (fresh buffers: `run_chunk` donates them)."""
    return jax.vmap(init_state, in_axes=(0, None, None))(tasks, sp, mode)


def booking_due(st_: State, sp: SimParams, model: CoordinationModel = VO) -> jax.Array:
    """Whether this tick's bookkeeping can change anything but `booked`.

    False means `bookkeeping` would only mark the tick booked: no arm has
    arrived, no pause ends or has ended (HCSM's lock or Sequential's turn
    blocking a leg start that is already overdue changes nothing), the trial
    is neither complete nor timed out.
    """
    t = st_.trial.t
    arrived = (st_.arm.phase == MOVE) & (st_.arm.path_len - st_.arm.s <= ARRIVAL_TOL)
    over = (st_.arm.phase == PAUSE) & (t >= st_.arm.pause_end)
    starting = over & ((t == st_.arm.pause_end) | ~start_blocked(model, st_))
    event = jnp.any(arrived | starting) | jnp.all(st_.arm.phase == DONE) | (t >= sp.max_ticks)
    return ~st_.sched.booked & (st_.trial.status == st.RUNNING) & event


def _book_quiet(cfg: SimConfig, sp: SimParams, state: State) -> tuple[State, jax.Array]:
    """Mark booked every running trial whose bookkeeping is a no-op; return the
    state and the trials whose bookkeeping is due."""
    due = jax.vmap(booking_due, in_axes=(0, None, None))(state, sp, cfg.model)
    quiet = (state.trial.status == st.RUNNING) & ~state.sched.booked & ~due
    return state.replace(sched=state.sched.replace(booked=state.sched.booked | quiet)), due


def _tick(cfg: SimConfig, sp: SimParams, tasks: Task, state: State) -> State:
    """Steps (3)–(8) for every trial that is booked and has no prediction due."""
    coordinate = cfg.model.coordinates
    if not coordinate:  # the baselines never predict: a leg start's request is void
        state = state.replace(sched=state.sched.replace(pending=jnp.zeros_like(state.sched.pending)))
    ready = (state.trial.status == st.RUNNING) & state.sched.booked & ~state.sched.pending
    if sp.arms.sample_every:  # a trial due for a sample waits for it (`_sample`)
        ready = ready & ~jax.vmap(sample_due, in_axes=(None, 0))(sp, state)
    # a tick whose step leaves an arm's cached segment is not taken: it waits for the lookup

    def one(task, st_, ready_):
        k, window_min = quiet_ticks(cfg, sp, task, st_, cfg.max_skip)
        return advance(cfg, sp, task, st_, k, window_min, ready_)

    moved = jax.vmap(one)(tasks, state, ready)
    return jax.tree.map(lambda n, o: n.astype(o.dtype), moved, state)


def _sample(cfg: SimConfig, sp: SimParams, state: State) -> State:
    """The arm model's sample of every trial due for one (`core.step.sample_due`), at most
    `cfg.sample_slots(B)` of them; the rest wait (`_tick` does not move them)."""
    if not sp.arms.sample_every:
        return state
    with jax.named_scope("sample_arms"):
        due = jax.vmap(sample_due, in_axes=(None, 0))(sp, state)

        def measure(sub, rows):
            samples, pos, t = sub
            return jax.vmap(sp.arms.sample)(samples, pos, t), pos, t

        samples, _, _ = on_slots(measure, (state.samples, state.arm.pos, state.trial.t), due,
                                 cfg.sample_slots(due.shape[0], sp.arms.sample_every), cfg.skips_idle_slots())
        return state.replace(samples=samples)


def _book_and_predict(cfg: SimConfig, sp: SimParams, tasks: Task, sub: State, rows: jax.Array) -> State:
    """Steps (1) and (2) of the trials in slots (`rows` of the batch): bookkeeping, then
    the prediction where one is due, its search run across the slots (`search_slots`)."""

    def book(st_, i):
        task = slot_task(tasks, i)
        return refresh_segments(bookkeeping(cfg, sp, task, st_), task)

    sub = jax.vmap(book)(sub, rows)
    if not cfg.model.coordinates:  # the baselines never predict
        return sub
    due = (sub.trial.status == st.RUNNING) & sub.sched.pending
    pre = jax.vmap(predict_setup)(sub)
    found, k_first, k_last = search_slots(cfg, sp, tasks, pre, rows, due)
    new = jax.vmap(lambda p, i, f, k1, k2: predict_apply(p, sp, cfg.replan_done_arm, f, k1, k2, slot_task(tasks, i)))(
        pre, rows, found, k_first, k_last)
    return merge(due, new, sub)


def _gathered(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, due: jax.Array) -> State:
    """Steps (1)–(2) for the due trials, on the fewest slots of `cfg.tiers(B)` that hold
    them all (else the most): a due trial that finds no slot waits, and every slot costs
    a prediction whether it is used or not (unless `skips_idle_slots` and none is due)."""
    step12 = functools.partial(_book_and_predict, cfg, sp, tasks)
    tiers = cfg.tiers(due.shape[0])
    branches = [functools.partial(on_slots, step12, k=k, skip_idle=cfg.skips_idle_slots()) for k in tiers]
    if len(branches) == 1:
        return branches[0](state, due)
    n_due = jnp.sum(due, dtype=jnp.int32)
    which = jnp.sum(n_due > jnp.asarray(tiers[:-1], jnp.int32))
    return jax.lax.switch(which, branches, state, due)


def _iteration(cfg: SimConfig, sp: SimParams, tasks: Task, state: State) -> State:
    """One loop iteration for the whole batch: up to `ticks_per_iteration` ticks per trial.

    The first tick: the predictions `quick._quick_run_start` settles are made in
    `quick_slots(B)` slots of their own; then the trials whose bookkeeping is due
    or whose prediction is still due are gathered into at most `slots(B)` slots,
    booked and predicted there;
    every other running trial's bookkeeping is a no-op and is only marked done.
    Then every trial that is booked and has no prediction due moves. Further
    ticks (ticks_per_iteration > 1) run the motion only, for the trials whose
    bookkeeping stays a no-op (and quick predictions where due); the others wait
    for the next iteration, on their own clocks.
    """
    state = _sample(cfg, sp, state)
    state, due = _book_quiet(cfg, sp, state)
    state = quick_predictions(cfg, sp, tasks, state, due)
    due = due | ((state.trial.status == st.RUNNING) & state.sched.seg_due)
    if cfg.model.coordinates:
        due = due | ((state.trial.status == st.RUNNING) & state.sched.pending)
    state = _gathered(cfg, sp, tasks, state, due)
    state = _tick(cfg, sp, tasks, state)

    def more(_, s):
        s, due_ = _book_quiet(cfg, sp, _sample(cfg, sp, s))
        return _tick(cfg, sp, tasks, quick_predictions(cfg, sp, tasks, s, due_))

    # the further ticks as one loop body: the motion is compiled twice, not once per tick
    return jax.lax.fori_loop(0, cfg.motion_ticks() - 1, more, state) if cfg.motion_ticks() > 1 else state


def _loop(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended):
    limit = jnp.iinfo(jnp.int32).max if max_suspended is None else max_suspended

    def cond(c):
        i, s = c
        waiting = jnp.sum(s.trial.status == st.SUSPENDED, dtype=jnp.int32)
        return (i < chunk) & jnp.any(s.trial.status == st.RUNNING) & (waiting < limit)

    def body(c):
        i, s = c
        return i + 1, _iteration(cfg, sp, tasks, s)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), state))

def chunk_state(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended=None) -> State:
    return _loop(cfg, sp, tasks, state, chunk, max_suspended)[1]


def chunk_counted(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended=None):
    return _loop(cfg, sp, tasks, state, chunk, max_suspended)


chunk_state.__name__ = chunk_state.__qualname__ = "run_chunk"  # the name JAX gives its compiles
chunk_counted.__name__ = chunk_counted.__qualname__ = "run_chunk_counted"

@functools.partial(jax.jit, static_argnames=("cfg", "chunk"))
def trace_chunk(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk: int):
    """Like run_chunk, but records every iteration (see `runner.trace`)."""

    cfg = dataclasses.replace(cfg, ticks_per_iteration=1, max_skip=1)

    def body(s, _):
        before = jax.vmap(functools.partial(bookkeeping, cfg, sp))(tasks, s)
        new = _iteration(cfg, sp, tasks, s)
        valid = (before.trial.status == st.RUNNING) & (new.trial.t > s.trial.t)
        c = new.counters
        rec = dict(t=s.trial.t, pos=before.arm.pos, phase=before.arm.phase, slow=new.pair.slow, estop=new.arm.estop,
                   held=new.arm.held,
                   velocity_adjustments=c.velocity_adjustments, adjustment_updates=c.adjustment_updates,
                   emergency_stops=c.emergency_stops, path_recalculations=c.path_recalculations,
                   predictions=c.predictions, collisions_detected=c.collisions_detected, valid=valid)
        return new, rec

    return jax.lax.scan(body, state, None, length=chunk)
