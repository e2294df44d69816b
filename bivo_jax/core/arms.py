"""The arm model: what the stages ask of the arms' geometry.

An arm model is data: a pytree passed into the stages as `SimParams.arms` (its arrays
are traced, so an `mjx.Model` fits), seen through one interface:

| member                   | used by                  | returns                                       |
|--------------------------|--------------------------|-----------------------------------------------|
| `separation(pos)`        | every stage, the search  | distance between the arms, m                  |
| `env_collision(pos, sp)` | metrics (docs/model.md §6 (6))    | (2,) whether each arm touches an obstacle     |
| `env_clearance(pos, sp)` | fast-forwarding          | (2,) lower bound of each arm's clearance, m   |
| `point_tips` (static)    | the search, fast-forwarding, quick predictions | whether the separation is the tool tips' distance |

Where `point_tips` holds, the stages take the exact shortcuts of point arms: the search
solves a pair of straight segments' stay within δc as a quadratic, fast-forwarding
advances quiet stretches, quick predictions settle runs from two ticks.

`PointArms` is the point model of docs/model.md; the MJX volumetric model plugs in here, with
`point_tips = False` (the stages then use only the Lipschitz bounds and dense ticks).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, Protocol

import jax
import jax.numpy as jnp

from .geometry import norm


class ArmModel(Protocol):
    """Geometry of the two arms, seen by the simulator through pure functions (a pytree)."""

    point_tips: ClassVar[bool]

    def separation(self, pos: jax.Array) -> jax.Array:
        """(2, 3) tool tips -> scalar distance between the arms, m."""

    def env_collision(self, pos: jax.Array, sp) -> jax.Array:
        """(2, 3) tool tips -> (2,) bool: arm touches a static obstacle."""

    def env_clearance(self, pos: jax.Array, sp) -> jax.Array:
        """(2, 3) tool tips -> (2,) lower bound of each arm's distance to the static
        obstacles, m (0 inside one). The fast-forward (`quiet_ticks`) relies on
        `separation` and `env_clearance` changing by at most the tips' travel; a
        model that cannot promise it runs with `SimConfig(max_skip=1)`."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=[], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class PointArms:
    """The point arms of docs/model.md: the tool tip is the arm (no arrays)."""

    point_tips: ClassVar[bool] = True

    def separation(self, pos):
        return norm(pos[0] - pos[1])

    def env_collision(self, pos, sp):
        inside_box = jnp.all(jnp.abs(pos[:, None, :] - sp.boxes[None, :, 0]) < sp.boxes[None, :, 1], axis=-1)
        inside_sph = norm(pos[:, None, :] - sp.spheres[None, :, :3]) < sp.spheres[None, :, 3]
        return jnp.any(inside_box, axis=1) | jnp.any(inside_sph, axis=1)

    def env_clearance(self, pos, sp):
        excess = jnp.abs(pos[:, None, :] - sp.boxes[None, :, 0]) - sp.boxes[None, :, 1]
        to_box = jnp.maximum(jnp.max(excess, axis=-1), 0)  # the largest axis excess: <= the distance, 0 inside
        to_sph = jnp.maximum(norm(pos[:, None, :] - sp.spheres[None, :, :3]) - sp.spheres[None, :, 3], 0)
        inf = jnp.asarray(jnp.inf, pos.dtype)
        return jnp.minimum(jnp.min(to_box, axis=1, initial=inf), jnp.min(to_sph, axis=1, initial=inf))
