"""docs/model.md §6 step (1): task bookkeeping — leg ends, pauses, leg starts, object claims,
then trial completion and timeout.

| function        | what it does                                                          |
|-----------------|-----------------------------------------------------------------------|
| `bookkeeping`   | the stage, arm by arm in order (one loop body with a traced arm index) |
| `nearest_object`| the object an arm claims (also a deferring arm's next, `deadlock`)    |

The coordination model acts through its hooks (`coordination.CoordinationModel`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import status as st
from ..params import SWAPPING_RESOLUTIONS
from ..tasks import KIND_TO_BOWL, KIND_TO_HOME, PICK_AND_PLACE
from .geometry import dist
from .state import anchor, finish, other, pick, set_row
from .coordination import CoordinationModel
from .structure import Structure
from .types import ARRIVAL_TOL, DONE, MOVE, PAUSE, WAIT, SimParams, State, Task


# ---- (1) bookkeeping ----------------------------------------------------------------


def nearest_object(task: Task, st_: State, a: int | jax.Array, model: CoordinationModel,
                   excluded=None) -> tuple[jax.Array, jax.Array]:
    """The object arm a claims from where it stands (docs/model.md §3): the nearest
    unclaimed one by Euclidean distance (ties: the lowest index) that the model lets it
    claim and that is not `excluded` ((N,) bool); and whether there is one."""
    d_obj = dist(task.objects, st_.arm.pos[a][None, :])
    d_obj = jnp.where(st_.trial.claimed, jnp.inf, d_obj)
    if model.claimable is not None:
        d_obj = jnp.where(model.claimable(task, a), d_obj, jnp.inf)
    if excluded is not None:
        d_obj = jnp.where(excluded, jnp.inf, d_obj)
    best = jnp.argmin(d_obj).astype(jnp.int32)
    return best, jnp.isfinite(d_obj[best])


def _bookkeep_arm(st_: State, a: int | jax.Array, task: Task, sp: SimParams, mode: int,
                  model: CoordinationModel) -> State:
    t = st_.trial.t
    # every write below is masked by an event of a running trial not yet booked this tick
    running = (st_.trial.status == st.RUNNING) & ~st_.sched.booked
    p_steps = task.script_legs.shape[1]
    n_obj = task.objects.shape[0]
    # leg end
    arrived = running & (st_.arm.phase[a] == MOVE) & (st_.arm.path_len[a] - st_.arm.s[a] <= ARRIVAL_TOL)
    last_pt = st_.arm.goal[a]
    pair = st_.pair
    st_ = st_.replace(
        arm=st_.arm.replace(s=set_row(st_.arm.s, a, st_.arm.path_len[a], arrived),
                            pos=set_row(st_.arm.pos, a, last_pt, arrived),
                            estop=set_row(st_.arm.estop, a, False, arrived)),
        pair=pair.replace(episode_arm=jnp.where(arrived & (pair.episode_arm == a), -1, pair.episode_arm),
                          c_fast=jnp.where(arrived & (pair.slow == a), jnp.inf, pair.c_fast),
                          slow=jnp.where(arrived & (pair.slow == a), -1, pair.slow),
                          prox_arm=jnp.where(arrived & (pair.prox_arm == a), -1, pair.prox_arm)),
        sched=st_.sched.replace(pending=st_.sched.pending | arrived),
    )
    st_ = anchor(st_, a, arrived)
    if sp.deadlock_resolution in SWAPPING_RESOLUTIONS:  # a swapped leg ends: the arm that waited for it goes on (§6.11)
        waited = arrived & (pick(st_.arm.phase, other(a)) == WAIT)
        st_ = st_.replace(arm=st_.arm.replace(phase=set_row(st_.arm.phase, other(a), MOVE, waited)))
    kind = st_.arm.kind[a]
    if mode == PICK_AND_PLACE:
        # a model's cycles may end at home, where the arm waits for its next turn
        to_done = (kind == KIND_TO_HOME) & model.ends_at_home
        pause = jnp.where(kind == KIND_TO_HOME, 0, sp.pause_ticks)
        dropping = arrived & (kind == KIND_TO_BOWL)
        st_ = st_.replace(arm=st_.arm.replace(carrying=set_row(st_.arm.carrying, a, -1, dropping)))
    else:
        step = st_.arm.script_step[a]
        nxt = jnp.minimum(step + 1, p_steps - 1)
        to_done = (step + 1 >= p_steps) | (task.script_legs[a, nxt] < 0)
        pause = task.script_pauses[a, jnp.clip(step, 0, p_steps - 1)]
    st_ = st_.replace(arm=st_.arm.replace(
        phase=set_row(st_.arm.phase, a, jnp.where(to_done, DONE, PAUSE), arrived),
        pause_end=set_row(st_.arm.pause_end, a, t + pause, arrived & ~to_done),
    ))
    if model.on_arrival_home is not None:
        st_ = model.on_arrival_home(st_, a, arrived & (kind == KIND_TO_HOME))
    # pause end: start the next leg
    begin = running & (st_.arm.phase[a] == PAUSE) & (t >= st_.arm.pause_end[a])
    if mode == PICK_AND_PLACE:
        carrying = st_.arm.carrying[a]
        dropped = begin & (st_.arm.kind[a] == KIND_TO_BOWL) & (t == st_.arm.pause_end[a])  # a drop ends now
        if model.on_drop_end is not None:
            st_ = model.on_drop_end(st_, a, dropped)
        if model.start_blocked is not None:
            begin = begin & ~model.start_blocked(st_)[a]
        best, have = nearest_object(task, st_, a, model)
        at_home = (st_.arm.leg[a] < 0) | (st_.arm.kind[a] == KIND_TO_HOME)
        if model.claims_only_at_home:
            have = have & at_home  # after a drop it goes home first
        claim = begin & (carrying < 0) & have
        leg = jnp.where(
            carrying >= 0,
            2 * n_obj + carrying,
            jnp.where(have, jnp.where(at_home, a * n_obj + best, 3 * n_obj + best), jnp.where(at_home, -1, 4 * n_obj + a)),
        )
        st_ = st_.replace(
            trial=st_.trial.replace(claimed=st_.trial.claimed.at[best].set(st_.trial.claimed[best] | claim)),
            arm=st_.arm.replace(carrying=set_row(st_.arm.carrying, a, best, claim)),
        )
        if model.on_bowl_leg is not None:
            st_ = model.on_bowl_leg(st_, a, begin & (carrying >= 0) & task.legs_ok[leg])
    else:
        step = st_.arm.script_step[a] + 1
        leg = jnp.where(step < p_steps, task.script_legs[a, jnp.minimum(step, p_steps - 1)], -1)
        st_ = st_.replace(arm=st_.arm.replace(script_step=set_row(st_.arm.script_step, a, step, begin)))
    leg = leg.astype(jnp.int32)
    done = begin & (leg < 0)
    safe_leg = jnp.maximum(leg, 0)
    failed = begin & (leg >= 0) & ~task.legs_ok[safe_leg]
    start = begin & (leg >= 0) & ~failed
    st_ = finish(st_, st.PLANNING_FAILED, t, failed)
    st_ = st_.replace(
        arm=st_.arm.replace(
            phase=set_row(st_.arm.phase, a, jnp.where(done, DONE, MOVE), done | start),
            leg=set_row(st_.arm.leg, a, leg, start),
            path=set_row(st_.arm.path, a, safe_leg, start),
            path_len=set_row(st_.arm.path_len, a, task.paths_len[safe_leg], start),
            goal=set_row(st_.arm.goal, a, task.paths_pts[safe_leg, task.paths_n[safe_leg] - 1], start),
            kind=set_row(st_.arm.kind, a, task.leg_kind[safe_leg], start),
            s=set_row(st_.arm.s, a, 0, start),
            done_replanned=set_row(st_.arm.done_replanned, a, False, start),
            pos=set_row(st_.arm.pos, a, task.paths_pts[safe_leg, 0], start),
        ),
        sched=st_.sched.replace(pending=st_.sched.pending | done | start,
                                seg_lo=set_row(st_.sched.seg_lo, a, jnp.inf, start),
                                seg_hi=set_row(st_.sched.seg_hi, a, -jnp.inf, start)),
    )
    return anchor(st_, a, start)


def bookkeeping(structure: Structure, sp: SimParams, task: Task, st_: State) -> State:
    """docs/model.md §6 step (1), arm by arm (arm 1 before arm 2); then trial completion and timeout."""
    with jax.named_scope("bookkeeping"):
        mode, model = structure.mode, structure.model
        run_it = ~st_.sched.booked & (st_.trial.status == st.RUNNING)
        # arm by arm, as one loop body with a traced arm index: the state machine is compiled
        # once instead of once per arm (a third of the loop's compile), and runs faster too.
        # Every write is masked by `run_it` where it is made (`_bookkeep_arm`'s events), so a
        # trial already booked or not running comes out unchanged without a select of every field.
        arms = st_.arm.phase.shape[0]
        new = jax.lax.fori_loop(0, arms, lambda a, s: _bookkeep_arm(s, a, task, sp, mode, model), st_)
        all_done = jnp.all(new.arm.phase == DONE)
        new = finish(new, st.OK, new.trial.t, all_done & run_it)
        new = finish(new, st.TIMEOUT, new.trial.t, (new.trial.t >= sp.max_ticks) & run_it)
        return new.replace(sched=new.sched.replace(booked=st_.sched.booked | run_it))
