"""Host conversion: a batch of `tasks.TaskArrays` into the device form the loop reads
(`core.types.Task`, batch-major)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..core.types import Task
from ..tasks import TaskArrays


def to_device_tasks(arrs: TaskArrays, dtype=jnp.float32, slot_waypoints: int = 32) -> Task:
    """Device form of a batch: its legs, then each arm's (empty) replan slot, in one table
    as wide as the longest leg or `slot_waypoints`, whichever is more. Only the legs'
    own waypoints travel; the padding is written on the device (`_path_table`)."""
    w = max(arrs.legs_pts.shape[2], slot_waypoints)
    host = np.dtype(dtype)  # cast before the transfer: a million trials' legs are gigabytes
    slots = (arrs.n_trials, arrs.start.shape[1])  # a replan slot per arm, two waypoints long
    n = np.concatenate([np.sum(np.isfinite(arrs.legs_cum), axis=-1), np.full(slots, 2)], axis=1)
    length = np.concatenate([arrs.legs_len, np.zeros(slots)], axis=1)
    f = lambda a: jnp.asarray(np.asarray(a, host))
    i = lambda a: jnp.asarray(a, jnp.int32)
    start = f(arrs.start)
    pts, cum = _path_table(f(arrs.legs_pts), f(arrs.legs_cum), start, w)
    return Task(
        paths_pts=pts,
        paths_cum=cum,
        paths_n=i(n),
        paths_len=f(length),
        legs_ok=jnp.asarray(arrs.legs_ok),
        leg_kind=i(arrs.leg_kind),
        start=start,
        objects=f(arrs.objects),
        side=i(arrs.side),
        marks=f(arrs.marks),
        script_legs=i(arrs.script_legs),
        script_pauses=i(arrs.script_pauses),
        initial_pause=i(arrs.initial_pause),
    )


@functools.partial(jax.jit, static_argnames="w")
def _path_table(legs_pts, legs_cum, start, w: int):
    """The (B, L + A, w) path table from the legs (B, L, n) and the A arms' starts: each leg
    padded by repeating its last point (never reached) with arc lengths inf, then each arm's
    replan slot holding its start as a zero-length path."""
    b, n_leg, n = legs_pts.shape[:3]
    arms = start.shape[1]
    inf = jnp.asarray(jnp.inf, legs_cum.dtype)
    legs = jnp.concatenate([legs_pts, jnp.broadcast_to(legs_pts[:, :, -1:], (b, n_leg, w - n, 3))], axis=2)
    slots = jnp.broadcast_to(start[:, :, None, :], (b, arms, w, 3))
    cum_legs = jnp.concatenate([legs_cum, jnp.full((b, n_leg, w - n), inf)], axis=2)
    cum_slots = jnp.where(jnp.arange(w) < 2, jnp.zeros((), legs_cum.dtype), inf)
    cum = jnp.concatenate([cum_legs, jnp.broadcast_to(cum_slots, (b, arms, w))], axis=1)
    return jnp.concatenate([legs, slots], axis=1), cum
