"""The differentiable path: a fixed horizon of `step`s, as `jax.grad` can pass through it.

`rollout(structure, sp, task, state, ticks)` is `ticks` applications of `core.step` to one
trial: a `lax.scan` over chunks of `checkpoint_every` ticks, each chunk a checkpointed
inner scan (`jax.checkpoint`), so reverse mode keeps one state per chunk rather than one
per tick and recomputes a chunk's ticks on the way back. A trial that ends (or suspends
for the host: the rollout serves no replans) earlier stays as it ended.

Gradients are those of the rules as they stand (not relaxed): the discrete decisions
(comparisons, event ticks) are piecewise constant in the parameters, so a gradient sees
how the arms' motion between events depends on them (e.g. the natlog slow-down on `m`
and `k_scale`). The collision-run search is a `lax.while_loop`, which has no reverse
mode; its result is integers, and its inputs' gradients are stopped there
(`predict.collision_run`).
"""

from __future__ import annotations

import jax

from .step import step
from .structure import Structure
from .types import SimParams, State, Task


def rollout(structure: Structure, sp: SimParams, task: Task, state: State, ticks: int,
            checkpoint_every: int = 64) -> State:
    """The state after `ticks` (static) ticks of `step` from `state`."""

    def tick(s, _):
        return step(structure, sp, task, s), None

    @jax.checkpoint
    def chunk(s, _):
        return jax.lax.scan(tick, s, None, length=checkpoint_every)[0], None

    state = jax.lax.scan(chunk, state, None, length=ticks // checkpoint_every)[0]
    return jax.lax.scan(tick, state, None, length=ticks % checkpoint_every)[0]
