"""Velocity functions (docs/model.md §6; thesis eqs. 3.9–3.11, 4.2–4.6): how far a slowed arm
moves x ticks after its anchor, as a registry of entries.

A velocity function is one `VelocityFunction` in `VELOCITY_FUNCTIONS`, keyed by the name
`Params.velocity_function` gives; `register_velocity_function` adds one from anywhere:

| field       | what it is                                                                 |
|-------------|----------------------------------------------------------------------------|
| `distance`  | its law d(x; mu) for mu > S0, traced (the rule for mu <= S0 is shared)     |
| `aux`       | a costly term of mu kept per arm from the anchor on (`State.vf_aux`), or None |
| `max_speed` | d(x + 1) - d(x) <= max_speed · S0: the bound fast-forwarding relies on     |
| `oracle`    | the NumPy oracle's d(x; mu), the same law in float64 Python               |

| entry       | law                                                                        |
|-------------|----------------------------------------------------------------------------|
| `step`      | x · S_step (does not stop by itself)                                       |
| `quadratic` | a x² + b x up to its vertex, then mu                                       |
| `natlog`    | min(mu, K (1 - e^(-x/T))), K = k_scale · mu · (1 + m)                      |

`SimParams` holds the entry's index (traced: changing it does not recompile) and the
registry as it was when it was built (static); the distance is a select over the
entries, resolved at trace time.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from .registry import VELOCITY_FUNCTIONS
from .types import FREE, SimParams, State


@dataclasses.dataclass(frozen=True)
class VelocityFunction:
    """One velocity function (see the module docstring).

    distance(x, mu, aux, sp) -> d: x a float array of ticks, mu > S0 (`safe_mu`), aux the
    entry's `aux(mu, sp)` (None where it has none).
    oracle(x, mu, p) -> float: x an int, mu > S0, p a `Params`.
    """

    name: str
    distance: Callable
    max_speed: float
    oracle: Callable
    aux: Optional[Callable] = None


def register_velocity_function(entry: VelocityFunction) -> VelocityFunction:
    """Add `entry` to `VELOCITY_FUNCTIONS` (a `SimParams` built afterwards can use it)."""
    VELOCITY_FUNCTIONS[entry.name] = entry
    return entry


def safe_mu(mu: jax.Array, sp: SimParams) -> jax.Array:
    """mu where the laws apply (mu > S0), else a stand-in whose result is discarded."""
    return jnp.where(mu > sp.s0, mu, 2 * sp.s0)


# ---- the entries ------------------------------------------------------------------------


def _step(xf, mu, aux, sp):
    return xf * sp.s_step


def _step_oracle(x, mu, p):
    return x * p.step_function_length


def _quadratic(xf, mu, aux, sp):
    """Written in cancellation-free forms so that float32 keeps its digits:
    b = 2 S0 / (1 + r), a = -S0² / (mu (1 + r)²), r = √(1 - S0/mu)."""
    s0 = sp.s0
    r = jnp.sqrt(1 - s0 / mu)
    b = 2 * s0 / (1 + r)
    a = -(s0 * s0) / (mu * (1 + r) ** 2)
    n = -b / (2 * a)
    return jnp.where(xf <= n, a * xf * xf + b * xf, mu)


def _quadratic_oracle(x, mu, p):
    s0 = p.step_length
    b = 2 * mu - math.sqrt(4 * mu * mu - 4 * mu * s0)
    a = s0 - b
    n = -b / (2 * a)
    return a * x * x + b * x if x <= n else mu


def _natlog_k(mu, sp):
    return sp.k_scale * mu * (1 + sp.m)


def _natlog_rate(mu, sp):
    """log1p(-S0/K): the exponent per tick. Kept in the state from the anchor on: log1p is
    the dearest op of a motion tick."""
    return jnp.log1p(-sp.s0 / _natlog_k(mu, sp))


def _natlog(xf, mu, rate, sp):
    """K (1 - e^(-x/T)) = -K expm1(x log1p(-S0/K)), cancellation-free."""
    return jnp.minimum(mu, -_natlog_k(mu, sp) * jnp.expm1(xf * rate))


def _natlog_oracle(x, mu, p):
    # K = k_scale · mu · (1 + m); T carries the minus sign the thesis drops.
    k = p.k_scale * mu * (1 + p.m)
    t = -1.0 / math.log(1 - p.step_length / k)
    return min(mu, k * (1 - math.exp(-x / t)))


# the order is the index `SimParams.velocity_function` holds (the select's order)
register_velocity_function(VelocityFunction("step", _step, max_speed=1.0, oracle=_step_oracle))
# a quadratic step reaches up to 2 S0 (b < 2 S0)
register_velocity_function(VelocityFunction("quadratic", _quadratic, max_speed=2.0, oracle=_quadratic_oracle))
register_velocity_function(VelocityFunction("natlog", _natlog, max_speed=1.0, oracle=_natlog_oracle,
                                            aux=_natlog_rate))


# ---- what the stages use ----------------------------------------------------------------


def velocity_aux(mu: jax.Array, sp: SimParams) -> jax.Array:
    """The value `State.vf_aux` keeps for a slowed arm's mu: its velocity function's `aux`
    (0 for one without)."""
    cases = [(i, e.aux) for i, e in enumerate(sp.velocity_functions) if e.aux is not None]
    if not cases:
        return jnp.zeros_like(mu)
    m = safe_mu(mu, sp)
    return jnp.select([sp.velocity_function == i for i, _ in cases], [f(m, sp) for _, f in cases], jnp.zeros_like(mu))


def adjusted_distance(x: jax.Array, mu: jax.Array, aux: jax.Array, sp: SimParams) -> jax.Array:
    """d(x) of `sp`'s velocity function for a slowed arm with collision distance mu (aux: its
    `velocity_aux(mu, sp)`): the entry's law, or for mu <= S0 one step straight to the
    collision point, and 0 for mu <= 0 (a run starting now: hold)."""
    xf = x.astype(mu.dtype)
    m = safe_mu(mu, sp)
    ds = [e.distance(xf, m, aux if e.aux is not None else None, sp) for e in sp.velocity_functions]
    d = ds[0] if len(ds) == 1 else jnp.select([sp.velocity_function == i for i in range(len(ds) - 1)], ds[:-1], ds[-1])
    d = jnp.where(mu <= sp.s0, jnp.where(x >= 1, mu, 0), d)
    return jnp.where(mu <= 0, 0, d)


def max_speed(sp: SimParams) -> float:
    """The largest step any of `sp`'s velocity functions takes, in S0 (static)."""
    return max(e.max_speed for e in sp.velocity_functions)


def arm_distance(st_: State, x: jax.Array, sp: SimParams) -> jax.Array:
    """Each arm's distance d(x) from its anchor at ticks x (one per arm)."""
    free = x.astype(st_.arm.s.dtype) * sp.s0
    adj = adjusted_distance(x, st_.arm.mu, st_.arm.vf_aux, sp)
    return jnp.where(st_.arm.mode == FREE, free, adj)


def arc_after(st_: State, x: jax.Array, sp: SimParams, coordinate: bool) -> jax.Array:
    """Each arm's arc length once its velocity function has reached ticks x (one per arm)
    (not clipped by e-stops: the caller knows which arms move).

    All arms at once are one elementwise computation; a stack of per-arm calls
    (`jnp.stack([... for a in arms])`) is a concatenation, which XLA's CPU
    backend vectorises less well."""
    if coordinate:
        d = arm_distance(st_, x, sp)
    else:  # the baselines always move at S0
        d = x.astype(st_.arm.s.dtype) * sp.s0
    return jnp.minimum(st_.arm.anchor_s + d, st_.arm.path_len)
