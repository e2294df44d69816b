"""Legs, deadlock escapes and DONE-arm replans (docs/model.md §4 and §6).

* `plan_leg`: the straight segment when it is collision-free (the optimum
  RRT* converges to) unless `force_planner`; otherwise one OMPL plan.
* `plan_escape`: the deadlock resolution. A temporary obstacle (a box of
  half-extent b or a sphere of radius b) is centred on the stopped arm. With
  `escape="retreat"` the fast arm, which is normally inside that volume,
  first retreats straight away from the stopped arm to 5 mm beyond the
  volume's surface, then follows a plan from there to its goal around the
  static obstacles and the volume; `escape="retreat_up"` likewise, the retreat's
  downward component dropped (it never heads for the table). With `escape="none"` (thesis-literal) the
  plan starts at the current position, so a start inside the volume fails.
* `plan_around_sphere`: the replan around a DONE arm, the same procedure with
  a sphere whose radius the caller chooses.

Failures are statuses (`PlanResult.status`), never exceptions; only malformed
arguments raise `ValueError`.
"""

from __future__ import annotations

import numpy as np

from planners.cache import PlanCache
from planners.geometry import (
    as_bounds,
    as_point,
    as_points,
    pack_obstacles,
    point_in_bounds,
    points_in_bounds_many,
    points_in_obstacles_many,
    retreat_point,
    segment_free_packed,
    segments_free_many,
    temporary_obstacle,
)
from planners.settings import PlannerSettings, PlanResult, failure

ESCAPES = ("retreat", "retreat_up", "none")
TEMP_SHAPES = ("box", "sphere")

# Failures that another seed can change; every other failure is a property of
# the geometry, so escape replans stop retrying on it.
SEED_DEPENDENT = ("no_path", "timeout", "too_many_waypoints")


# `quick_codes`' answers, one per leg.
NEEDS_OMPL, STRAIGHT, INVALID_START, INVALID_GOAL = 0, 1, 2, 3


def quick_codes(starts, goals, obstacles, bounds_low, bounds_high, settings: PlannerSettings) -> np.ndarray:
    """What n legs need, decided for all of them at once: (n,) int8 codes.

    `INVALID_START` (the start outside the bounds or inside an obstacle grown by
    the clearance), else `INVALID_GOAL`, else `STRAIGHT` (the straight segment is
    free, and either the planner is not forced or start == goal), else `NEEDS_OMPL`.

    Args:
      starts, goals: (n, 3) points, m.
      obstacles, bounds_low, bounds_high, settings: as for `plan_leg`, shared by all legs.
    """
    s, g = as_points("starts", starts), as_points("goals", goals)
    if s.shape != g.shape:
        raise ValueError(f"starts {s.shape} and goals {g.shape}: must have the same shape")
    lo, hi = as_bounds(bounds_low, bounds_high)
    low, high = tuple(lo.tolist()), tuple(hi.tolist())
    packed = pack_obstacles(obstacles, settings.clearance)
    bad_start = ~points_in_bounds_many(s, low, high) | points_in_obstacles_many(s, packed)
    bad_goal = ~points_in_bounds_many(g, low, high) | points_in_obstacles_many(g, packed)
    tried = ~bad_start & ~bad_goal
    if settings.force_planner:
        tried &= np.all(s == g, axis=1)
    k = np.flatnonzero(tried)
    codes = np.full(len(s), NEEDS_OMPL, dtype=np.int8)
    codes[k[segments_free_many(s[k], g[k], packed)]] = STRAIGHT
    codes[bad_goal] = INVALID_GOAL
    codes[bad_start] = INVALID_START
    return codes


def quick_result(code: int, start, goal) -> PlanResult | None:
    """The `PlanResult` of a `quick_codes` answer for the leg start -> goal; None for `NEEDS_OMPL`."""
    if code == NEEDS_OMPL:
        return None
    s, g = np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    if code == STRAIGHT:
        return PlanResult(path=np.stack([s, g]), status="ok", planner="straight")
    if code == INVALID_START:
        return failure("invalid_start", f"start {s.tolist()} is outside the bounds or inside an obstacle")
    return failure("invalid_goal", f"goal {g.tolist()} is outside the bounds or inside an obstacle")


def quick_answer(start, goal, obstacles, bounds_low, bounds_high, settings: PlannerSettings) -> PlanResult | None:
    """The answer when OMPL is not needed: an invalid endpoint or a free straight segment.

    Returns None when the leg needs OMPL. One leg of `quick_codes`.
    """
    s, g = as_point("start", start), as_point("goal", goal)
    code = quick_codes(s[None], g[None], obstacles, bounds_low, bounds_high, settings)[0]
    return quick_result(code, s, g)


def plan_leg(
    start,
    goal,
    obstacles,
    bounds_low,
    bounds_high,
    settings: PlannerSettings | None = None,
    seed: int = 0,
    cache: PlanCache | None = None,
) -> PlanResult:
    """One leg: the straight segment if it is free (and not forced), else OMPL.

    Args:
      start, goal: (3,) points, m.
      obstacles: sequence of `Box` / `Sphere`.
      bounds_low, bounds_high: (3,) planning volume, m.
      settings: `PlannerSettings` (defaults if None).
      seed: integer >= 0 for OMPL.
      cache: optional `PlanCache` for OMPL answers (shortcuts are not cached:
        they cost less than a cache lookup).
    """
    from planners.ompl_backend import plan_path  # host-only OMPL import, deferred

    settings = settings if settings is not None else PlannerSettings()
    quick = quick_answer(start, goal, obstacles, bounds_low, bounds_high, settings)
    if quick is not None:
        return quick
    key = None
    if cache is not None:
        key = cache.key(start, goal, obstacles, bounds_low, bounds_high, settings, seed)
        hit = cache.get(key)
        if hit is not None:
            return hit
    result = plan_path(start, goal, obstacles, bounds_low, bounds_high, settings, seed)
    if cache is not None:
        cache.put(key, result)
    return result


