"""The arm model: what the stages ask of the arms' geometry.

An arm model is data: a pytree passed into the stages as `SimParams.arms` (its arrays
are traced, so an `mjx.Model` fits), seen through one interface:

| member                   | used by                  | returns                                       |
|--------------------------|--------------------------|-----------------------------------------------|
| `separation(pos)`        | e-stop, hold, the search | distance between the arms the rules see, m    |
| `tip_separation(pos)`    | metrics (docs/model.md §8) | distance between the tool tips, m             |
| `env_collision(pos, sp)` | metrics (docs/model.md §6 (6))    | (2,) whether each tool tip is in an obstacle  |
| `env_clearance(pos, sp)` | fast-forwarding          | (2,) lower bound of each arm's clearance, m   |
| `point_tips` (static)    | the search, fast-forwarding | whether the separation is the tool tips' distance |
| `sample_every` (static)  | the stages, the batch loop | ticks between the model's own samples (0: none) |
| `init_samples(dtype)`    | `init_state`             | the model's own metrics (`State.samples`), a dict |
| `next_sample(samples)`   | the stages, the batch loop | the clock of the next sample (due at t ≥ it) |
| `sample(samples, pos, t)`| `core.step`, the batch loop | the samples with the tips at `pos` measured |

Where `point_tips` holds, the stages take the exact shortcuts of point arms: the search
solves a pair of straight segments' stay within δc as a quadratic, fast-forwarding
advances quiet stretches. Quick predictions (`batch.quick`) settle runs from two ticks for
any model, from its separation.

A model's own metrics are a dict in `State.samples`: every key without a leading underscore
becomes a row column (`runner.final_metrics`); `PointArms` has none, so its rows are the point model's.
A model that samples (`sample_every` > 0) is measured at the start of every tick whose
clock has reached `next_sample`, before the tick's bookkeeping (the positions at the end of the
tick before: docs/model.md §6 step (6)); the batch loop does it in slots of its own, and a trial due
for a sample does not move until it is taken, so no row depends on the schedule (docs/model.md §11).

`PointArms` is the point model of docs/model.md; `mjx_arms.MjxArms` is the volumetric one (instrument
shafts through a remote centre of motion, stepped in MuJoCo MJX), with `point_tips = False`
where its prediction sees the shafts (the stages then use only the Lipschitz bounds and
dense ticks).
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

    sample_every: ClassVar[int]

    def separation(self, pos: jax.Array) -> jax.Array:
        """(2, 3) tool tips -> scalar distance between the arms as the rules see it, m."""

    def tip_separation(self, pos: jax.Array) -> jax.Array:
        """(2, 3) tool tips -> scalar distance between the tool tips, m."""

    def env_collision(self, pos: jax.Array, sp) -> jax.Array:
        """(2, 3) tool tips -> (2,) bool: arm touches a static obstacle."""

    def env_clearance(self, pos: jax.Array, sp) -> jax.Array:
        """(2, 3) tool tips -> (2,) lower bound of each arm's distance to the static
        obstacles, m (0 inside one). The fast-forward (`quiet_ticks`) relies on
        `separation` and `env_clearance` changing by at most the tips' travel; a
        model that cannot promise it runs with `SimConfig(max_skip=1)`."""

    def init_samples(self, dtype) -> dict:
        """The model's own metrics at tick 0 (a dict of arrays; `{}`: none)."""

    def next_sample(self, samples: dict) -> jax.Array:
        """The clock of the next sample (int32; only called where `sample_every` > 0): a running
        trial whose clock t has reached it is sampled before it moves. The fast-forward never
        skips it, so a sample is due exactly at t = next_sample."""

    def sample(self, samples: dict, pos: jax.Array, t: jax.Array) -> dict:
        """The samples after measuring the arms with their tips at `pos` (2, 3) at clock t."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=[], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class PointArms:
    """The point arms of docs/model.md: the tool tip is the arm (no arrays)."""

    point_tips: ClassVar[bool] = True
    sample_every: ClassVar[int] = 0

    def separation(self, pos):
        return norm(pos[0] - pos[1])

    def tip_separation(self, pos):
        return norm(pos[0] - pos[1])

    def init_samples(self, dtype):
        return {}

    def next_sample(self, samples):
        return jnp.asarray(jnp.iinfo(jnp.int32).max, jnp.int32)

    def sample(self, samples, pos, t):
        return samples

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
