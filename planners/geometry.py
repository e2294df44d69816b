"""Exact point, segment and ray tests against the scene's obstacles (no OMPL).

Semantics follow `bivo_jax.scene`: a point is *inside* an obstacle when it is
strictly inside it (`Box.contains`, `Sphere.contains`), so touching a face or
grazing a sphere is free. A planning volume (`bounds_low`, `bounds_high`) is
the other way round: a point is in free space only when it is strictly inside
the bounds.

These tests are exact (slab method for boxes, closest point for spheres), not
sampled, so a path that OMPL accepted is also accepted by `segment_free`: the
OMPL backend uses the very same functions as its state validity checker and
motion validator.

Obstacles are packed once into plain float tuples (`PackedObstacles`),
because the OMPL callbacks call these tests tens of thousands of times per plan
and, for the handful of obstacles in a scene, scalar Python beats NumPy's
per-call overhead.
"""

from __future__ import annotations

import math
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from bivo_jax.scene import Box, Sphere

# The retreat margin of docs/model.md §6: the retreat point lies this far beyond the exit.
RETREAT_MARGIN = 0.005


class PackedObstacles(NamedTuple):
    """Obstacles as float tuples, optionally inflated by a clearance.

    boxes: ((lo_x, lo_y, lo_z, hi_x, hi_y, hi_z), ...) open boxes.
    spheres: ((c_x, c_y, c_z, r), ...) open balls.
    """

    boxes: tuple[tuple[float, float, float, float, float, float], ...]
    spheres: tuple[tuple[float, float, float, float], ...]


