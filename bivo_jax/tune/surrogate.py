"""A differentiable surrogate of one trial: `core.step` over a fixed horizon, with the
events the tuning objective counts relaxed by an explicit temperature (docs/tune.md).

The arms move exactly as in the simulator (every decision of docs/model.md §5–§6 is the
rule's own: the same `core.step`, unchanged); beside the state, a `Tally` accumulates
the objective's terms tick by tick, each in an exact form and a relaxed form:

| term              | exact (per trial)                          | relaxed (temperature T, metres)              |
|-------------------|--------------------------------------------|----------------------------------------------|
| completion time   | end tick · τ                               | + each leg's continuous arrival: the last partial step's fraction (L − s) / S0 |
| e-stops           | `emergency_stops` (episodes)               | + near misses: Σ max(0, σ_t − σ_{t−1}) over ticks that end with no arm stopped, σ_t = σ((r_s − d_t) / T) |
| separation short  | max(0, r_s − min d) / r_s                  | T-softplus(r_s − min d) / r_s                 |
| deadlock          | the trial stopped at a deadlock (0/1)       | as exact (no gradient)                        |

d is the arms' separation at the start of a tick (where the e-stop rule reads it); min d
is the simulator's `min_separation`. As T → 0 the relaxed terms tend to the exact ones
(`tests/test_tune.py`; the measured curve in docs/tune.md).

min d is already continuous in the parameters (the arms' positions at its tick), so only
its hinge is smoothed: a T-softmin over the ticks would be biased by T log n, n the ticks
near the minimum (thousands while arms wait stopped: 3 cm at T = 3 mm, measured).

The e-stops' relaxation counts near misses only: an e-stop leaves the arms just inside r_s
whatever the gain, so a sigmoid of the stopped separation would weigh how deep inside r_s
an arm stops, not whether it stops; a near miss (the arms coming within a few T of r_s
with no arm stopped) is how a larger gain makes a new e-stop (docs/tune.md measures both).

Two estimators read the tally (`ESTIMATORS`):

* `relaxed`: the relaxed terms' values and gradients;
* `straight_through` (the default): the exact values, the relaxed terms' gradients
  (stop_gradient(v − r) + r), so the loss an optimiser reports is the simulator's.

`bivo tune` itself defaults to a third, `tuner.Smoothing` (Gaussian smoothing of the exact
values), which docs/tune.md measured to point the right way where this gradient does not.

The gradient passes through the arms' arc lengths, which the velocity function sets
(natlog: K = k_scale · μ · (1 + m), docs/model.md §6); the collision-run search and the
other discrete decisions are piecewise constant in the parameters and contribute none.
Memory is one state and tally per `checkpoint_every` ticks (`jax.checkpoint`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .. import status as st
from ..core.step import step
from ..core.structure import Structure
from ..core.types import DONE, MOVE, REQ_DEADLOCK, SimParams, State, Task

ESTIMATORS = ("straight_through", "relaxed")
TERMS = ("time_s", "emergency_stops", "deadlock", "separation_short")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tally:
    """The objective's running terms for one trial.

    s_prev (2,): each arm's arc length at the start of the previous tick (its last step's base).
    arrival (2,): Σ over each arm's arrivals of the continuous correction (L − s_prev) / S0 − 1, ticks.
    done_tick (2,): the tick each arm became DONE (-1: not yet).
    soft_prev: σ((r_s − d) / T) of the previous tick; near_misses: Σ of its rises on ticks
    that end with no arm stopped.
    """

    s_prev: jax.Array
    arrival: jax.Array
    done_tick: jax.Array
    soft_prev: jax.Array
    near_misses: jax.Array


def _sigma(sep, sp: SimParams, temperature):
    return jax.nn.sigmoid((sp.safety_radius - sep) / temperature)


def init_tally(sp: SimParams, state: State, temperature) -> Tally:
    return Tally(
        s_prev=state.arm.s,
        arrival=jnp.zeros(2, state.arm.s.dtype),
        done_tick=jnp.full(2, -1, jnp.int32),
        # arms that start within r_s have not come within it
        soft_prev=_sigma(sp.arms.separation(state.arm.pos), sp, temperature),
        near_misses=jnp.zeros((), state.arm.s.dtype),
    )


def tally_tick(sp: SimParams, before: State, after: State, tally: Tally, temperature) -> Tally:
    """The tally after one tick from `before` to `after` (both states of one trial)."""
    running = before.trial.status == st.RUNNING
    # an arrival: the arm was moving and this tick's bookkeeping ended its leg
    arrived = running & (before.arm.phase == MOVE) & ((after.arm.phase != MOVE) | (after.arm.path != before.arm.path))
    # continuous arrival time: the last step covered (L − s_prev) of S0 (docs/tune.md)
    frac = (before.arm.path_len - tally.s_prev) / sp.s0 - 1
    arrival = tally.arrival + jnp.where(arrived, frac, 0)
    done_tick = jnp.where(arrived & (after.arm.phase == DONE) & (tally.done_tick < 0),
                          before.trial.t, tally.done_tick)
    # the base of this tick's step, for the next tick's arrival
    s_prev = jnp.where(after.arm.path == before.arm.path, before.arm.s, 0)
    # the e-stop rule reads the positions at the start of the tick (docs/model.md §6): so does
    # its near miss, so that a tick whose start is within r_s, and stops an arm, is no miss
    soft = _sigma(sp.arms.separation(before.arm.pos), sp, temperature)
    live = running & (after.trial.t > before.trial.t)
    near = live & ~jnp.any(after.arm.estop)
    near_misses = tally.near_misses + jnp.where(near, jnp.maximum(soft - tally.soft_prev, 0), 0)
    soft_prev = jnp.where(live, soft, tally.soft_prev)
    return Tally(s_prev=s_prev, arrival=arrival, done_tick=done_tick, soft_prev=soft_prev, near_misses=near_misses)


def surrogate_rollout(structure: Structure, sp: SimParams, task: Task, state: State, ticks: int,
                      temperature, checkpoint_every: int = 256) -> tuple[State, Tally]:
    """`ticks` (static) ticks of `core.step` from `state`, and the tally beside them.

    The states are exactly `core.rollout`'s; memory is bounded by checkpointing
    each chunk of `checkpoint_every` ticks."""

    def tick(carry, _):
        s, t = carry
        new = step(structure, sp, task, s)
        return (new, tally_tick(sp, s, new, t, temperature)), None

    @jax.checkpoint
    def chunk(carry, _):
        return jax.lax.scan(tick, carry, None, length=checkpoint_every)[0], None

    carry = (state, init_tally(sp, state, temperature))
    carry = jax.lax.scan(chunk, carry, None, length=ticks // checkpoint_every)[0]
    return jax.lax.scan(tick, carry, None, length=ticks % checkpoint_every)[0]


def _soft_shortfall(sp: SimParams, state: State, temperature):
    """T-softplus(r_s − min d) / r_s: within T log 2 / r_s of max(0, r_s − min d) / r_s."""
    shortfall = sp.safety_radius - state.pair.min_separation
    return temperature * jax.nn.softplus(shortfall / temperature) / sp.safety_radius


def trial_terms(sp: SimParams, state: State, tally: Tally, tau: float, temperature,
                estimator: str = "straight_through") -> dict[str, jax.Array]:
    """One trial's objective terms (`TERMS`) from its final state and tally.

    time_s: the end tick · τ of a finished trial, else the tick it stopped at (a deadlock)
    or reached (the horizon); its gradient is that of the last arm's continuous arrivals.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator = {estimator!r}: must be one of {', '.join(ESTIMATORS)}")
    exact = exact_terms(sp, state, tau)
    last = jnp.argmax(tally.done_tick + tally.arrival)  # the arm that arrived last
    shift = jnp.where(state.trial.status == st.OK, tally.arrival[last], 0)
    relaxed = dict(
        time_s=exact["time_s"] + shift * tau,
        emergency_stops=exact["emergency_stops"] + tally.near_misses,
        deadlock=exact["deadlock"],
        separation_short=_soft_shortfall(sp, state, temperature),
    )
    if estimator == "relaxed":
        return relaxed
    # the exact values carry no gradient of their own (min_separation would: it is a position;
    # its gradient is the relaxed hinge's)
    return {k: jax.lax.stop_gradient(exact[k] - relaxed[k]) + relaxed[k] for k in TERMS}