def try_seed(seed: int, try_index: int) -> int:
    """The seed of escape try `try_index`: a function of (seed, try index) only."""
    from planners.ompl_backend import ompl_seed

    return ompl_seed(seed, try_index)


def plan_escape(
    start,
    goal,
    avoid_point,
    temp_shape: str,
    half_extent: float,
    escape: str,
    obstacles,
    bounds_low,
    bounds_high,
    settings: PlannerSettings | None = None,
    seed: int = 0,
    max_replans: int = 3,
    cache: PlanCache | None = None,
) -> PlanResult:
    """Deadlock resolution (docs/model.md §6): replan around a temporary volume at `avoid_point`.

    Args:
      start: (3,) current position of the arm to replan (the fast arm), m.
      goal: (3,) its leg goal, m.
      avoid_point: (3,) centre of the temporary volume (the stopped arm), m.
      temp_shape: "box" (half-extent b on every axis) or "sphere" (radius b).
      half_extent: b, m.
      escape: "retreat", "retreat_up" or "none" (see the module docstring). The
        retreat is made only when the start is inside the volume.
      obstacles: the static obstacles (earlier temporary volumes are not
        obstacles).
      bounds_low, bounds_high: (3,) planning volume, m.
      settings, seed: as for `plan_leg`; try k plans with `try_seed(seed, k)`.
      max_replans: OMPL tries, each with its own seed, before giving up.
      cache: optional `PlanCache` for the OMPL part.

    Returns:
      `PlanResult` whose path starts at `start` (then the retreat point, when
      retreating) and ends at `goal`; `tries` is the number of plans made.
      Status `goal_in_volume` when the goal is inside the volume,
      `retreat_blocked` when the retreat segment hits a static obstacle or
      leaves the bounds.
    """
    settings = settings if settings is not None else PlannerSettings()
    if escape not in ESCAPES:
        raise ValueError(f"escape = {escape!r}: must be one of {', '.join(ESCAPES)}")
    if temp_shape not in TEMP_SHAPES:
        raise ValueError(f"temp_shape = {temp_shape!r}: must be one of {', '.join(TEMP_SHAPES)}")
    if isinstance(max_replans, bool) or not isinstance(max_replans, (int, np.integer)) or not 1 <= max_replans <= 1000:
        raise ValueError(f"max_replans = {max_replans!r}: must be an integer in [1, 1000]")
    s, g = as_point("start", start), as_point("goal", goal)
    c = as_point("avoid_point", avoid_point)
    lo, hi = as_bounds(bounds_low, bounds_high)
    volume = temporary_obstacle(temp_shape, c, half_extent)
    static = tuple(obstacles)

    if bool(volume.contains(g)):
        return failure("goal_in_volume", f"goal {g.tolist()} lies inside the temporary {temp_shape}", tries=0)

    prefix: list[np.ndarray] = []
    leg_start = s
    start_inside = bool(volume.contains(s))
    if escape == "none" and start_inside:
        # Thesis-literal: OMPL would reject the start; say why without asking it.
        return failure("invalid_start", f"start {s.tolist()} lies inside the temporary {temp_shape} "
                                        f"(escape='none')", tries=1)
    if escape != "none" and start_inside:
        r = retreat_point(s, c, temp_shape, half_extent, upward=escape == "retreat_up")
        packed = pack_obstacles(static, settings.clearance)
        a, b = tuple(s.tolist()), tuple(r.tolist())
        if not (point_in_bounds(*b, tuple(lo.tolist()), tuple(hi.tolist())) and segment_free_packed(a, b, packed)):
            return failure("retreat_blocked", f"retreat segment {list(a)} -> {list(b)} hits a static obstacle "
                                              f"or leaves the bounds", tries=0)
        prefix, leg_start = [s], r

    result = failure("no_path", "no try was made", tries=0)
    for k in range(int(max_replans)):
        result = plan_leg(leg_start, g, static + (volume,), lo, hi, settings, try_seed(seed, k), cache)
        result = result.replace(tries=k + 1)
        if result.ok:
            path = np.concatenate([np.asarray(prefix).reshape(-1, 3), result.path], axis=0)
            return result.replace(path=path)
        if result.status not in SEED_DEPENDENT:
            break
    return result


def plan_around_sphere(
    start,
    goal,
    center,
    radius: float,
    obstacles,
    bounds_low,
    bounds_high,
    settings: PlannerSettings | None = None,
    seed: int = 0,
    escape: str = "retreat",
    max_replans: int = 1,
    cache: PlanCache | None = None,
) -> PlanResult:
    """Replan a leg around a DONE arm (docs/model.md §6, "Common goal").

    The sphere (centre `center`, radius chosen by the caller: δc + 5 mm, or
    r_s when that sphere holds the goal) is a temporary obstacle; `escape`
    applies only if the start is inside it. One try by default: docs/model.md
    replans a leg around the same done arm at most once.
    """
    return plan_escape(start, goal, center, "sphere", radius, escape, obstacles, bounds_low, bounds_high,
                       settings, seed, max_replans, cache)


def plan_escape_job(kwargs: dict) -> PlanResult:
    """`plan_escape(**kwargs)`: a module-level entry point for process pools."""
    return plan_escape(**kwargs)
