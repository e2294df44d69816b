"""docs/model.md §6.11: which arm a declared deadlock replans, and to where (`deadlock_resolution`).

| function    | what it does                                                              |
|-------------|---------------------------------------------------------------------------|
| `in_volume` | whether points lie strictly inside the temporary volume at a centre       |
| `resolve`   | a deadlock's request where the held arm's goal is in the volume: swap, defer, defer_swap |

Step (8) (`advance`) declares the deadlock and suspends the trial with the thesis' request:
replan the held arm around the volume at the stopped arm. `resolve` then changes that
request where the held arm's goal lies inside the volume (the case the planner can only
refuse): `swap` asks for the stopped arm instead, around a volume at the held arm, which
waits meanwhile; `defer` moves the held arm's claim to another object and asks for a path
to that one; `defer_swap` defers where it can and swaps elsewhere. Under "thesis" nothing
of it is traced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..tasks import KIND_TO_OBJECT, PICK_AND_PLACE, leg_bowl_to_object, leg_home_to_object
from .bookkeeping import nearest_object
from .geometry import dist
from .state import other, pick, set_row
from .structure import Structure
from .types import WAIT, SimParams, State, Task


def in_volume(points: jax.Array, center: jax.Array, sp: SimParams) -> jax.Array:
    """Whether each point (..., 3) lies strictly inside the temporary volume centred at
    `center` (3,): the box of half-extent b or the sphere of radius b (`deadlock_shape`),
    the planner's test (`scene.Box.contains`, `scene.Sphere.contains`)."""
    d = points - center
    in_box = jnp.maximum(jnp.maximum(jnp.abs(d[..., 0]), jnp.abs(d[..., 1])), jnp.abs(d[..., 2])) < sp.deadlock_box
    return jnp.where(sp.deadlock_sphere, dist(points, center) < sp.deadlock_box, in_box)


def resolve(structure: Structure, sp: SimParams, task: Task, st_: State, deadlock: jax.Array,
            stopped: jax.Array) -> State:
    """docs/model.md §6.11: the request of a trial that declared a deadlock (`deadlock`) with
    arm `stopped` stopped, where the other (held) arm's goal lies inside the volume at it.

    swap: the stopped arm is replanned, around the volume at the held arm (the request's
    centre is always the other arm's position), and the held arm WAITs: it stands where it
    is until the stopped arm's new leg ends (`bookkeeping` releases it). defer
    (pick-and-place, the held arm on its way to an object): its claim moves to the nearest
    unclaimed object outside the volume, which becomes its goal; the deferred object is
    unclaimed again. defer_swap: defer where it can, swap elsewhere. Elsewhere the request
    stays the thesis' (and the planner refuses a goal inside the volume)."""
    if sp.deadlock_resolution == "thesis":
        return st_
    held = other(stopped)
    center = pick(st_.arm.pos, stopped)
    blocked = deadlock & in_volume(pick(st_.arm.goal, held), center, sp)
    if sp.deadlock_resolution == "swap":
        return _swap(st_, blocked, stopped)
    if structure.mode != PICK_AND_PLACE:  # scripted legs have no other object to go to
        return _swap(st_, blocked, stopped) if sp.deadlock_resolution == "defer_swap" else st_
    arm, n = st_.arm, task.objects.shape[0]
    nxt, have = nearest_object(task, st_, held, structure.model, excluded=in_volume(task.objects, center, sp))
    defer = blocked & (pick(arm.kind, held) == KIND_TO_OBJECT) & have
    old, leg = pick(arm.carrying, held), pick(arm.leg, held)
    objects = jnp.arange(n)
    claimed = st_.trial.claimed
    # the same kind of leg to the new object: from home (legs 0 … 2N-1), or from the bowl
    new_leg = jnp.where(leg < 2 * n, leg_home_to_object(held, nxt, n), leg_bowl_to_object(nxt, n))
    st_ = st_.replace(
        trial=st_.trial.replace(claimed=jnp.where(defer & (objects == old), False,
                                                  jnp.where(defer & (objects == nxt), True, claimed))),
        arm=arm.replace(carrying=set_row(arm.carrying, held, nxt, defer),
                        leg=set_row(arm.leg, held, new_leg, defer),
                        goal=set_row(arm.goal, held, task.objects[nxt], defer)),
    )
    if sp.deadlock_resolution == "defer_swap":  # where nothing was deferred, the arms swap
        st_ = _swap(st_, blocked & ~defer, stopped)
    return st_


def _swap(st_: State, swap: jax.Array, stopped: jax.Array) -> State:
    """Where `swap`: the request replans the stopped arm, and the held arm WAITs where it is
    until the stopped arm's new leg ends (`bookkeeping` releases it)."""
    return st_.replace(request=st_.request.replace(arm=jnp.where(swap, stopped, st_.request.arm)),
                       arm=st_.arm.replace(phase=set_row(st_.arm.phase, other(stopped), WAIT, swap)))
