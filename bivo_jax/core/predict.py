"""docs/model.md §6 step (2): collision prediction (docs/model.md §5) and the response to it.

| function          | what it does                                                       |
|-------------------|--------------------------------------------------------------------|
| `collision_run`   | first run [k_first, k_last] of future ticks 0..H within δc         |
| `search_start` … `search_result` | that search, trip by trip (the batch layer runs the trips in slots) |
| `choose_slow_arm` | the arm whose goal is nearest the other arm (a lone mover)         |
| `run_slow_arm`    | the arm a run slows: that arm, or with hysteresis the encounter's  |
| `predict_setup`   | what a prediction does before its search (e-stops off, re-anchor)  |
| `predict_apply`   | its outcome: slow-down, DONE-arm replan request, common goal, clear|
| `predict`         | the stage: `predict_setup`, `collision_run`, `predict_apply`       |

The collision run is found exactly at tick resolution, without evaluating every
tick: blocks of `BLOCK` ticks are evaluated, each read through all the phases it
settles (opening stretch, entry, exit), and the gaps between them are skipped by the
larger of two safe bounds: the Lipschitz bound |Δd| ≤ 2·S0 per tick (both arms move
at most S0 per tick), and, where the arm model's separation is the tool tips'
distance (`ArmModel.point_tips`), the exact entry or exit of the current pair of
straight segments solved as a quadratic, less `EXACT_MARGIN`. So no tick is skipped
whose side of δc is in doubt (`tests/test_scenes.py` checks it against the dense
per-tick check), and a prediction takes about two blocks.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from .. import status as st
from ..params import SWAPPING_RESOLUTIONS
from .geometry import arm_point, dist, dot3, on_segment, path_row, segment_index
from .state import anchor, finish, first_or_second, other, pair_rows, partner
from .types import (ADJUSTED, ARRIVAL_TOL, DONE, DONE_ARM_MARGIN, FREE, GROWTH_TOL, MOVE, REQ_DONE_ARM, WAIT,
                    SimParams, State, Task)
from .structure import Structure
from .velocity import velocity_aux

BLOCK = 32  # ticks evaluated per step of the collision-run search
LIPSCHITZ_MARGIN = 1.001  # head-room on 2·S0 for rounding in the skip bound
EXACT_MARGIN = 5e-5  # m: head-room for rounding where the search solves a segment pair's stay within δc


def choose_slow_arm(st_: State) -> jax.Array:
    m0, m1 = pair_rows(st_.arm.phase == MOVE)
    d0, d1 = pair_rows(dist(st_.arm.goal, partner(st_.arm.pos)))  # each arm's goal to the other arm
    return first_or_second(jnp.where(m0 != m1, m0, d0 <= d1))  # a lone mover; else the nearer goal (ties: first)


def run_slow_arm(st_: State, sp: SimParams) -> jax.Array:
    """The arm a prediction that finds a run slows (docs/model.md §6.1): with `slow_hysteresis`
    "encounter", in a re-check (a velocity reset released the episode's arm: no arm slowed,
    the episode goes on) that arm, else `choose_slow_arm`."""
    pair = st_.pair
    recheck = (pair.slow < 0) & (pair.episode_arm >= 0)
    return jnp.where(sp.hysteresis & recheck, pair.episode_arm, choose_slow_arm(st_))


# ---- (2) collision prediction (docs/model.md §5) ---------------------------------------------


def _remaining_ticks(st_: State, sp: SimParams) -> jax.Array:
    rem = st_.arm.path_len - st_.arm.s
    return jnp.maximum(0, jnp.ceil((rem - ARRIVAL_TOL) / sp.s0)).astype(jnp.int32)


def _future_distance(st_: State, task: Task, sp: SimParams, k: jax.Array):
    """Separation d at future ticks k (a run of consecutive ticks), both arms at
    default speed, and its growth d[i+1] - d[i].

    The growth decides whether arms already within δc are departing, against a
    threshold of 1 nm per tick (docs/model.md §5): far below float32 resolution of d
    itself (~4 nm at 5 cm). So it is computed from the arms' displacements,
    which on a straight segment are exactly S0 along it:
    d' - d = Δr · (2 r + Δr) / (d' + d), with r the separation vector.
    """
    moving = st_.arm.phase == MOVE
    dtype = st_.arm.s.dtype

    def along(pts, cum, n, length, s0_arc, a):
        raw = s0_arc + k.astype(dtype) * sp.s0
        s = jnp.minimum(raw, length)
        seg = jax.vmap(segment_index, in_axes=(None, None, 0))(cum, n, s)  # point_at's segment, once
        a0, a1, c0, c1 = pts[seg], pts[seg + 1], cum[seg], cum[seg + 1]
        p = on_segment((a0, a1, c0[:, None], c1[:, None]), s[:, None])
        e = a1 - a0
        seg_len = c1 - c0
        # exact per-tick step: S0 while short of the end; the remainder, then 0, at the end
        ds = jnp.where(raw[1:] <= length, sp.s0, s[1:] - s[:-1])
        step = e[:-1] * (ds / jnp.where(seg_len[:-1] > 0, seg_len[:-1], 1))[:, None]
        same = seg[1:] == seg[:-1]
        # past the last tick: the velocity on its segment, and the ticks that surely stay on it
        vel = e[-1] * (sp.s0 / jnp.where(seg_len[-1] > 0, seg_len[-1], 1))
        left = jnp.floor((c1[-1] - s[-1]) / sp.s0) - 1
        return p, jnp.where(same[:, None], step, p[1:] - p[:-1]), vel, left

    def future(a):
        pts, cum, n = path_row(task, st_.arm.path[a])
        p, dp, vel, left = along(pts, cum, n, st_.arm.path_len[a], st_.arm.s[a], a)
        p = jnp.where(moving[a], p, st_.arm.pos[a][None, :])
        dp = jnp.where(moving[a], dp, 0)
        return p, dp, jnp.where(moving[a], vel, 0), jnp.where(moving[a], left, jnp.inf)

    p, dp, vel, left = (jnp.stack(x) for x in zip(*[future(a) for a in range(moving.shape[0])]))
    d = jax.vmap(sp.arms.separation)(jnp.swapaxes(p, 0, 1))
    (p0, p1), (dp0, dp1), (v0, v1) = pair_rows(p), pair_rows(dp), pair_rows(vel)
    if sp.arms.point_tips:
        r = p0[:-1] - p1[:-1]
        dr = dp0 - dp1
        growth = dot3(dr, 2 * r + dr) / jnp.maximum(d[1:] + d[:-1], 1e-30)
    else:
        growth = d[1:] - d[:-1]
    return d, growth, (p0[-1] - p1[-1], v0 - v1, jnp.min(left))


def _linear_ticks(tail, radius: jax.Array, within: bool) -> jax.Array:
    """Ticks j >= 0 past the last evaluated tick through which the separation surely stays
    within `radius` (within=True) or outside it, where both tool tips move linearly:
    r0 + j v, for the `left` ticks they surely stay on their segments. 0 where the last
    tick is not strictly on that side. ‖r0 + j v‖ is convex, so its sub-level set is an
    interval and every tick up to the returned one is on the same side."""
    r0, v, left = tail
    a = dot3(v, v)
    b = 2 * dot3(r0, v)
    c = dot3(r0, r0) - radius * radius
    disc = b * b - 4 * a * c
    root = jnp.sqrt(jnp.maximum(disc, 0))
    left = jnp.minimum(left, 2.0**30)
    # the roots of a j² + b j + c in their cancellation-free forms
    if within:  # c < 0: one root each side of 0; the larger one
        q = b + root
        up = jnp.where(b >= 0, -2 * c / jnp.where(q > 0, q, 1), (root - b) / jnp.where(a > 0, 2 * a, 1))
        j = jnp.minimum(jnp.where((b >= 0) & (q <= 0), jnp.inf, up), left)  # q <= 0: no relative motion
        ok = c < 0
    else:  # c > 0: a root ahead only when closing in (b < 0) and the line gets within radius
        enters = (b < 0) & (disc >= 0)
        j = jnp.where(enters, jnp.minimum(2 * c / jnp.where(enters, root - b, 1), left), left)
        ok = c > 0
    return jnp.where(ok, jnp.maximum(jnp.floor(j), 0), 0).astype(jnp.int32)


# search phases (the carry's `phase`)
STRETCH, ENTRY, EXIT, FINISHED = range(4)


def search_start(st_: State, sp: SimParams, active=True) -> tuple:
    """The search's carry before its first trip: (k, phase, k_first, k_last, found, h);
    active=False: already finished (no trips)."""
    moving = st_.arm.phase == MOVE
    rem = _remaining_ticks(st_, sp)
    # the horizon: the moving arms' least remaining ticks (no arm moving: the search finds nothing)
    h = jnp.min(jnp.where(moving, rem, jnp.max(rem)))
    return (jnp.int32(0), jnp.where(active, STRETCH, FINISHED).astype(jnp.int32), jnp.int32(0), jnp.int32(0),
            jnp.asarray(False), h.astype(jnp.int32))


def search_trip(st_: State, task: Task, sp: SimParams, c: tuple) -> tuple:
    """One trip of the search: one block of ticks, read through as far as it goes (a phase
    that ends inside the block hands its tick to the next phase, which reads on from there),
    then the skip to the next block."""
    k, phase, k_first, k_last, found, h = c
    dc = sp.detection_range
    lip = 2 * sp.s0 * LIPSCHITZ_MARGIN
    offs = jnp.arange(BLOCK + 1, dtype=jnp.int32)
    ks = k + offs
    d, growth, tail = _future_distance(st_, task, sp, jnp.minimum(ks, h))
    valid = ks <= h
    inside = (d <= dc) & valid
    # STRETCH: departing arms already within δc are not a conflict
    grow = growth > GROWTH_TOL
    brk = ~((ks[:-1] < h) & inside[:-1] & grow)
    has_brk = jnp.any(brk)
    j = jnp.argmax(brk).astype(jnp.int32)
    in_stretch = phase == STRETCH
    at = jnp.where(in_stretch, j, 0)
    phase = jnp.where(in_stretch & has_brk, jnp.where(inside[j], EXIT, ENTRY), phase)
    k_first = jnp.where(in_stretch & has_brk & inside[j], ks[j], k_first)
    # ENTRY: first tick within δc, else skip ahead by the Lipschitz bound
    in_entry = phase == ENTRY
    entering = inside & (offs >= at)
    has_in = jnp.any(entering)
    ji = jnp.argmax(entering).astype(jnp.int32)
    gap = jnp.floor((d[BLOCK] - dc) / lip).astype(jnp.int32)
    if sp.arms.point_tips:
        gap = jnp.maximum(gap, _linear_ticks(tail, dc + EXACT_MARGIN, within=False))
    e_over = ~has_in & (ks[BLOCK] >= h)
    phase = jnp.where(in_entry, jnp.where(has_in, EXIT, jnp.where(e_over, FINISHED, ENTRY)), phase)
    k_first = jnp.where(in_entry & has_in, ks[ji], k_first)
    at = jnp.where(in_entry & has_in, ji, at)
    # EXIT: first tick outside δc (or past the horizon) ends the run
    in_exit = phase == EXIT
    leaving = ~inside & (offs >= at)
    has_out = jnp.any(leaving)
    jo = jnp.argmax(leaving).astype(jnp.int32)
    room = jnp.floor((dc - d[BLOCK]) / lip).astype(jnp.int32)
    if sp.arms.point_tips:
        room = jnp.maximum(room, _linear_ticks(tail, dc - EXACT_MARGIN, within=True))
    ends = in_exit & has_out
    new_k = jnp.select([phase == STRETCH, phase == ENTRY], [k + BLOCK, ks[BLOCK] + jnp.maximum(1, gap)],
                       ks[BLOCK] + jnp.maximum(1, room))
    return (new_k, jnp.where(ends, FINISHED, phase).astype(jnp.int32), k_first,
            jnp.where(ends, jnp.minimum(ks[jo] - 1, h), k_last), found | ends, h)


def search_result(st_: State, c: tuple) -> tuple:
    _, _, k_first, k_last, found, _ = c
    return found & jnp.any(st_.arm.phase == MOVE), k_first, k_last


def collision_run(st_: State, task: Task, sp: SimParams, active=True):
    """First contiguous run [k_first, k_last] of ticks 0..H within δc (docs/model.md §5).

    Returns (found, k_first, k_last). Exact at tick resolution: see the module
    docstring for the block-and-skip search. active=False: no search (under
    vmap, a lane whose prediction is not due then adds no trips to the loop).
    The gathered step runs the same trips over its slots with `search_slots`.

    The search is a `lax.while_loop`, which has no reverse-mode gradient; its results are
    integers, piecewise constant in the parameters, so its inputs' gradients are stopped
    here (`rollout`: a gradient through `step` then passes around it).
    """
    with jax.named_scope("collision_run"):
        st_, sp = jax.lax.stop_gradient((st_, sp))
        return search_result(st_, search_trips(st_, task, sp, search_start(st_, sp, active)))


def search_trips(st_: State, task: Task, sp: SimParams, c: tuple,
                  limit: Optional[int] = None) -> tuple:
    """Trips of the search from carry `c` until it finishes, or after `limit` trips."""
    if limit is None:
        return jax.lax.while_loop(lambda c: c[1] != FINISHED, lambda c: search_trip(st_, task, sp, c), c)
    c, _ = jax.lax.while_loop(lambda cn: (cn[0][1] != FINISHED) & (cn[1] < limit),
                              lambda cn: (search_trip(st_, task, sp, cn[0]), cn[1] + 1), (c, jnp.int32(0)))
    return c


def _slow_down(st_: State, slow, mu, c_fast, where, sp: SimParams) -> State:
    st_ = anchor(st_, slow, where, ADJUSTED, mu, velocity_aux(mu, sp))  # slow: a traced arm index
    pair = st_.pair
    new_episode = where & (pair.episode_arm != slow)
    return st_.replace(
        pair=pair.replace(slow=jnp.where(where, slow, pair.slow), c_fast=jnp.where(where, c_fast, pair.c_fast),
                          episode_arm=jnp.where(where, slow, pair.episode_arm)),
        counters=st_.counters.replace(adjustment_updates=st_.counters.adjustment_updates + where,
                                      velocity_adjustments=st_.counters.velocity_adjustments + new_episode),
    )


def predict(structure: Structure, sp: SimParams, task: Task, st_: State, active=True) -> State:
    """docs/model.md §5–§6: one prediction; its outcome replaces what came before (active=False:
    the result is to be discarded, and its search is skipped)."""
    with jax.named_scope("predict"):
        st_ = predict_setup(st_)
        return predict_apply(st_, sp, structure.replan_done_arm, *collision_run(st_, task, sp, active), task)


def predict_setup(st_: State) -> State:
    """What a prediction does before its search."""
    with jax.named_scope("predict_setup"):
        st_ = st_.replace(arm=st_.arm.replace(estop=jnp.zeros_like(st_.arm.estop)),
                          pair=st_.pair.replace(prox_arm=jnp.asarray(-1, jnp.int32)),
                          sched=st_.sched.replace(pending=jnp.asarray(False)),
                          counters=st_.counters.replace(predictions=st_.counters.predictions + 1))
        for a in range(st_.arm.mode.shape[0]):
            st_ = anchor(st_, a, st_.arm.mode[a] != FREE)  # an arm already at v0 keeps its anchor
        return st_


def path_slow_down(st_: State, sp: SimParams, slow, k_c, where) -> tuple[State, jax.Array]:
    """A run's response (docs/model.md §6): slow arm `slow` to its collision point k_c ticks ahead (mu,
    at most its remaining path), the fast arm's collision point, where `where`; and mu."""
    moving = st_.arm.phase == MOVE
    fast = other(slow)
    rem = st_.arm.path_len - st_.arm.s
    ahead = k_c.astype(rem.dtype) * sp.s0
    mu = jnp.minimum(ahead, rem[slow])
    c_fast = jnp.where(moving[fast], jnp.minimum(st_.arm.s[fast] + ahead, st_.arm.path_len[fast]), jnp.inf)
    return _slow_down(st_, slow, mu, c_fast, where, sp), mu


