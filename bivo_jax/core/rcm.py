"""Remote-centre-of-motion geometry of one instrument arm, pure JAX (docs/arms.md).

An arm of `assets/psm_pair.xml` turns its shaft about a fixed point, the port (the RCM):
yaw ψ about the world x axis, then pitch θ about the yawed y axis, then insertion ρ along
the shaft. At zero joints the shaft points straight down, so the tool tip is

    tip = port + ρ u,   u = Rx(ψ) Ry(θ) (0, 0, −1) = (−sin θ, cos θ sin ψ, −cos θ cos ψ).

| function           | what it returns                                                       |
|--------------------|-----------------------------------------------------------------------|
| `rcm_ik`           | (ψ, θ, ρ) that put the tip at a point (closed form, exact)             |
| `rcm_fk`           | the tip of joint values (the formula above; MuJoCo's kinematics agree) |
| `within_ranges`    | whether joint values are inside the joints' ranges (reachable)        |
| `segment_distance` | the distance between two segments (gradient-safe)                     |

The IK is singular only where u is along ±x (θ = ±90°, the shaft horizontal along the yaw
axis), far outside the workspace below the ports; the ranges exclude it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .geometry import dot3, norm


def _safe_atan2(y, x):
    """atan2 with a zero gradient (not NaN) at (0, 0)."""
    zero = (x == 0) & (y == 0)
    return jnp.where(zero, 0.0, jnp.arctan2(y, jnp.where(zero, 1.0, x)))


def rcm_ik(port: jax.Array, tip: jax.Array) -> jax.Array:
    """(3,) joint values (yaw ψ, pitch θ, insertion ρ) of an RCM arm at `port` whose tip is at
    `tip` (both (3,), m). Exact for every tip off the yaw axis' line through the port; whether
    the values are within the joints' ranges is `within_ranges`."""
    d = tip - port
    rho = norm(d)
    yaw = _safe_atan2(d[1], -d[2])
    across = norm(jnp.stack([jnp.zeros_like(d[1]), d[1], d[2]]))  # |(u_y, u_z)| ρ = cos θ ρ
    pitch = _safe_atan2(-d[0], across)
    return jnp.stack([yaw, pitch, rho])


def rcm_fk(port: jax.Array, q: jax.Array) -> jax.Array:
    """(3,) tip of an RCM arm at `port` with joint values q = (ψ, θ, ρ)."""
    yaw, pitch, rho = q[0], q[1], q[2]
    u = jnp.stack([-jnp.sin(pitch), jnp.cos(pitch) * jnp.sin(yaw), -jnp.cos(pitch) * jnp.cos(yaw)])
    return port + rho * u


def within_ranges(q: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Whether joint values q are inside [lo, hi] (each (..., 3)): the tip is reachable."""
    return jnp.all((q >= lo) & (q <= hi), axis=-1)


def segment_distance(p0: jax.Array, p1: jax.Array, q0: jax.Array, q1: jax.Array) -> jax.Array:
    """Distance between segments [p0, p1] and [q0, q1] (each (3,), m), at the same instant.

    The closest points' parameters are solved in closed form and clamped to [0, 1] (each
    parameter re-solved after the other is clamped, so the pair is the true minimiser, also
    for parallel segments); every division is guarded and the final norm is `geometry.norm`,
    whose derivative is 0 where the segments touch, so gradients are finite everywhere."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = dot3(d1, d1), dot3(d2, d2), dot3(d2, r)
    c, b = dot3(d1, r), dot3(d1, d2)
    denom = a * e - b * b
    tiny = 1e-12 * jnp.maximum(a * e, 1e-30)
    safe = lambda x: jnp.where(x > 0, x, 1.0)
    # s on [p0, p1] for the infinite lines (parallel: 0), clamped; then t for that s, clamped
    s = jnp.where(denom > tiny, jnp.clip((b * f - c * e) / safe(denom), 0.0, 1.0), 0.0)
    t = jnp.where(e > 0, (b * s + f) / safe(e), 0.0)
    t_c = jnp.clip(t, 0.0, 1.0)
    # t clamped: s again for that t
    s = jnp.where(t != t_c, jnp.where(a > 0, jnp.clip((b * t_c - c) / safe(a), 0.0, 1.0), 0.0), s)
    return norm(r + s * d1 - t_c * d2)
