"""Path geometry of one trial: arc-length lookup on the padded path table (docs/model.md §3).

| function       | what it returns                                                  |
|----------------|------------------------------------------------------------------|
| `point_at`     | the position at arc length s of a padded polyline (eqs. 3.6–3.8) |
| `path_segment` | the segment `point_at` uses at s, and the arc lengths it covers  |
| `on_segment`   | the position at s on such a segment                              |
| `arm_point`    | `point_at` of one row of the task's path table                   |
| `norm`, `dist` | Euclidean norms over a last axis of 3, written out               |
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


# ---- geometry ---------------------------------------------------------------------


def segment_index(cum: jax.Array, n: jax.Array, s: jax.Array) -> jax.Array:
    """Index of the segment used at arc length s of a padded polyline (cum +inf padded, n in use)."""
    return jnp.clip(jnp.sum(cum[1:] <= s), 0, n - 2)


def point_at(pts: jax.Array, cum: jax.Array, n: jax.Array, s: jax.Array) -> jax.Array:
    """Position at arc length s on a padded polyline: pts (W, 3), cum (W,) (+inf padded), n in use."""
    i = segment_index(cum, n, s)
    return on_segment((pts[i], pts[i + 1], cum[i], cum[i + 1]), s)


def path_row(task, row: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(pts, cum, n) of row `row` of the task's paths (a leg, or replan slot row - L)."""
    return task.paths_pts[row], task.paths_cum[row], task.paths_n[row]


def path_segment(task, path: jax.Array, s: jax.Array):
    """The segment of row `path` that `point_at` uses at arc length s: its end points
    a, b, their arc lengths c0, c1, and the range [lo, hi) of arc lengths that
    use this segment too (-inf / +inf at the path's first / last segment).

    Reads only the row's arc lengths and the segment's two points: under vmap a
    whole row of points per trial and arm would be a large gather."""
    cum, n = task.paths_cum[path], task.paths_n[path]
    i = segment_index(cum, n, s)
    c0, c1 = cum[i], cum[i + 1]
    a, b = task.paths_pts[path, i], task.paths_pts[path, i + 1]
    inf = jnp.asarray(jnp.inf, c0.dtype)
    lo = jnp.where(i == 0, -inf, c0)
    hi = jnp.where(i == n - 2, inf, c1)
    return a, b, c0, c1, lo, hi


def on_segment(seg, s: jax.Array) -> jax.Array:
    """Position at arc length s on a `path_segment` (the formula of `point_at`)."""
    a, b, c0, c1 = seg[:4]
    length = c1 - c0
    f = jnp.where(length > 0, (s - c0) / jnp.where(length > 0, length, 1), 0)
    return a + (b - a) * f


def arm_point(task, path: jax.Array, s: jax.Array) -> jax.Array:
    """Position at arc length s along row `path` of the task's paths (= `point_at`
    of `path_row`, without materialising the row)."""
    return on_segment(path_segment(task, path, s), s)


@jax.custom_jvp
def norm(v):
    """Euclidean norm over the last axis of length 3, written out (XLA on the CPU
    reduces a minor axis of 3 far slower than it adds three squares)."""
    return jnp.sqrt(dot3(v, v))


@norm.defjvp
def _norm_jvp(primals, tangents):
    """The norm's derivative v · dv / |v|, 0 at v = 0 (where sqrt's is infinite): a
    gradient-safe norm with the forward computation unchanged."""
    (v,), (dv,) = primals, tangents
    n = norm(v)
    return n, jnp.where(n > 0, dot3(v, dv) / jnp.where(n > 0, n, 1), 0)


def dot3(u, v):
    """Sum of u * v over the last axis of length 3, written out: XLA on the CPU turns the
    reduction into a batched dot product (a library call per block of lanes), far slower
    than three products and two adds."""
    w = u * v
    return w[..., 0] + w[..., 1] + w[..., 2]


def dist(a, b):
    return norm(a - b)
