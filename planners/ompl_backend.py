"""One OMPL plan for a point tool tip in R^3 (docs/model.md §4). Host side only.

`plan_path` always runs OMPL (the straight-segment shortcut lives in
`planners.legs.plan_leg`). It is reproducible:

* **Seeded.** OMPL draws every planner's, sampler's and simplifier's seed
  from one global seed generator. `ompl.util.RNG.setSeed(s)` re-seeds that
  generator, so it is called first, before the state space, the planner and
  the simplifier are built; every RNG they own is then a function of `s`
  alone. (OMPL logs a misleading "Random number generation already started"
  error when this happens after an earlier plan; the re-seed still takes
  effect, so the message is muted.)
* **Terminated by a count, not a clock.** The planner stops when its path
  length reaches the objective's cost threshold
  (`cost_factor` x straight-line distance) or when its termination condition
  has been polled `max_iterations` times (once per iteration for the RRT
  family). A wall-time limit (`max_wall_s`) is only a safety net: a plan it
  stops is reported as `timeout` and no path is returned, so no returned path
  ever depends on machine speed.
* **Exact collision checking.** The state validity checker and a custom
  motion validator use the exact tests of `planners.geometry` (slab method,
  closest point), so every returned segment also passes `segment_free`; no
  feature is missed however thin it is.

OMPL's seed is global to the process, so plans in one process must not run
concurrently (use processes, as `plan_batch` does). PRM and PRMstar are
refused (`planners.settings.UNSUPPORTED_PLANNERS`): OMPL runs their solution
check on a second thread, which deadlocks on the Python callbacks.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import time
import warnings

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from planners.geometry import (
    PackedObstacles,
    as_bounds,
    as_point,
    pack_obstacles,
    path_free,
    point_in_bounds,
    point_in_obstacles,
    segment_free_packed,
)
from planners.settings import PlannerSettings, PlanResult, failure, resolve_planner_class

OMPL_VERSION = importlib.metadata.version("ompl")

# Sampled motion checks (OMPL's discrete validator, PathGeometric.check, path
# interpolation) use this resolution; our own motion validator is exact.
MOTION_RESOLUTION_M = 0.005

# The RRT* family's parent choice (OMPL's setDelayCC). Both ways take the cheapest
# neighbour whose motion is valid: with delayCC (OMPL's default) the neighbours are sorted
# by cost and checked cheapest first until one is valid; without it each neighbour that
# beats the best so far is checked in turn. The second way calls the motion validator more
# often and is still faster here: the escapes' planner time of the 10 000-trial cell fell
# by a quarter (docs/benchmarks.md). The tree is the same (tested), barring exact cost ties
# and segments that graze an obstacle exactly, whose answer could depend on the direction.
DELAY_CC = False

# Rounds of vertex reduction when simplifying; each round is bounded by the
# path size, so this bounds the simplifier's work without a clock.
SIMPLIFY_ROUNDS = 8


def ompl_seed(seed: int, *stream: int) -> int:
    """OMPL seed for (seed, *stream): in [1, 2^31 - 1] (OMPL rejects 0).

    Hashed through NumPy's SeedSequence so that neighbouring user seeds (and
    the per-try streams of escape replans) give unrelated OMPL seeds.
    """
    for s in (seed, *stream):
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"seed = {s!r}: must be an integer >= 0")
    word = int(np.random.SeedSequence([int(seed), *map(int, stream)]).generate_state(1, np.uint32)[0])
    return word % (2**31 - 1) + 1


@contextlib.contextmanager
def _ompl_log_level(level):
    old = ou.getLogLevel()
    ou.setLogLevel(level)
    try:
        yield
    finally:
        ou.setLogLevel(old)


def _seed_ompl(seed: int) -> None:
    with _ompl_log_level(ou.LOG_NONE):
        ou.RNG.setSeed(seed)


class _ExactMotionValidator(ob.MotionValidator):
    """Segment s1 -> s2 valid iff s2 is free and the open segment misses every obstacle."""

    def __init__(self, si, packed: PackedObstacles, low, high):
        super().__init__(si)
        self._packed, self._low, self._high = packed, low, high
        self.checks = 0  # motions checked: `PlanResult.motion_checks`

    def checkMotion(self, s1, s2):  # noqa: N802 (OMPL's name)
        self.checks += 1
        b = (s2[0], s2[1], s2[2])
        if not point_in_bounds(b[0], b[1], b[2], self._low, self._high):
            return False
        if point_in_obstacles(b[0], b[1], b[2], self._packed):
            return False
        return segment_free_packed((s1[0], s1[1], s1[2]), b, self._packed)


class _Budget:
    """Termination condition: a poll count, plus the wall-time safety net.

    `granted` counts the polls answered "keep going", i.e. the iterations the
    planner was allowed. The count is checked first, so a plan that ends on
    its budget is never mistaken for a timeout.
    """

    def __init__(self, max_polls: int, max_wall_s: float):
        self.max_polls = max_polls
        self.deadline = time.perf_counter() + max_wall_s
        self.granted = 0
        self.timed_out = False

    def __call__(self) -> bool:
        if self.granted >= self.max_polls:
            return True
        if time.perf_counter() > self.deadline:
            self.timed_out = True
            return True
        self.granted += 1
        return False


def _path_array(path) -> np.ndarray:
    return np.array([[s[0], s[1], s[2]] for s in path.getStates()], dtype=np.float64)


def plan_path(
    start,
    goal,
    obstacles,
    bounds_low,
    bounds_high,
    settings: PlannerSettings | None = None,
    seed: int = 0,
) -> PlanResult:
    """Plan start -> goal with OMPL around `obstacles`, inside the bounds.

    Args:
      start, goal: (3,) points, m.
      obstacles: sequence of `bivo_jax.scene.Box` / `Sphere`.
      bounds_low, bounds_high: (3,) planning volume, m (points must be strictly inside).
      settings: `PlannerSettings` (defaults if None).
      seed: integer >= 0; same inputs and seed -> the same path, in any process.

    Returns:
      `PlanResult`; an invalid start or goal, no path within the budget and a
      timeout are statuses, never exceptions.
    """
    settings = settings if settings is not None else PlannerSettings()
    s, g = as_point("start", start), as_point("goal", goal)
    lo, hi = as_bounds(bounds_low, bounds_high)
    packed = pack_obstacles(obstacles, settings.clearance)
    oseed = ompl_seed(seed)
    low, high = tuple(lo.tolist()), tuple(hi.tolist())

    def state_free(p) -> bool:
        return point_in_bounds(p[0], p[1], p[2], low, high) and not point_in_obstacles(p[0], p[1], p[2], packed)

    if not state_free(s):
        return failure("invalid_start", f"start {s.tolist()} is outside the bounds or inside an obstacle")
    if not state_free(g):
        return failure("invalid_goal", f"goal {g.tolist()} is outside the bounds or inside an obstacle")
    if np.array_equal(s, g):
        # A zero-length leg: nothing to search, and RRT* never meets a zero cost threshold.
        return PlanResult(path=np.stack([s, g]), status="ok", planner="straight")

    t0 = time.perf_counter()
    with _ompl_log_level(ou.LOG_WARN):
        result = _solve(s, g, packed, low, high, settings, oseed, state_free)
    result = result.replace(wall_s=time.perf_counter() - t0, planner=settings.planner)
    if result.ok and not path_free(result.path, packed, low, high):
        # Cannot happen with the exact validators; never hand out a colliding path.
        warnings.warn(f"OMPL path failed the exact collision check (seed {seed}); reporting no_path")
        result = failure("no_path", "OMPL path failed the exact collision check", wall_s=result.wall_s,
                         planner=settings.planner, iterations=result.iterations, motion_checks=result.motion_checks)
    return result


def _solve(s, g, packed, low, high, settings: PlannerSettings, oseed: int, state_free) -> PlanResult:
    planner_cls = resolve_planner_class(settings.planner)
    _seed_ompl(oseed)  # before anything below allocates an RNG

    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, low[i])
        bounds.setHigh(i, high[i])
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(min(1.0, MOTION_RESOLUTION_M / space.getMaximumExtent()))

    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(state_free)
    motion_validator = _ExactMotionValidator(si, packed, low, high)
    si.setMotionValidator(motion_validator)
    si.setup()

    start_state, goal_state = si.allocState(), si.allocState()
    for i in range(3):
        start_state[i] = float(s[i])
        goal_state[i] = float(g[i])
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(start_state, goal_state)
    objective = ob.PathLengthOptimizationObjective(si)
    objective.setCostThreshold(ob.Cost(settings.cost_factor * float(np.linalg.norm(g - s))))
    pdef.setOptimizationObjective(objective)

    planner = planner_cls(si)
    if settings.range is not None and hasattr(planner, "setRange"):
        planner.setRange(settings.range)
    if hasattr(planner, "setKNearest"):  # the RRT* family's rewiring neighbourhood
        planner.setKNearest(settings.rewiring == "k_nearest")
    if hasattr(planner, "setDelayCC"):
        planner.setDelayCC(DELAY_CC)
    planner.setProblemDefinition(pdef)
    planner.setup()

    budget = _Budget(settings.max_iterations, settings.max_wall_s)
    status = planner.solve(ob.PlannerTerminationCondition(budget))
    iterations = budget.granted

    if budget.timed_out:
        return failure("timeout", f"wall-time safety net ({settings.max_wall_s} s) hit after {iterations} iterations",
                       iterations=iterations, motion_checks=motion_validator.checks)
    exact = status.getStatus() == ob.PlannerStatus.EXACT_SOLUTION and pdef.hasExactSolution()
    if not exact:
        return failure("no_path", f"OMPL: {status.asString()} after {iterations} iterations", iterations=iterations,
                       motion_checks=motion_validator.checks)

    path = og.PathGeometric(pdef.getSolutionPath())
    if settings.simplify or path.getStateCount() > settings.max_waypoints:
        _simplify(si, path)
    points = _path_array(path)
    # OMPL copies the states exactly, but docs/model.md promises the endpoints bit for bit.
    points[0], points[-1] = s, g
    if len(points) > settings.max_waypoints:
        return failure("too_many_waypoints", f"{len(points)} waypoints > max_waypoints = {settings.max_waypoints}",
                       iterations=iterations, motion_checks=motion_validator.checks)
    return PlanResult(path=points, status="ok", iterations=iterations, motion_checks=motion_validator.checks)


def _simplify(si, path) -> None:
    """Remove vertices with OMPL's PathSimplifier, deterministically.

    Only the count-bounded operations are used (reduceVertices and
    collapseCloseVertices, whose step budgets default to the path size); the
    time-bounded `simplify(path, maxTime)` and the B-spline smoother (which
    adds vertices) are not. The simplifier's RNG is seeded like the planner's.
    """
    simplifier = og.PathSimplifier(si)
    for _ in range(SIMPLIFY_ROUNDS):
        before = path.getStateCount()
        simplifier.reduceVertices(path)
        simplifier.collapseCloseVertices(path)
        if path.getStateCount() >= before:
            break