def predict_apply(st_: State, sp: SimParams, replan_done_arm: bool, found, k_first, k_last, task: Task) -> State:
    """A prediction's outcome, given its search's collision run (docs/model.md §5–§6)."""
    with jax.named_scope("predict_apply"):
        moving = st_.arm.phase == MOVE
        both = jnp.all(moving)
        k_c = jnp.where(both & sp.reset_last, k_last, k_first)
        slow = run_slow_arm(st_, sp)
        fast = other(slow)
        goal = st_.arm.goal
        rem = st_.arm.path_len - st_.arm.s
        # the other arm is DONE and will never move: replan around it (once per leg); a leg
        # already detoured around it goes on at v0: the detour was the response
        done_case = found & (st_.arm.phase[fast] == DONE) & ~st_.arm.done_replanned[slow] & replan_done_arm
        detoured = found & (st_.arm.phase[fast] == DONE) & st_.arm.done_replanned[slow] & replan_done_arm
        g_to_done = dist(goal[slow], st_.arm.pos[fast])
        sphere = sp.detection_range + DONE_ARM_MARGIN
        radius = jnp.where(g_to_done < sphere, sp.safety_radius, sphere)
        goal_blocked = done_case & (g_to_done <= sp.safety_radius)  # within r_s (≤): no replan can end there
        st_ = finish(st_, st.PLANNING_FAILED, st_.trial.t, goal_blocked)
        ask = done_case & ~goal_blocked
        st_ = st_.replace(
            arm=st_.arm.replace(done_replanned=jnp.where(done_case, st_.arm.done_replanned.at[slow].set(True),
                                                         st_.arm.done_replanned)),
            trial=st_.trial.replace(status=jnp.where(ask, st.SUSPENDED, st_.trial.status)),
            request=st_.request.replace(kind=jnp.where(ask, REQ_DONE_ARM, st_.request.kind),
                                        arm=jnp.where(ask, slow, st_.request.arm),
                                        size=jnp.where(ask, radius, st_.request.size)),
        )
        found = found & ~detoured
        if sp.deadlock_resolution in SWAPPING_RESOLUTIONS:
            # the other arm WAITs for this arm's swapped leg, which was planned around it (§6.11):
            # waiting for it would never end, so the arm goes on at v0 (the safety radius applies)
            found = found & (st_.arm.phase[fast] != WAIT)
        path_case = found & ~done_case
        st_ = st_.replace(counters=st_.counters.replace(collisions_detected=st_.counters.collisions_detected + found))
        st_, mu = path_slow_down(st_, sp, slow, k_c, path_case)
        if task.marks.shape[0]:
            # which crossing this response is about: the mark nearest the slow arm's collision point
            cp = arm_point(task, st_.arm.path[slow], st_.arm.s[slow] + mu)
            m = jnp.argmin(dist(task.marks, cp[None, :])).astype(jnp.int32)
            hit = st_.trial.marks_hit
            st_ = st_.replace(trial=st_.trial.replace(marks_hit=jnp.where(path_case, hit | (1 << m), hit)))
        common = ~found & both & (dist(*pair_rows(goal)) <= sp.detection_range)
        rem0, rem1 = pair_rows(rem)
        slow_cg = first_or_second(rem0 >= rem1)  # the arm with more path left (ties: the first)
        st_ = _slow_down(st_, slow_cg, rem[slow_cg], jnp.asarray(jnp.inf, rem.dtype), common, sp)
        clear = ~found & ~common
        pair = st_.pair
        return st_.replace(pair=pair.replace(slow=jnp.where(clear, -1, pair.slow),
                                             c_fast=jnp.where(clear, jnp.inf, pair.c_fast),
                                             episode_arm=jnp.where(clear, -1, pair.episode_arm)))
