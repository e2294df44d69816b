"""Planning the legs of a batch of trials on the host (docs/model.md §4).

| function        | what it does                                                            |
|-----------------|-------------------------------------------------------------------------|
| `plan_legs`     | the straight shortcut decided for all legs at once, OMPL for the rest   |
| `planning_time` | a trial's planning time, its legs' times added in leg order             |
| `tally`         | adds stage spans (seconds, counts) to a run's `timings`                 |

Used by `bivo_jax.api` (pick-and-place) and `bivo_jax.scenarios` (scripted
scenarios). Host-side only: NumPy, `planners` (imported when planning).
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from .scene import Scene, leg_seed


def plan_legs(scene: Scene, planner, *, seed: int, trials, legs, starts, goals, workers: Optional[int] = None,
              cache=None, progress: bool = False, timings: Optional[dict] = None):
    """Plan leg `legs[k]` of trial `trials[k]`, from `starts[k]` to `goals[k]`, in `scene` (docs/model.md §4).

    The straight shortcut and invalid endpoints are decided for all legs at once
    (`planners.legs.quick_codes`); only the legs that need OMPL get their seed
    (`leg_seed`) and go to `plan_batch`. Returns (paths, ok, wall_s): a list of
    (n_k, 3) paths and two (n,) arrays; a leg that failed keeps the placeholder
    straight segment [start, goal]. `timings`, where given, gains the seconds of
    the shortcut decisions (`shortcut_s`) and of OMPL (`ompl_s`) and the counts
    `legs` and `ompl_legs`.
    """
    from planners import plan_batch
    from planners.legs import NEEDS_OMPL, STRAIGHT, quick_codes

    t0 = time.perf_counter()
    starts, goals = np.asarray(starts, dtype=np.float64), np.asarray(goals, dtype=np.float64)
    codes = quick_codes(starts, goals, scene.obstacles, scene.bounds_low, scene.bounds_high, planner)
    paths = list(np.stack([starts, goals], axis=1))  # the straight segments (and placeholders)
    ok = codes == STRAIGHT
    wall = np.zeros(len(codes))
    todo = np.flatnonzero(codes == NEEDS_OMPL)
    t1 = time.perf_counter()
    requests = [(starts[k], goals[k], scene.obstacles, (scene.bounds_low, scene.bounds_high),
                 leg_seed(seed, int(trials[k]), int(legs[k]))) for k in todo]
    for k, r in zip(todo, plan_batch(requests, planner, workers=workers, cache=cache, progress=progress)):
        if r.ok:
            paths[k] = r.path
        ok[k] = r.ok
        wall[k] = r.wall_s
    tally(timings, shortcut_s=t1 - t0, ompl_s=time.perf_counter() - t1, legs=len(codes), ompl_legs=len(todo))
    return paths, ok, wall


def tally(timings: Optional[dict], **amounts) -> None:
    """Add `amounts` (seconds, counts) to the entries of `timings`, where it is given: the
    stage spans that the jobs record for `sweeps.profile_e2e`."""
    if timings is not None:
        for key, value in amounts.items():
            timings[key] = timings.get(key, 0) + value


def planning_time(wall_s) -> float:
    """A trial's planning time: its legs' times added one by one in leg order (not NumPy's pairwise sum)."""
    total = 0.0
    for w in np.asarray(wall_s).tolist():
        total += w
    return total