def exact_terms(sp: SimParams, state: State, tau: float) -> dict[str, jax.Array]:
    """The exact terms of a final state alone: the simulator's row, read as the objective
    reads it (`tuner.terms_of_rows`), where the rollout served no replan (a deadlock stops
    the trial: `deadlock` is 1)."""
    dtype = state.arm.s.dtype
    finished = state.trial.status != st.RUNNING
    tick = jnp.where(finished & (state.trial.status != st.SUSPENDED), state.trial.end_tick, state.trial.t)
    return dict(
        time_s=tick.astype(dtype) * tau,
        emergency_stops=state.counters.emergency_stops.astype(dtype),
        deadlock=((state.trial.status == st.SUSPENDED) & (state.request.kind == REQ_DEADLOCK)).astype(dtype),
        separation_short=jnp.maximum(sp.safety_radius - state.pair.min_separation, 0) / sp.safety_radius,
    )


def penalty(terms: dict[str, jax.Array]) -> jax.Array:
    """The safety penalty of one trial: e-stops + deadlock + separation shortfall (docs/tune.md)."""
    return terms["emergency_stops"] + terms["deadlock"] + terms["separation_short"]


def objective(terms: dict[str, jax.Array], lam) -> jax.Array:
    """Completion time + λ × safety penalty (per trial; the tuner averages over trials)."""
    return terms["time_s"] + lam * penalty(terms)