def as_point(name: str, value) -> np.ndarray:
    """`value` as a (3,) float64 array; ValueError naming `name` unless it is three finite numbers."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} = {value!r}: must be three finite numbers (x, y, z) in metres")
    return arr


def as_bounds(bounds_low, bounds_high) -> tuple[np.ndarray, np.ndarray]:
    """A planning volume as two (3,) arrays; ValueError unless low < high on every axis."""
    lo, hi = as_point("bounds_low", bounds_low), as_point("bounds_high", bounds_high)
    if np.any(lo >= hi):
        raise ValueError(f"bounds_low = {bounds_low!r}: must be below bounds_high = {bounds_high!r} on every axis")
    return lo, hi


def pack_obstacles(obstacles: Iterable[Box | Sphere], clearance: float = 0.0) -> PackedObstacles:
    """Pack obstacles, growing each by `clearance` (box half extents, sphere radius).

    Growing a box's half extents is a slightly conservative stand-in for the
    exact Minkowski sum (which has rounded edges); it keeps the test exact and
    cheap.
    """
    if isinstance(obstacles, PackedObstacles):
        if clearance:
            raise ValueError("clearance can only be applied when packing Box/Sphere obstacles")
        return obstacles
    boxes, spheres = [], []
    for ob in obstacles:
        if isinstance(ob, Box):
            c = [float(v) for v in ob.center]
            h = [float(v) + clearance for v in ob.half_extents]
            boxes.append((c[0] - h[0], c[1] - h[1], c[2] - h[2], c[0] + h[0], c[1] + h[1], c[2] + h[2]))
        elif isinstance(ob, Sphere):
            c = [float(v) for v in ob.center]
            spheres.append((c[0], c[1], c[2], float(ob.radius) + clearance))
        else:
            raise TypeError(f"obstacle {ob!r}: must be a bivo_jax.scene.Box or Sphere")
    return PackedObstacles(tuple(boxes), tuple(spheres))


def _xyz(p) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


# ---- points -------------------------------------------------------------------


def point_in_obstacles(x: float, y: float, z: float, packed: PackedObstacles) -> bool:
    """True when (x, y, z) is strictly inside any packed obstacle."""
    for lx, ly, lz, hx, hy, hz in packed.boxes:
        if lx < x < hx and ly < y < hy and lz < z < hz:
            return True
    for cx, cy, cz, r in packed.spheres:
        dx, dy, dz = x - cx, y - cy, z - cz
        if dx * dx + dy * dy + dz * dz < r * r:
            return True
    return False


def point_in_bounds(x: float, y: float, z: float, low, high) -> bool:
    """True when (x, y, z) is strictly inside the planning volume."""
    return low[0] < x < high[0] and low[1] < y < high[1] and low[2] < z < high[2]


# ---- segments -----------------------------------------------------------------


def _segment_hits_box(a, d, box) -> bool:
    """Does a + t d, t in [0, 1], enter the open box? (slab method)

    Each axis gives an open parameter interval in which the segment is strictly
    between the two faces; the segment enters the box iff the intersection
    (L, U) of these intervals meets [0, 1], i.e. L < U, L < 1 and U > 0.
    """
    lo_t, hi_t = -math.inf, math.inf
    for i in range(3):
        lo, hi = box[i], box[i + 3]
        if d[i] == 0.0:
            if not lo < a[i] < hi:
                return False
            continue
        t0 = (lo - a[i]) / d[i]
        t1 = (hi - a[i]) / d[i]
        if t0 > t1:
            t0, t1 = t1, t0
        if t0 > lo_t:
            lo_t = t0
        if t1 < hi_t:
            hi_t = t1
        if lo_t >= hi_t:
            return False
    return lo_t < 1.0 and hi_t > 0.0


def _segment_hits_sphere(a, d, sphere) -> bool:
    """Does the segment come strictly closer to the centre than the radius?"""
    cx, cy, cz, r = sphere
    wx, wy, wz = cx - a[0], cy - a[1], cz - a[2]
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    t = 0.0 if dd == 0.0 else min(1.0, max(0.0, (wx * d[0] + wy * d[1] + wz * d[2]) / dd))
    ex, ey, ez = wx - t * d[0], wy - t * d[1], wz - t * d[2]
    return ex * ex + ey * ey + ez * ez < r * r


def segment_free_packed(a: tuple[float, float, float], b: tuple[float, float, float], packed: PackedObstacles) -> bool:
    """`segment_free` on already packed obstacles and float tuples (the hot path).

    A box is skipped when the segment's bounding box misses it (an upper bound on
    one axis at or below the box's low face, or a lower bound at or above its high
    face): then no point of the segment is strictly inside, and the slab test,
    whose rounding is monotone in the end points, would say so too, so the answer
    is the slab test's in every case (tested on face-snapped segments).
    """
    ax, ay, az = a
    bx, by, bz = b
    d = (bx - ax, by - ay, bz - az)
    x0, x1 = (ax, bx) if ax <= bx else (bx, ax)
    y0, y1 = (ay, by) if ay <= by else (by, ay)
    z0, z1 = (az, bz) if az <= bz else (bz, az)
    for box in packed.boxes:
        if x1 <= box[0] or x0 >= box[3] or y1 <= box[1] or y0 >= box[4] or z1 <= box[2] or z0 >= box[5]:
            continue
        if _segment_hits_box(a, d, box):
            return False
    for sphere in packed.spheres:
        if _segment_hits_sphere(a, d, sphere):
            return False
    return True


def segment_free(a, b, obstacles: Sequence[Box | Sphere] | PackedObstacles) -> bool:
    """True when the closed segment [a, b] stays out of every obstacle's interior.

    Exact: segment-box by the slab method, segment-sphere by the closest point.
    A segment that only touches a face, an edge or a sphere's surface is free.
    Bounds are not checked here (a segment between two points inside the
    convex bounds box is inside it).
    """
    return segment_free_packed(_xyz(a), _xyz(b), pack_obstacles(obstacles))


def path_free(path, obstacles, bounds_low=None, bounds_high=None) -> bool:
    """Every vertex free (and inside the bounds, if given) and every segment free."""
    packed = pack_obstacles(obstacles)
    pts = [_xyz(p) for p in np.asarray(path, dtype=float)]
    for p in pts:
        if bounds_low is not None and not point_in_bounds(*p, _xyz(bounds_low), _xyz(bounds_high)):
            return False
    return all(segment_free_packed(p, q, packed) for p, q in zip(pts[:-1], pts[1:]))


# ---- many points and segments at once ------------------------------------------
#
# The same tests as above, vectorised over n points or segments (NumPy, one pass per
# obstacle): `planners.legs.quick_codes` decides the straight shortcut of a whole
# batch of legs with them. Each is written with the scalar test's float operations
# in the scalar test's order, so the two agree bit for bit (tests/test_planners.py
# compares them on random and face-snapped inputs). The scalar tests stay the OMPL
# callbacks' hot path, where one call of NumPy costs more than the whole test.


def as_points(name: str, value) -> np.ndarray:
    """`value` as an (n, 3) float64 array; ValueError naming `name` unless every row is three finite numbers."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: shape {arr.shape}, must be (n, 3) points (x, y, z) in metres")
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if len(bad):
        raise ValueError(f"{name}[{bad[0]}] = {arr[bad[0]].tolist()!r}: must be three finite numbers (x, y, z) in metres")
    return arr


