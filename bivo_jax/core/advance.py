"""docs/model.md §6 steps (3)–(8): one tick's motion, then the clock moves on.

| step | what `advance` does                                                        |
|------|----------------------------------------------------------------------------|
| (3)  | e-stop on the positions at the start of the tick (adjusted / proximity)   |
| (4)  | step lengths from the velocity functions, then the fast-arm hold           |
| (5)  | move                                                                       |
| (6)  | metrics: collision onsets, separation minimum, NaN guard (`_metrics`)      |
| (7)  | velocity reset: the fast arm reached its collision point                   |
| (8)  | deadlock timer; a deadlock suspends the trial with a request (`deadlock`)  |

The motion never gathers from the path table: each arm keeps the segment it is on
(`State.seg_*`); a step that would leave it is not taken, and the trial waits for
`refresh_segments` to look up the segment at the arc length it wanted (`seg_want`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import status as st
from .deadlock import resolve
from .geometry import dist, on_segment, path_segment
from .predict import choose_slow_arm
from .state import finish, first_or_second, is_row, merge, other, pair_rows, partner, pick, set_row
from .structure import Structure
from .types import ARRIVAL_TOL, MOVE, REQ_DEADLOCK, SimParams, State, Task
from .velocity import arc_after


def cached_points(st_: State, new_s: jax.Array, need: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Both arms' positions at arc lengths new_s from their cached segments, and
    whether an arm that needs its position (`need`) is off its segment (a miss:
    the tick waits for the lookup). A non-finite arc length is never a miss: its
    NaN position ends the trial as a numerical error."""
    c = st_.sched
    pos = jax.vmap(on_segment)((c.seg_a, c.seg_b, c.seg_c0, c.seg_c1), new_s)
    hit = (c.seg_lo <= new_s) & (new_s < c.seg_hi)
    return pos, jnp.any(need & jnp.isfinite(new_s) & ~hit)


def refresh_segments(st_: State, task: Task) -> State:
    """The gathered step's lookup for a tick that missed: each arm's segment at seg_want."""
    segs = jax.vmap(lambda path, s: path_segment(task, path, s))(st_.arm.path, st_.sched.seg_want)
    names = ("seg_a", "seg_b", "seg_c0", "seg_c1", "seg_lo", "seg_hi")
    new = st_.replace(sched=st_.sched.replace(**dict(zip(names, segs)), seg_due=jnp.asarray(False)))
    return merge(st_.sched.seg_due, new, st_)


def _stop(st_: State, a, where) -> State:
    """E-stop arm a (traced index) where `where`; count a new e-stop episode."""
    hit = is_row(st_.arm.estop, a)
    new_ep = where & ~pick(st_.arm.estop, a) & ~pick(st_.arm.estop_episode, a)
    return st_.replace(
        arm=st_.arm.replace(estop=st_.arm.estop | (hit & where), estop_episode=st_.arm.estop_episode | (hit & where)),
        counters=st_.counters.replace(emergency_stops=st_.counters.emergency_stops + new_ep),
    )


def _step_targets(st_: State, sp: SimParams, k: jax.Array, coordinate: bool, ready: jax.Array):
    """Where each moving arm's velocity function puts it after k more ticks (arc
    length, position from its cached segment), and whether the tick is taken
    (`live`: ready, and no moving arm leaves its cached segment) or waits for the
    lookup (`wait`). Steps (3)–(4) change none of the function's inputs, so an
    arm's target is known before them; an arm they stop simply does not move."""
    moving = st_.arm.phase == MOVE
    new_s = jnp.where(moving, arc_after(st_, st_.arm.x + k, sp, coordinate), st_.arm.s)
    new_pos, miss = cached_points(st_, new_s, moving)
    return new_s, new_pos, ready & ~miss, ready & miss


def _taken(st_: State, new: State, live: jax.Array, wait: jax.Array, new_s: jax.Array, k: jax.Array) -> State:
    """The end of a tick: the clock moves on by k where it was taken; a waiting
    trial asks for the segments at its targets."""
    return new.replace(trial=new.trial.replace(t=st_.trial.t + live * k),
                       sched=new.sched.replace(booked=st_.sched.booked & ~live, seg_due=wait,
                                               seg_want=jnp.where(wait, new_s, st_.sched.seg_want)))


