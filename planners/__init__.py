"""Host-side path planning for bivo_jax (docs/model.md §4, §6): OMPL lives here only.

Nothing in `bivo_jax`'s jitted modules imports this package; the simulator
hands planned polylines to the device as padded arrays.

| name                 | what it does                                                    |
|----------------------|-----------------------------------------------------------------|
| `PlannerSettings`    | validated planner configuration (planner name, budget, ...)    |
| `PlanResult`         | path (n, 3) + status + timing of one plan                       |
| `segment_free`       | exact segment vs boxes/spheres test                             |
| `plan_path`          | one seeded, count-terminated OMPL plan                          |
| `plan_leg`           | straight segment if free (unless forced), else `plan_path`      |
| `plan_escape`        | deadlock replan around a temporary box/sphere, with retreat    |
| `plan_around_sphere` | replan around a DONE arm                                        |
| `plan_batch`         | many legs: shortcuts in-process, OMPL in a spawn pool           |
| `PlanCache`          | on-disk cache keyed by SHA-256 of every input                   |
| `spawn_pool` | a process pool whose workers end when their parent dies |
"""

from planners.batch import PlanRequest, plan_batch
from planners.cache import PlanCache
from planners.geometry import segment_free
from planners.legs import plan_around_sphere, plan_escape, plan_leg
from planners.ompl_backend import plan_path
from planners.settings import STATUSES, PlannerSettings, PlanResult
from planners.workers import spawn_pool


__all__ = [
    "PlanCache",
    "PlanRequest",
    "PlanResult",
    "PlannerSettings",
    "STATUSES",
    "plan_around_sphere",
    "plan_batch",
    "plan_escape",
    "plan_leg",
    "plan_path",
    "segment_free",
    "spawn_pool",
]