def points_in_bounds_many(p: np.ndarray, low, high) -> np.ndarray:
    """`point_in_bounds` of each row of the (n, 3) array `p`: (n,) bools."""
    inside = np.ones(len(p), dtype=bool)
    for i in range(3):
        inside &= (low[i] < p[:, i]) & (p[:, i] < high[i])
    return inside


def points_in_obstacles_many(p: np.ndarray, packed: PackedObstacles) -> np.ndarray:
    """`point_in_obstacles` of each row of the (n, 3) array `p`: (n,) bools."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    inside = np.zeros(len(p), dtype=bool)
    for lx, ly, lz, hx, hy, hz in packed.boxes:
        inside |= (lx < x) & (x < hx) & (ly < y) & (y < hy) & (lz < z) & (z < hz)
    for cx, cy, cz, r in packed.spheres:
        dx, dy, dz = x - cx, y - cy, z - cz
        inside |= dx * dx + dy * dy + dz * dz < r * r
    return inside


def segments_free_many(a: np.ndarray, b: np.ndarray, packed: PackedObstacles) -> np.ndarray:
    """`segment_free_packed` of each segment a[k] -> b[k] ((n, 3) arrays): (n,) bools.

    The slab test's early exits all answer "misses", and its entry and exit
    parameters only grow and shrink, so the segment enters the box iff no
    axis with d_i = 0 lies outside the slab and, after the three axes, L < U,
    L < 1 and U > 0 (the scalar test's final answer).
    """
    d = b - a
    lo_xyz, hi_xyz = np.minimum(a, b), np.maximum(a, b)
    free = np.ones(len(a), dtype=bool)
    for box in packed.boxes:
        near = np.ones(len(a), dtype=bool)
        for i in range(3):
            near &= (hi_xyz[:, i] > box[i]) & (lo_xyz[:, i] < box[i + 3])
        k = np.flatnonzero(near & free)
        if len(k) == 0:
            continue
        ak, dk = a[k], d[k]
        lo_t = np.full(len(k), -np.inf)
        hi_t = np.full(len(k), np.inf)
        miss = np.zeros(len(k), dtype=bool)
        for i in range(3):
            lo, hi = box[i], box[i + 3]
            ai, di = ak[:, i], dk[:, i]
            flat = di == 0.0
            miss |= flat & ~((lo < ai) & (ai < hi))
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                t0, t1 = (lo - ai) / di, (hi - ai) / di
            lo_t = np.where(flat, lo_t, np.maximum(lo_t, np.minimum(t0, t1)))
            hi_t = np.where(flat, hi_t, np.minimum(hi_t, np.maximum(t0, t1)))
        free[k] = miss | ~((lo_t < hi_t) & (lo_t < 1.0) & (hi_t > 0.0))
    for cx, cy, cz, r in packed.spheres:
        k = np.flatnonzero(free)
        if len(k) == 0:
            break
        ak, dk = a[k], d[k]
        d0, d1, d2 = dk[:, 0], dk[:, 1], dk[:, 2]
        wx, wy, wz = cx - ak[:, 0], cy - ak[:, 1], cz - ak[:, 2]
        dd = d0 * d0 + d1 * d1 + d2 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dd == 0.0, 0.0, np.minimum(1.0, np.maximum(0.0, (wx * d0 + wy * d1 + wz * d2) / dd)))
        ex, ey, ez = wx - t * d0, wy - t * d1, wz - t * d2
        free[k] = ~(ex * ex + ey * ey + ez * ez < r * r)
    return free


# ---- rays -----------------------------------------------------------------------


def ray_exit_box(origin, direction, center, half_extent) -> float:
    """Distance along the unit `direction` from `origin` (inside the box) to its surface.

    The box is axis-aligned with the same half extent on all three axes (the
    the deadlock box of docs/model.md). For an origin inside the box the exit is the nearest
    face crossed: min over axes with d_i != 0 of (c_i + sign(d_i) b - o_i) / d_i.
    """
    o, d, c = _xyz(origin), _xyz(direction), _xyz(center)
    h = float(half_extent)
    best = math.inf
    for i in range(3):
        if d[i] > 0.0:
            best = min(best, (c[i] + h - o[i]) / d[i])
        elif d[i] < 0.0:
            best = min(best, (c[i] - h - o[i]) / d[i])
    return max(best, 0.0)


def ray_exit_sphere(origin, direction, center, radius) -> float:
    """Distance along the unit `direction` from `origin` (inside the ball) to its surface.

    Solves |o + t d - c| = r for the positive root: t = -q + sqrt(q^2 - (|o-c|^2 - r^2)),
    q = d . (o - c).
    """
    o, d, c = _xyz(origin), _xyz(direction), _xyz(center)
    w = (o[0] - c[0], o[1] - c[1], o[2] - c[2])
    q = d[0] * w[0] + d[1] * w[1] + d[2] * w[2]
    k = w[0] * w[0] + w[1] * w[1] + w[2] * w[2] - float(radius) ** 2
    return max(-q + math.sqrt(max(q * q - k, 0.0)), 0.0)


def retreat_point(start, avoid_point, shape: str, half_extent: float, margin: float = RETREAT_MARGIN,
                  upward: bool = False) -> np.ndarray:
    """The docs/model.md §6.11 retreat target: straight away from `avoid_point`, `margin` beyond the exit.

    The direction is start - avoid_point; when the two coincide there is no
    "away", so +z is used (fixed and deterministic; up is also away from the
    table). `upward` (the `retreat_up` escape): the direction's downward (-z)
    component is dropped first, so the retreat never heads for the table; +z
    where nothing remains.
    """
    s = np.asarray(start, dtype=float)
    v = s - np.asarray(avoid_point, dtype=float)
    if upward:
        v[2] = max(v[2], 0.0)
    n = float(np.linalg.norm(v))
    d = v / n if n > 0.0 else np.array([0.0, 0.0, 1.0])
    if shape == "box":
        t = ray_exit_box(s, d, avoid_point, half_extent)
    elif shape == "sphere":
        t = ray_exit_sphere(s, d, avoid_point, half_extent)
    else:
        raise ValueError(f"temp_shape = {shape!r}: must be 'box' or 'sphere'")
    return s + (t + margin) * d


def temporary_obstacle(shape: str, center, half_extent: float) -> Box | Sphere:
    """The deadlock volume: a box of half-extent b or a sphere of radius b."""
    c = _xyz(center)
    b = float(half_extent)
    if not (math.isfinite(b) and b > 0.0):
        raise ValueError(f"half_extent = {half_extent!r}: must be a finite number > 0 (m)")
    if shape == "box":
        return Box(center=c, half_extents=(b, b, b))
    if shape == "sphere":
        return Sphere(center=c, radius=b)
    raise ValueError(f"temp_shape = {shape!r}: must be 'box' or 'sphere'")
