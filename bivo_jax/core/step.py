"""One tick of one trial: the docs/model.md §6 stages composed (`step`).

    step = sample, where the arm model samples this tick → bookkeeping (1)
           → predict (2), where one is due → advance (3)–(8)

This is the rule as the batch layer runs it (`bivo_jax.batch`), without its schedule:
no slots, no quick predictions, no fast-forwarding. A trial that is not running (done,
or suspended for the host) comes out unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import status as st
from .advance import advance, refresh_segments
from .bookkeeping import bookkeeping
from .predict import predict
from .structure import Structure
from .types import SimParams, State, Task


def step(structure: Structure, sp: SimParams, task: Task, state: State) -> State:
    """docs/model.md §6 steps (1)–(8) for one tick of one trial, then t += 1."""
    new = _tick(structure, sp, task, state)
    return jax.tree.map(lambda n, o: n.astype(o.dtype), new, state)  # counters stay int32 under x64


def sample_due(sp: SimParams, state: State) -> jax.Array:
    """Whether the arm model samples this trial before its tick (False: it takes no samples)."""
    if not sp.arms.sample_every:
        return jnp.asarray(False)
    return (state.trial.status == st.RUNNING) & (state.trial.t >= sp.arms.next_sample(state.samples))


def sample_arms(sp: SimParams, state: State) -> State:
    """The arm model's sample of this tick's starting positions, where one is due (a running
    trial whose clock has reached `ArmModel.next_sample`; `arms.py`)."""
    if not sp.arms.sample_every:
        return state
    due = sample_due(sp, state)
    return jax.lax.cond(due, lambda s: s.replace(samples=sp.arms.sample(s.samples, s.arm.pos, s.trial.t)), lambda s: s,
                        state)


def _tick(structure: Structure, sp: SimParams, task: Task, state: State) -> State:
    state = sample_arms(sp, state)
    state = bookkeeping(structure, sp, task, state)
    if structure.model.coordinates:
        due = (state.trial.status == st.RUNNING) & state.sched.pending
        # active=due: under vmap (a `select` of both branches) a trial not due adds no search trips
        state = jax.lax.cond(due, lambda s: predict(structure, sp, task, s, active=due), lambda s: s, state)
    else:  # the baselines never predict: a leg start's request is void
        state = state.replace(sched=state.sched.replace(pending=jnp.zeros_like(state.sched.pending)))
    state = _move(structure, sp, task, refresh_segments(state, task))
    # a step that left an arm's cached segment was not taken: look the segment up, and take it
    return jax.lax.cond(state.sched.seg_due, lambda s: _move(structure, sp, task, refresh_segments(s, task)),
                        lambda s: s, state)


def _move(structure: Structure, sp: SimParams, task: Task, state: State) -> State:
    ready = (state.trial.status == st.RUNNING) & state.sched.booked & ~state.sched.pending
    return advance(structure, sp, task, state, ready=ready)
