"""Planner configuration (`PlannerSettings`) and the planning answer (`PlanResult`).

Both are host-side values: they never enter `jit`. `PlannerSettings` is
validated on construction and raises a `ValueError` that names the field, the
bad value and the allowed range (the project's config convention, see
`bivo_jax.params`).

| status               | meaning                                                      |
|----------------------|--------------------------------------------------------------|
| `ok`                 | `path` is a collision-free polyline from start to goal      |
| `no_path`            | no exact solution within the iteration budget               |
| `invalid_start`      | start outside the bounds or inside an obstacle              |
| `invalid_goal`       | goal outside the bounds or inside an obstacle               |
| `timeout`            | the wall-time safety net fired (never cached)               |
| `too_many_waypoints` | more than `max_waypoints` vertices even after simplifying   |
| `goal_in_volume`     | escape replans: the goal lies inside the temporary volume   |
| `retreat_blocked`    | escape replans: the retreat segment hits a static obstacle  |
|                      | or leaves the bounds                                        |
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

STATUSES = (
    "ok",
    "no_path",
    "invalid_start",
    "invalid_goal",
    "timeout",
    "too_many_waypoints",
    "goal_in_volume",
    "retreat_blocked",
)

# Planners that OMPL 2.0.1's Python bindings expose in ompl.geometric (the
# error message lists these; resolution itself is by getattr, so planners a
# later OMPL adds work without editing this list).
KNOWN_PLANNERS = (
    "RRTstar",
    "InformedRRTstar",
    "SORRTstar",
    "BITstar",
    "AORRTC",
    "RRTConnect",
    "RRT",
    "FMT",
    "BFMT",
    "KPIECE1",
    "BKPIECE1",
    "LBKPIECE1",
)


# PlannerSettings.rewiring: the RRT* family's neighbourhood (OMPL's setKNearest(False / True))
REWIRINGS = ("k_nearest", "radius")

# OMPL's PRM::solve checks for a solution on a second C++ thread while the
# main thread builds the roadmap; both call our Python validity callbacks, and
# the 2.0.1 bindings do not release the GIL in solve(), so these planners
# deadlock (verified: PRM and PRMstar hang forever). They are also
# nondeterministic by design (two threads race).
UNSUPPORTED_PLANNERS = {
    "PRM": "runs a second OMPL thread that deadlocks on the Python validity callbacks",
    "PRMstar": "runs a second OMPL thread that deadlocks on the Python validity callbacks",
}


def resolve_planner_class(name: str):
    """The OMPL geometric planner class called `name`, or a ValueError naming it."""
    from ompl import base as ob
    from ompl import geometric as og

    if name in UNSUPPORTED_PLANNERS:
        raise ValueError(f"planner = {name!r}: not supported ({UNSUPPORTED_PLANNERS[name]}); "
                         f"use e.g. RRTstar, InformedRRTstar, BITstar or RRTConnect")
    cls = getattr(og, name, None) if isinstance(name, str) and not name.startswith("_") else None
    if not (isinstance(cls, type) and issubclass(cls, ob.Planner)):
        available = [n for n in KNOWN_PLANNERS if isinstance(getattr(og, n, None), type)]
        raise ValueError(
            f"planner = {name!r}: not an OMPL geometric planner; "
            f"valid names include {', '.join(available)}"
        )
    return cls


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """How one leg is planned (docs/model.md §4).

    Attributes:
      planner: OMPL geometric planner class name (`ompl.geometric.<name>`).
      force_planner: plan with OMPL even when the straight segment is free.
      cost_factor: stop as soon as the path length is <= cost_factor x the
        straight-line distance (inf: stop at the first exact solution).
      max_iterations: planner termination-condition polls allowed (one per
        iteration for the RRT family); the deterministic budget.
      max_wall_s: wall-time safety net, s. A plan it cuts is `timeout`.
      range: planner step (setRange), m; None keeps OMPL's default (0.2 x the
        bounds' diagonal). Motion checking is exact, so a long step loses no
        accuracy; it only makes fewer, longer tree edges.
      clearance: obstacles are grown by this margin while planning, m.
      max_waypoints: more vertices than this trigger simplification, and if
        the path is still longer the plan fails `too_many_waypoints`.
      simplify: always run the (seeded, deterministic) OMPL path simplifier.
      rewiring: the neighbourhood the RRT* family (RRTstar, InformedRRTstar,
        SORRTstar) chooses a parent in and rewires: "radius" (the default), the
        ball of radius r(|V|) = gamma (log |V| / |V|)^(1/3) of the thesis'
        Algorithm 1 (Near(T, q_new, |V|); Karaman and Frazzoli), or "k_nearest",
        the k(|V|) = k_rrt log |V| nearest vertices (OMPL's own default). At the
        1000-iteration budget in this R^3, "k_nearest" spends about 3.6x the
        time per deadlock escape for escape paths about 3 % shorter; where the
        cost threshold can be met (a forced plan in free space) it meets it in
        fewer iterations and is the faster one (docs/benchmarks.md). Other
        planners have no such neighbourhood and ignore it.
    """

    planner: str = "RRTstar"
    force_planner: bool = False
    cost_factor: float = 1.05
    max_iterations: int = 1000  # deterministic budget; replans around a box never meet the cost threshold
    max_wall_s: float = 10.0
    range: float | None = None
    clearance: float = 0.0
    max_waypoints: int = 14  # with the retreat prefix, a replan fits the 16-point replan slot
    simplify: bool = False
    rewiring: str = "radius"  # the thesis' Near(T, q_new, |V|); "k_nearest" (OMPL's default): ~3.6x slower

    def __post_init__(self):
        self.validate()

    def validate(self) -> "PlannerSettings":
        def boolean(name: str):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name} = {value!r}: must be True or False")

        def number(name: str, lo: float, hi: float, *, lo_open: bool, allow_inf: bool = False):
            value = getattr(self, name)
            ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
            ok = ok and not math.isnan(value) and (allow_inf or math.isfinite(value))
            ok = ok and (value > lo if lo_open else value >= lo) and value <= hi
            if not ok:
                left = "(" if lo_open else "["
                raise ValueError(f"{name} = {value!r}: allowed range is {left}{lo}, {hi}]")

        def integer(name: str, lo: int, hi: int):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
                raise ValueError(f"{name} = {value!r}: must be an integer in [{lo}, {hi}]")

        if not isinstance(self.planner, str) or not self.planner:
            raise ValueError(f"planner = {self.planner!r}: must be an OMPL planner name such as 'RRTstar'")
        resolve_planner_class(self.planner)
        boolean("force_planner")
        number("cost_factor", 1.0, math.inf, lo_open=False, allow_inf=True)
        integer("max_iterations", 1, 100_000_000)
        number("max_wall_s", 0.0, 86_400.0, lo_open=True)
        if self.range is not None:
            number("range", 0.0, 100.0, lo_open=True)
        number("clearance", 0.0, 1.0, lo_open=False)
        integer("max_waypoints", 2, 100_000)
        boolean("simplify")
        if not isinstance(self.rewiring, str) or self.rewiring not in REWIRINGS:
            raise ValueError(f"rewiring = {self.rewiring!r}: must be one of {', '.join(REWIRINGS)}")
        # Canonical Python types, so that equal settings hash (and cache) alike.
        for name in ("force_planner", "simplify"):
            object.__setattr__(self, name, bool(getattr(self, name)))
        for name in ("max_iterations", "max_waypoints"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("cost_factor", "max_wall_s", "clearance") + (("range",) if self.range is not None else ()):
            object.__setattr__(self, name, float(getattr(self, name)))
        return self

    def replace(self, **changes: Any) -> "PlannerSettings":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


EMPTY_PATH = np.zeros((0, 3), dtype=np.float64)
EMPTY_PATH.setflags(write=False)


@dataclasses.dataclass(frozen=True, eq=False)
class PlanResult:
    """One planning answer.

    Attributes:
      path: (n, 3) float64 waypoint polyline, m; path[0] == start and
        path[-1] == goal exactly. (0, 3) unless status == "ok".
      status: one of `STATUSES`.
      wall_s: planning wall time, s (of the original computation on a cache hit).
      planner: "straight" (shortcut), the OMPL planner name, or "" when
        nothing was planned (e.g. an invalid start).
      iterations: termination-condition polls OMPL used (0 without OMPL).
      motion_checks: segments OMPL asked the motion validator about (0 without OMPL).
      tries: planning attempts used (escape replans; 1 otherwise).
      cache_hit: the answer came from a `PlanCache`.
      message: human-readable detail for failures.
    """

    path: np.ndarray
    status: str
    wall_s: float = 0.0
    planner: str = ""
    iterations: int = 0
    motion_checks: int = 0
    tries: int = 1
    cache_hit: bool = False
    message: str = ""

    def __post_init__(self):
        # Read-only: duplicate requests in a batch share one result object.
        path = np.asarray(self.path, dtype=np.float64).reshape(-1, 3)
        path.setflags(write=False)
        object.__setattr__(self, "path", path)
        if self.status not in STATUSES:
            raise ValueError(f"status = {self.status!r}: must be one of {', '.join(STATUSES)}")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def length(self) -> float:
        """Polyline arc length, m (0 for a failure)."""
        if len(self.path) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())

    def replace(self, **changes: Any) -> "PlanResult":
        return dataclasses.replace(self, **changes)

    def same_answer(self, other: "PlanResult") -> bool:
        """Same status and bit-identical path (ignores wall time, tries, cache flag)."""
        return (
            self.status == other.status
            and self.path.shape == other.path.shape
            and self.path.tobytes() == other.path.tobytes()
        )


def failure(status: str, message: str = "", **fields: Any) -> PlanResult:
    return PlanResult(path=EMPTY_PATH, status=status, message=message, **fields)
