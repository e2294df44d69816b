"""Quiet-stretch fast-forwarding: how many ticks a trial may advance at once with the
result of single ticks (`quiet_ticks`, used where `SimConfig.max_skip` > 1).

On the CPU its bounds cost more than the ticks they save, so the default is tick by
tick; compacted stragglers use it (`runner`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..core.coordination import start_blocked
from ..core.geometry import on_segment, path_segment
from ..core.state import other, pair_rows
from ..core.structure import Structure
from ..core.types import ARRIVAL_TOL, FREE, MOVE, PAUSE, SimParams, State, Task
from ..core.velocity import arc_after, max_speed

DENSE = 32  # ticks of a fast-forward window evaluated one by one where the arms' motion is not linear
SKIP_MARGIN = 1e-6  # m: head-room for rounding in the fast-forward bounds (`quiet_ticks`)


def quiet_ticks(structure: Structure, sp: SimParams, task: Task, st_: State, k_max: int):
    """How many ticks k (1 … k_max) this booked trial may advance at once, and the
    smallest separation at the ends of ticks t … t+k-2 (inf when k = 1).

    k > 1 only where ticks t+1 … t+k-1 are provably quiet: no bookkeeping event
    (leg end, pause end, timeout), no velocity reset, no e-stop, hold or
    deadlock count, no collision onset (arm-arm or arm-environment). Then the
    k ticks are one tick with the velocity functions evaluated k ticks on
    (positions are recomputed from the anchor, never accumulated), and tick
    t+k-1 itself is handled in full by `advance`, so the result is that of k
    single ticks.

    The bounds: each tool tip moves at most its arc length along its path, so
    the separation and the clearance to obstacles change by at most the arcs
    travelled. k is first chosen from per-tick travel bounds, then checked
    with the exact arc lengths of tick t+k-1 (the formulas a single tick
    uses); any doubt gives k = 1. The separation minimum: where both arms
    move at S0 on one segment each (or stand), their separation is convex in
    the tick, so the minimum over the window is at one of the two ticks
    around the vertex of its parabola, evaluated exactly as single ticks
    would; otherwise (a slowed arm decelerating) every tick of a window of at
    most DENSE ticks is evaluated, and the window ends before the first tick
    that comes within the thresholds. The only
    state that differs from k single ticks is `prev_sep`, which then holds the
    separation at tick t instead of t+k-1: it is only ever compared with r_s,
    and both are beyond it.
    """
    with jax.named_scope("fast_forward"):
        coordinate, model = structure.model.coordinates, structure.model
        arm = st_.arm
        dtype = arm.s.dtype
        inf = jnp.asarray(jnp.inf, dtype)
        if k_max <= 1 or not sp.arms.point_tips:  # the bounds below are the tool tips' (`ArmModel.point_tips`)
            return jnp.int32(1), inf
        margin = jnp.asarray(SKIP_MARGIN, dtype)
        moving = arm.phase == MOVE
        if coordinate:  # a slowed arm's step: at most its velocity function's `max_speed` · S0
            free = arm.mode == FREE
            # a slowed arm whose velocity function has come to rest at its collision point
            standing = (arc_after(st_, arm.x + k_max, sp, True) == arm.s) & ~free
            speed = jnp.where(moving & ~standing, jnp.where(free, sp.s0, max_speed(sp) * sp.s0), 0)
            free = free | standing
        else:
            free = jnp.ones(moving.shape, bool)
            speed = jnp.where(moving, sp.s0, 0)
        linear = jnp.all(~moving | free)  # both at S0 on straight segments, or standing

        def room(gap, v):  # largest j with j·v < gap, inf when v = 0 (as a float)
            return jnp.where(v > 0, jnp.floor(gap / jnp.where(v > 0, v, 1)), inf)

        sep = sp.arms.separation(arm.pos)
        floor_sep = sp.collision_distance  # no tick of the window may reach it (nor r_s, where the model coordinates)
        if coordinate:
            floor_sep = jnp.maximum(floor_sep, sp.safety_radius)
        clear = sp.arms.env_clearance(arm.pos, sp)
        segs = jax.vmap(lambda path, s: path_segment(task, path, s))(arm.path, arm.s)  # each arm's segment
        v_a, v_b = pair_rows(speed)
        to_end = arm.path_len - ARRIVAL_TOL - 2 * margin - arm.s
        stops_short = (arm.anchor_s + arm.mu < arm.path_len - ARRIVAL_TOL - 2 * margin) & ~free
        bounds = [jnp.where(linear, room(sep - floor_sep - 2 * margin, v_a + v_b), inf),  # the pair's separation
                  room(clear - 2 * margin, speed),  # each arm's clearance
                  jnp.where(stops_short, inf, room(to_end, speed)),  # its leg's end
                  room(segs[5] - 2 * margin - arm.s, speed)]  # it stays on its segment
        slow, c_fast = st_.pair.slow, st_.pair.c_fast
        fast = other(jnp.maximum(slow, 0))
        resets = (slow >= 0) & jnp.isfinite(c_fast)
        if coordinate:
            bounds.append(jnp.where(resets, room(c_fast - ARRIVAL_TOL - 2 * margin - arm.s[fast], speed[fast]), inf))
        k = 1 + jnp.min(jnp.concatenate([jnp.atleast_1d(b) for b in bounds]))  # ticks t+1 … t+k-1 within every bound
        k = jnp.clip(jnp.nan_to_num(k, nan=1.0, posinf=k_max), 1, k_max).astype(jnp.int32)
        # a pause ends at pause_end; an overdue one (its leg start held back) only stays
        # quiet while it is held back, and this tick's bookkeeping may just have released it
        pausing = arm.phase == PAUSE
        t = st_.trial.t
        wait = jnp.where(arm.pause_end > t, arm.pause_end - t, jnp.where(start_blocked(model, st_), k_max, 1))
        k = jnp.minimum(k, jnp.min(jnp.where(pausing, wait, k_max)))
        k = jnp.clip(jnp.minimum(k, sp.max_ticks - t), 1, k_max)
        if sp.arms.sample_every:  # no sample's tick is skipped: the window ends at the next one
            k = jnp.clip(jnp.minimum(k, sp.arms.next_sample(st_.samples) - t), 1, k_max)

        def arc(j):  # the arms' arc lengths at the end of tick t+j-1, as single ticks compute them
            return jnp.where(moving, arc_after(st_, arm.x + j, sp, coordinate), arm.s)

        def pos_at(j):
            return jnp.where(moving[:, None], jax.vmap(on_segment)(segs, arc(j)), arm.pos)

        # Linear window: the separation is convex in the tick; its minimum is next to the vertex.
        along = (segs[1] - segs[0]) * (sp.s0 / jnp.maximum(segs[3] - segs[2], 1e-30))[:, None]
        vel = jnp.where(speed[:, None] > 0, along, 0)
        (p_a, p_b), (vel_a, vel_b) = pair_rows(arm.pos), pair_rows(vel)
        rel, w = p_a - p_b, vel_a - vel_b
        ww = jnp.dot(w, w)
        vertex = jnp.nan_to_num(jnp.where(ww > 0, -jnp.dot(rel, w) / jnp.where(ww > 0, ww, 1), 1), posinf=k_max, neginf=1)
        j_lo = jnp.clip(jnp.floor(jnp.clip(vertex, 1, k_max)).astype(jnp.int32), 1, jnp.maximum(k - 1, 1))
        j_hi = jnp.clip(j_lo + 1, 1, jnp.maximum(k - 1, 1))
        linear_min = jnp.minimum(sp.arms.separation(pos_at(j_lo)), sp.arms.separation(pos_at(j_hi)))
        # Any other window: every tick of the first DENSE evaluated; k stops before the first within floor_sep.
        js = jnp.arange(1, DENSE, dtype=jnp.int32)
        dense = jax.vmap(lambda j: sp.arms.separation(pos_at(j)))(js)
        first_low = jnp.min(jnp.where(dense <= floor_sep + margin, js, DENSE))
        k = jnp.where(linear, k, jnp.minimum(k, first_low))
        dense_min = jnp.min(jnp.where(js < k, dense, inf))
        window_min = jnp.where(linear, linear_min, dense_min)

        # the checks, at tick t+k-1 (the windows' arc lengths are monotone in the tick)
        s_j = arc(k - 1)
        travel = s_j - arm.s
        lo, hi = segs[4], segs[5]
        ok = jnp.all(~moving | ((arm.path_len - s_j > ARRIVAL_TOL) & (s_j >= lo) & (s_j < hi)))
        t_a, t_b = pair_rows(travel)
        ok &= ~linear | (sep - t_a - t_b > floor_sep + margin)
        ok &= window_min > floor_sep + margin
        # tick t's own separation, which its e-stop rule reads (step (3)): the linear bound holds
        # it above the floor, the dense window's ticks begin at t+1
        ok &= sep > floor_sep + margin
        ok &= jnp.all((travel <= 0) | (clear > travel + margin))
        ok &= jnp.all(jnp.isfinite(arm.pos)) & jnp.all(jnp.isfinite(arm.path_len)) & jnp.all(jnp.isfinite(s_j))
        if coordinate:
            ok &= ~resets | ~moving[fast] | (s_j[fast] < c_fast - ARRIVAL_TOL)
            ok &= ~jnp.any(arm.estop) & (st_.pair.prox_arm < 0)
        k = jnp.where(ok, k, 1)
        return k, jnp.where(k > 1, window_min, inf)