def advance(structure: Structure, sp: SimParams, task: Task, st_: State, k=None, window_min=None,
            ready=True) -> State:
    """docs/model.md §6 steps (3)–(8), then the clock moves on: by one tick, or by k ticks that
    provably change nothing but the arms' positions (the batch layer's fast-forward,
    `batch.fast_forward.quiet_ticks`, which also gives window_min, the smallest
    separation of the ticks it skips).

    Only where `ready` and no moving arm leaves its cached segment (`_step_targets`)
    is the tick taken; elsewhere every update is masked out where it is made (a
    select of the whole state afterwards would cost a third of the tick) and a
    trial whose arm left its segment is marked `seg_due`.

    The baselines of docs/model.md §7 (a model that does not `coordinate`): no e-stop, hold, reset or deadlock;
    the arms only move and are measured.
    """
    with jax.named_scope("advance"):
        coordinate = structure.model.coordinates
        if k is None:
            k, window_min = jnp.int32(1), jnp.asarray(jnp.inf, st_.arm.s.dtype)
        target_s, target_pos, live, wait = _step_targets(st_, sp, k, coordinate, ready)
        if not coordinate:
            return _advance_free(st_, sp, k, window_min, target_s, target_pos, live, wait)
        st0 = st_
        moving = st_.arm.phase == MOVE
        # (3) emergency stop on the positions at the start of the tick
        sep = sp.arms.separation(st_.arm.pos)
        # the adjusted trials' rule (the slow arm stops within the safety radius) and the
        # others' (a proximity release, then a proximity stop) never meet in one trial, so
        # the two stops are one `_stop` of the arm each rule picks
        pair = st_.pair
        adj = pair.slow >= 0
        adj_stop = adj & (sep <= sp.safety_radius) & live
        release = ~adj & (pair.prox_arm >= 0) & (sep > sp.detection_range) & live
        pair = pair.replace(prox_arm=jnp.where(release, -1, pair.prox_arm))
        st_ = st_.replace(
            arm=st_.arm.replace(estop=jnp.where(release, st_.arm.estop & ~is_row(st_.arm.estop, st_.pair.prox_arm),
                                                st_.arm.estop)),
            pair=pair)
        cand = choose_slow_arm(st_)
        prox = ~adj & (pair.prox_arm < 0) & (pair.prev_sep > sp.safety_radius) & (sep <= sp.safety_radius)
        prox &= pick(moving, cand) & live
        st_ = _stop(st_, jnp.where(adj, pair.slow, cand), adj_stop | prox)
        st_ = st_.replace(pair=pair.replace(prox_arm=jnp.where(prox, cand, pair.prox_arm),
                                            prev_sep=jnp.where(live, sep, pair.prev_sep)))
        # (4) step lengths from the velocity functions, then the fast-arm hold
        # (an arm that cannot move is never held, so the hold reads its target only where it can)
        can = moving & ~st_.arm.estop & live
        d_now = sep  # the same for both arms (no arm has moved since step (3))
        if sp.arms.point_tips:
            d_next = dist(target_pos, partner(st_.arm.pos))
        else:  # the arm model's separation with this arm at its target, the other where it is
            d_next = jnp.stack([sp.arms.separation(set_row(st_.arm.pos, a, target_pos[a]))
                                for a in range(st_.arm.pos.shape[0])])
        held = can & partner(st_.arm.estop) & (d_next <= sp.safety_radius) & (d_next < d_now)
        # (5) move
        go = can & ~held
        advanced = go & (target_s > st_.arm.s)
        st_ = st_.replace(arm=st_.arm.replace(
            x=st_.arm.x + go * k,
            s=jnp.where(go, target_s, st_.arm.s),
            pos=jnp.where(go[:, None], target_pos, st_.arm.pos),
            held=jnp.where(live, held, st_.arm.held),
            estop_episode=st_.arm.estop_episode & ~advanced,
        ))
        # (6) metrics
        st_ = _metrics(st_, sp, k, window_min, live)
        # (7) velocity reset: the fast arm advanced to or past its collision point
        pair = st_.pair
        slow = pair.slow
        safe_slow = jnp.maximum(slow, 0)
        fast = other(safe_slow)
        reached = pick(st_.arm.s, fast) >= pair.c_fast - ARRIVAL_TOL  # within 1 µm, as the oracle
        reset = (slow >= 0) & jnp.isfinite(pair.c_fast) & pick(advanced, fast) & reached
        # The slow arm's return to v0 is not written here: the prediction the reset asks for
        # (`pending`) re-anchors every arm not at v0 (`predict_setup`) before the trial moves
        # again, with the same values, and nothing before it reads the anchor. Writing it here
        # too would cost five selects over the whole batch on every tick.
        st_ = st_.replace(
            arm=st_.arm.replace(estop=jnp.where(reset, st_.arm.estop & ~is_row(st_.arm.estop, safe_slow),
                                                st_.arm.estop)),
            pair=pair.replace(slow=jnp.where(reset, -1, slow), c_fast=jnp.where(reset, jnp.inf, pair.c_fast)),
            sched=st_.sched.replace(pending=st_.sched.pending | reset),
        )
        # (8) deadlock timer: one arm stopped by the safety rule, the other held by it
        stops_0, stops_1 = pair_rows(st_.arm.estop & partner(st_.arm.held))
        blocked = stops_0 | stops_1
        pair = st_.pair
        dl = jnp.where(live, jnp.where(blocked, pair.deadlock_ticks + 1, 0), pair.deadlock_ticks)
        deadlock = (dl >= sp.deadlock_ticks) & (st_.trial.status == st.RUNNING) & live
        stopped = first_or_second(stops_0)
        st_ = st_.replace(
            pair=pair.replace(deadlock_ticks=jnp.where(deadlock, 0, dl),
                              episode_arm=jnp.where(deadlock, -1, pair.episode_arm)),
            trial=st_.trial.replace(status=jnp.where(deadlock, st.SUSPENDED, st_.trial.status)),
            request=st_.request.replace(kind=jnp.where(deadlock, REQ_DEADLOCK, st_.request.kind),
                                        arm=jnp.where(deadlock, other(stopped), st_.request.arm)),
            counters=st_.counters.replace(
                velocity_adjustments=st_.counters.velocity_adjustments - (deadlock & (pair.episode_arm >= 0))),
        )
        st_ = resolve(structure, sp, task, st_, deadlock, stopped)  # whom to replan, to where (§6.11)
        return _taken(st0, st_, live, wait, target_s, k)


