"""A trial's initial state and the small masked updates every stage writes it with.

| function  | what it does                                                        |
|-----------|---------------------------------------------------------------------|
| `init_state` | the state at tick 0 (docs/model.md §6: both arms paused at their starts)  |
| `other`, `partner`, `pair_rows`, `first_or_second` | the pair of arms (see below)   |
| `is_row`, `set_row`, `pick` | one arm's row of a per-arm field, as selects             |
| `anchor`   | an arm's new anchor (s = anchor_s + d(x)), mode and mu            |
| `finish`   | the trial's status and end tick, once                              |
| `merge`, `lanes` | `new` where a mask holds, leaf by leaf                       |

Per-arm fields have a leading arm axis (`ArmState`) and are written as array ops over it;
what concerns two arms belongs to a pair of them (`PairState`). The stages wire one pair,
arms 0 and 1: which arm is the other, and the pair's two rows, are written here only
(`other`, `partner`, `pair_rows`, `first_or_second`), so that nothing else in the layout
assumes two arms. A choice between the pair's arms is a select of its two rows, not a
reduction over the arm axis: under vmap that is a minor axis, which XLA's CPU backend
reduces far slower than it selects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import status as st
from ..tasks import KIND_SCRIPTED, PICK_AND_PLACE
from .geometry import dist
from .types import (COUNTERS, FREE, PAUSE, ArmState, Counters, PairState, Request, Sched, SimParams, State, Task,
                    TrialState)


# ---- state construction -----------------------------------------------------------


def init_state(task: Task, sp: SimParams, mode: int) -> State:
    dtype = task.paths_pts.dtype
    n = task.objects.shape[0]
    n_leg = task.legs_ok.shape[0]
    arms = task.start.shape[0]
    z2f = jnp.zeros(arms, dtype)
    z2i = jnp.zeros(arms, jnp.int32)
    f2 = jnp.zeros(arms, bool)
    pause_end = task.initial_pause if mode != PICK_AND_PLACE else z2i
    i0 = jnp.asarray(0, jnp.int32)
    inf = jnp.asarray(jnp.inf, dtype)
    return State(
        arm=ArmState(
            phase=jnp.full(arms, PAUSE, jnp.int32),
            pause_end=pause_end.astype(jnp.int32),
            leg=jnp.full(arms, -1, jnp.int32),
            path=n_leg + jnp.arange(arms, dtype=jnp.int32),  # the replan slots hold the starts
            path_len=z2f,
            goal=task.start,
            kind=jnp.full(arms, KIND_SCRIPTED, jnp.int32),
            anchor_s=z2f,
            x=z2i,
            mode=z2i,
            mu=z2f,
            vf_aux=z2f,
            s=z2f,
            pos=task.start,
            estop=f2,
            estop_episode=f2,
            held=f2,
            script_step=jnp.full(arms, -1, jnp.int32),
            carrying=jnp.full(arms, -1, jnp.int32),
            done_replanned=f2,
            in_env=f2,
        ),
        trial=TrialState(t=i0, status=jnp.asarray(st.RUNNING, jnp.int32), end_tick=i0, claimed=jnp.zeros(n, bool),
                         bowl_lock=jnp.asarray(-1, jnp.int32), turn=i0, marks_hit=i0),
        pair=PairState(
            slow=jnp.asarray(-1, jnp.int32),
            c_fast=inf,
            episode_arm=jnp.asarray(-1, jnp.int32),
            prox_arm=jnp.asarray(-1, jnp.int32),
            # the separation the tick-0 safety check compares against: arms that start within
            # r_s have not come within it (docs/model.md §6), so they are not stopped for it
            prev_sep=dist(*pair_rows(task.start)) if sp.arms.point_tips else sp.arms.separation(task.start),
            deadlock_ticks=i0,
            in_collision=jnp.asarray(False),
            min_separation=dist(*pair_rows(task.start)),
        ),
        request=Request(kind=i0, arm=i0, size=jnp.asarray(0, dtype), n_replans=i0),
        counters=Counters(**{c: i0 for c in COUNTERS}),
        sched=Sched(
            pending=jnp.asarray(False),
            booked=jnp.asarray(False),
            seg_a=jnp.zeros((arms, 3), dtype),
            seg_b=jnp.zeros((arms, 3), dtype),
            seg_c0=z2f,
            seg_c1=z2f,
            seg_lo=jnp.full(arms, jnp.inf, dtype),
            seg_hi=jnp.full(arms, -jnp.inf, dtype),
            seg_want=z2f,
            seg_due=jnp.asarray(False),
        ),
        samples=sp.arms.init_samples(dtype),
    )


# ---- the pair of arms --------------------------------------------------------------


def other(a):
    """The other arm of arm a's pair: a (an arm index, static or traced, or an array of them)
    of the one pair the stages wire, arms 0 and 1."""
    return 1 - a


def partner(arr):
    """A per-arm array with each arm's row replaced by the other arm's (`other`): the arm axis
    reversed, for the pair (0, 1)."""
    return jnp.flip(arr, axis=0)


def pair_rows(arr) -> tuple:
    """The two rows of a per-arm array that belong to the pair, its first arm's first."""
    return arr[0], arr[1]


