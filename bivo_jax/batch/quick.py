"""Quick predictions: the predictions whose collision run surely starts at k = 0, settled
from the two ticks k = 0, 1 in slots of their own, without the search (the same result
as `core.predict.predict`; tests/test_shortcuts.py checks it).

| function              | what it does                                                  |
|-----------------------|---------------------------------------------------------------|
| `_quick_run_start`    | whether a prediction made now surely starts at k = 0          |
| `_predict_now`        | `predict` where that holds                                    |
| `quick_predictions`   | those predictions of the batch, in `SimConfig.quick_slots(B)` slots |
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import status as st
from ..core.geometry import dist, dot3, norm, on_segment
from ..core.predict import path_slow_down, predict_setup, run_slow_arm
from ..core.state import merge, other, pair_rows, pick
from ..core.types import DONE, GROWTH_TOL, MOVE, SimParams, State, Task
from .schedule import SimConfig
from .slots import on_slots


# A prediction whose collision run starts at once: the arms are within δc and not departing,
# so the run's first tick is k = 0 and, with `reset_point` first, the response needs nothing
# else of the search (docs/model.md §5–§6). It is the common case, not a corner: once a slow-down has
# stopped the slow arm (mu = 0), the fast arm reaches its collision point the next tick, the
# reset asks for a new prediction, and that one starts at k = 0 again, tick after tick, until
# the arms stop closing in (a pick-and-place trial makes ~600 predictions, ~90 % of them so).
# `quick_predictions` makes these in slots of their own, from the two ticks k = 0, 1 that
# decide them, without the search, and leaves every other prediction to the prediction slots. It takes
# only the trials whose decision is not in doubt: within δc by more than QUICK_MARGIN and
# closing in by more than QUICK_MARGIN per tick beyond GROWTH_TOL (the search computes the
# same two ticks in another order, and float32 rounds each to a few nm).
QUICK_MARGIN = 1e-6  # m


def _quick_run_start(st_: State, sp: SimParams) -> tuple[jax.Array, jax.Array]:
    """(whether the collision run of a prediction made now surely starts at k = 0 and calls
    for a path slow-down, the slow arm it picks), from the cached segments. The separation and
    its growth are the search's (`predict._future_distance`): the tool tips' distance and its
    growth from the displacements for point tips, else the arm model's separation and its
    difference.

    Only trials for which `collision_run` returns k_first = 0 with `found`, and
    `predict_apply` takes its path case with k_c = k_first: the fast arm is not DONE (no
    replan around it) and `reset_point` is first or an arm stands still. Taken only where
    every moving arm's cached segment holds its arc lengths at k = 0 and k = 1, so each
    position is the one `_future_distance` computes from the path table."""
    moving = st_.arm.phase == MOVE
    c = st_.sched
    seg = (c.seg_a, c.seg_b, c.seg_c0, c.seg_c1)
    s1 = jnp.minimum(st_.arm.s + sp.s0, st_.arm.path_len)
    held = (c.seg_lo <= st_.arm.s) & (st_.arm.s < c.seg_hi) & (c.seg_lo <= s1) & (s1 < c.seg_hi)
    p0 = jnp.where(moving[:, None], jax.vmap(on_segment)(seg, st_.arm.s), st_.arm.pos)
    p1 = jnp.where(moving[:, None], jax.vmap(on_segment)(seg, s1), st_.arm.pos)
    if sp.arms.point_tips:
        (a0, b0), (a1, b1) = pair_rows(p0), pair_rows(p1)  # the pair's arms at k = 0 and k = 1
        r, dr = a0 - b0, (a1 - a0) - (b1 - b0)
        d0, d1 = norm(r), norm(a1 - b1)
        growth = dot3(dr, 2 * r + dr) / jnp.maximum(d0 + d1, 1e-30)
    else:
        d0, d1 = sp.arms.separation(p0), sp.arms.separation(p1)
        growth = d1 - d0
    slow = run_slow_arm(st_, sp)
    (m0, m1), (on0, on1) = pair_rows(moving), pair_rows(held | ~moving)
    fast_phase = pick(st_.arm.phase, other(slow))
    ok = ((m0 | m1) & on0 & on1 & (d0 <= sp.detection_range - QUICK_MARGIN)
          & (growth < GROWTH_TOL - QUICK_MARGIN) & (fast_phase != DONE) & ~(m0 & m1 & sp.reset_last))
    return ok, slow


def _predict_now(st_: State, sp: SimParams, marks: jax.Array, where, slow) -> State:
    """`predict` where `_quick_run_start` holds: `predict_setup`, then `predict_apply`'s path
    case with k_c = 0 (`path_slow_down`, as there), where `where`."""
    new = predict_setup(st_)
    new = new.replace(counters=new.counters.replace(collisions_detected=new.counters.collisions_detected + 1))
    new, mu = path_slow_down(new, sp, slow, jnp.int32(0), True)
    if marks.shape[0]:
        # `predict_apply`'s collision point, on the slow arm's cached segment (it holds s)
        c = new.sched
        cp = on_segment(tuple(x[slow] for x in (c.seg_a, c.seg_b, c.seg_c0, c.seg_c1)), new.arm.s[slow] + mu)
        m = jnp.argmin(dist(marks, cp[None, :])).astype(jnp.int32)
        new = new.replace(trial=new.trial.replace(marks_hit=new.trial.marks_hit | (1 << m)))
    return merge(where, new, st_)


def quick_predictions(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, due: jax.Array) -> State:
    """Make the due predictions that `_quick_run_start` settles, of running trials that are
    booked with no bookkeeping or segment lookup due (their tick then moves), in
    `quick_slots(B)` slots of their own; the rest wait for the prediction slots."""
    with jax.named_scope("quick_predictions"):
        k = cfg.quick_slots(due.shape[0])
        if not cfg.model.coordinates or not k:
            return state
        c = state.sched
        cand = c.pending & c.booked & ~due & ~c.seg_due & (state.trial.status == st.RUNNING)

        def quick(sub, rows):
            ok, slow = jax.vmap(_quick_run_start, in_axes=(0, None))(sub, sp)
            return jax.vmap(_predict_now, in_axes=(0, None, 0, 0, 0))(sub, sp, tasks.marks[rows], ok, slow)

        return on_slots(quick, state, cand, k, cfg.skips_idle_slots())