def _advance_free(st_: State, sp: SimParams, k: jax.Array, window_min: jax.Array,
                  target_s: jax.Array, target_pos: jax.Array, live: jax.Array, wait: jax.Array) -> State:
    go = (st_.arm.phase == MOVE) & live
    new = st_.replace(arm=st_.arm.replace(x=st_.arm.x + go * k, s=jnp.where(go, target_s, st_.arm.s),
                                          pos=jnp.where(go[:, None], target_pos, st_.arm.pos)))
    new = _metrics(new, sp, k, window_min, live)
    return _taken(st_, new, live, wait, target_s, k)


def _metrics(st_: State, sp: SimParams, k: jax.Array, window_min: jax.Array,
             live=True) -> State:
    """docs/model.md §6 step (6) at the end of tick t+k-1: collision onsets, separation minimum
    (window_min: that of the ticks a fast-forward skipped), NaN guard; only where
    the tick is taken (`live`)."""
    sep = sp.arms.tip_separation(st_.arm.pos)  # the point metrics are the tool tips' (an arm model adds its own)
    finite = jnp.isfinite(sep)  # as the oracle: a NaN or infinite coordinate makes the separation so
    st_ = finish(st_, st.NUMERICAL_ERROR, st_.trial.t + k, ~finite & live)
    colliding = sep < sp.collision_distance
    env = sp.arms.env_collision(st_.arm.pos, sp)
    pair = st_.pair
    return st_.replace(
        pair=pair.replace(
            min_separation=jnp.where(live, jnp.minimum(jnp.minimum(pair.min_separation, sep), window_min),
                                     pair.min_separation),
            in_collision=jnp.where(live, colliding, pair.in_collision)),
        arm=st_.arm.replace(in_env=jnp.where(live, env, st_.arm.in_env)),
        counters=st_.counters.replace(
            collisions_arm_arm=st_.counters.collisions_arm_arm + (colliding & ~pair.in_collision & live),
            collisions_arm_env=st_.counters.collisions_arm_env + jnp.sum(env & ~st_.arm.in_env & live)),
    )