def first_or_second(first) -> jax.Array:
    """The pair's first arm where `first`, else its second (int32)."""
    return jnp.where(first, 0, 1).astype(jnp.int32)


# ---- small state updates ------------------------------------------------------------


def merge(mask, new, old):
    """`new` where `mask` (a scalar, or one value per lane), else `old`, leaf by leaf. A
    leaf that `new` did not touch (the same traced value) stays `old`'s, so that
    `on_slots` writes nothing back for it."""
    return jax.tree.map(lambda n, o: o if n is o else jnp.where(lanes(mask, n), n, o).astype(o.dtype), new, old)


def is_row(arr, a) -> jax.Array:
    """Whether each row of a per-arm array is arm a's (a static or traced arm index)."""
    return jnp.arange(arr.shape[0]) == a


def set_row(arr, a, value, where=True):
    """arr with row a (an arm index, static or traced) set to value where `where`: a select, not a
    scatter (under vmap a scatter into a (B, 2) field is a separate, slow loop on the CPU)."""
    hit = is_row(arr, a) & where
    return jnp.where(hit.reshape(hit.shape + (1,) * (arr.ndim - 1)), value, arr).astype(arr.dtype)


def anchor(st_: State, a: int | jax.Array, where, mode=FREE, mu=None, aux=None) -> State:
    zero = jnp.zeros((), st_.arm.mu.dtype)
    arm = st_.arm
    return st_.replace(arm=arm.replace(
        anchor_s=set_row(arm.anchor_s, a, arm.s[a], where),
        x=set_row(arm.x, a, 0, where),
        mode=set_row(arm.mode, a, mode, where),
        mu=set_row(arm.mu, a, zero if mu is None else mu, where),
        vf_aux=set_row(arm.vf_aux, a, zero if aux is None else aux, where),
    ))


def pick(arr, a):
    """arr[a] for a traced arm index a: a select of the rows, which vectorises over the batch,
    where the indexed read would be a gather under vmap."""
    row = arr[-1]
    for i in reversed(range(arr.shape[0] - 1)):
        row = jnp.where(a == i, arr[i], row)
    return row


def finish(st_: State, status, tick, where) -> State:
    trial = st_.trial
    where = where & (trial.status == st.RUNNING)
    return st_.replace(trial=trial.replace(status=jnp.where(where, status, trial.status),
                                           end_tick=jnp.where(where, tick, trial.end_tick)))


def lanes(mask: jax.Array, like: jax.Array) -> jax.Array:
    """`mask` (a scalar, or one value per lane) shaped to broadcast against `like` (lanes first)."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))
