"""Stress scenarios of docs/model.md §9 (thesis 4.3, scaled to metres) as trial generators.

| scenario              | what each trial is                                             |
|-----------------------|----------------------------------------------------------------|
| `pick_and_place`      | the default job (`bivo_jax.api.build_pick_and_place`)          |
| `double_intersection` | two straight polylines in empty space that cross exactly twice |
| `common_goal`         | both arms from an object position to the bowl, drop, home      |
| `deadlock`            | arm 2 runs arm 1's leg backwards (start/goal swapped ±1 cm)    |

Every trial draws from `trial_rng(seed, trial)` only (docs/model.md §11).
`SCENARIO_PARAMS` holds the parameter defaults a scenario changes.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .params import Params
from .planning import plan_legs, planning_time
from .scene import DEFAULT_SCENE, Scene, sample_objects, trial_rng
from .tasks import scripted_task

SCENARIOS = ("pick_and_place", "double_intersection", "common_goal", "deadlock")

# docs/model.md §9: δc = 0.1, r_s = 0.03, deadlock_box = 0.1 for the double intersection.
SCENARIO_PARAMS = {
    "pick_and_place": {},
    "double_intersection": {"detection_range": 0.1, "safety_radius": 0.03, "deadlock_box": 0.1},
    "common_goal": {},
    "deadlock": {},
}

# The double intersection happens in empty space: no table, room to replan.
OPEN_SPACE = Scene(
    name="open_space",
    obstacles=(),
    bounds_low=(-1.0, -1.0, -1.0),
    bounds_high=(2.2, 2.2, 2.2),
    object_low=(0.0, 0.0, 0.0),
    object_high=(1.2, 1.2, 1.2),
)

DI_P1 = np.array([0.0, 0.0, 0.0])
DI_Q1 = np.array([0.2, 0.0, 0.3])
DI_BOX = (0.0, 1.2)
DI_LENGTH = (0.2, 1.8)
DI_CLEARANCE = 1e-3  # m: paths may touch only at their two crossings


def scenario_scene(scenario: str, scene: Scene = DEFAULT_SCENE) -> Scene:
    check_scenario(scenario)
    return OPEN_SPACE if scenario == "double_intersection" else scene


def check_scenario(scenario: str) -> str:
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario = {scenario!r}: must be one of {', '.join(SCENARIOS)}")
    return scenario


# ---- geometry -------------------------------------------------------------------


def segment_distance(a0, a1, b0, b1) -> float:
    """Closest distance between segments [a0, a1] and [b0, b1] in 3D."""
    a0, a1, b0, b1 = (np.asarray(v, float) for v in (a0, a1, b0, b1))
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    aa, ee, ff = d1 @ d1, d2 @ d2, d2 @ r
    if aa <= 1e-18 and ee <= 1e-18:
        return float(np.linalg.norm(r))
    if aa <= 1e-18:
        s, t = 0.0, np.clip(ff / ee, 0, 1)
    else:
        c = d1 @ r
        if ee <= 1e-18:
            s, t = np.clip(-c / aa, 0, 1), 0.0
        else:
            b = d1 @ d2
            den = aa * ee - b * b
            s = np.clip((b * ff - c * ee) / den, 0, 1) if den > 1e-18 else 0.0
            t = (b * s + ff) / ee
            if t < 0:
                s, t = np.clip(-c / aa, 0, 1), 0.0
            elif t > 1:
                s, t = np.clip((b - c) / aa, 0, 1), 1.0
    return float(np.linalg.norm(a0 + d1 * s - (b0 + d2 * t)))


def crossings(p1: np.ndarray, p2: np.ndarray, tol: float = 1e-9) -> list[tuple[int, int]]:
    """Segment pairs (i of p1, j of p2) closer than tol."""
    return [
        (i, j)
        for i in range(len(p1) - 1)
        for j in range(len(p2) - 1)
        if segment_distance(p1[i], p1[i + 1], p2[j], p2[j + 1]) < tol
    ]


def double_intersection_paths(rng: np.random.Generator, max_tries: int = 10_000):
    """P1 = [p1, p2, p3], P2 = [q1, e_near, q3, e_far] crossing exactly at t1 ∈ s1, t2 ∈ s2.

    Thesis 4.3.1: s1 = p2p3 of length in [0.2, 1.8] between random points of
    [0, 1.2]³, s2 = p1p2; t1, t2 random on s1, s2; q3 random; from q3, rays
    through t1 and t2 of lengths in [0.2, 1.8] end at e1, e2; q1 joins the
    nearer end. Resampled until every segment length is in [0.2, 1.8] and
    the paths come within 1 mm of each other only at t1 and t2.

    Returns (P1 (3, 3), P2 (4, 3), marks (2, 3) = [t1, t2]).
    """
    lo, hi = DI_BOX
    lmin, lmax = DI_LENGTH
    ok_len = lambda v: lmin <= float(np.linalg.norm(v)) <= lmax
    for _ in range(max_tries):
        p2, p3 = rng.uniform(lo, hi, 3), rng.uniform(lo, hi, 3)
        if not (ok_len(p3 - p2) and ok_len(p2 - DI_P1)):
            continue
        t1 = p2 + rng.uniform(0.1, 0.9) * (p3 - p2)
        t2 = DI_P1 + rng.uniform(0.1, 0.9) * (p2 - DI_P1)
        q3 = rng.uniform(lo, hi, 3)
        ends = []
        for t in (t1, t2):
            u = t - q3
            du = float(np.linalg.norm(u))
            length = rng.uniform(lmin, lmax)
            if du < 0.05 or length <= du + 0.05:  # the ray must pass through t, with room beyond
                break
            ends.append(q3 + u / du * length)
        if len(ends) < 2:
            continue
        near, far = (0, 1) if np.linalg.norm(ends[0] - DI_Q1) <= np.linalg.norm(ends[1] - DI_Q1) else (1, 0)
        path1 = np.stack([DI_P1, p2, p3])
        path2 = np.stack([DI_Q1, ends[near], q3, ends[far]])
        if not all(ok_len(path2[i + 1] - path2[i]) for i in range(3)):
            continue
        marks = np.stack([t1, t2])
        # exactly two crossings: only the constructed ones, every other pair well apart
        close = crossings(path1, path2, DI_CLEARANCE)
        expected = {(1, 1 if near == 0 else 2), (0, 2 if near == 0 else 1)}
        if set(close) != expected:
            continue
        if any(segment_distance(path1[i], path1[i + 1], path2[j], path2[j + 1]) > 1e-9 for i, j in expected):
            continue
        return path1, path2, marks
    raise RuntimeError("double_intersection_paths: no valid pair found")  # pragma: no cover


def count_runs(d: np.ndarray, dc: float) -> list[tuple[int, int]]:
    """Contiguous runs of d <= dc: [(first, last), ...]."""
    inside = np.concatenate([[False], d <= dc, [False]])
    edges = np.flatnonzero(np.diff(inside.astype(int)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def initial_runs_mask(path1: np.ndarray, path2: np.ndarray, marks: np.ndarray, p: Params) -> int:
    """Which crossings the t = 0 horizon (both arms at v0) shows as conflicts: a bitmask over marks."""
    from .oracle import Path

    a, b = Path(path1), Path(path2)
    h = int(math.ceil(min(a.length, b.length) / p.step_length))
    s = np.arange(h + 1) * p.step_length
    pa, pb = a.at_many(np.minimum(s, a.length)), b.at_many(np.minimum(s, b.length))
    d = np.linalg.norm(pa - pb, axis=1)
    mask = 0
    for k0, k1 in count_runs(d, p.detection_range):
        mid = (pa[(k0 + k1) // 2] + pb[(k0 + k1) // 2]) / 2
        mask |= 1 << int(np.argmin(np.linalg.norm(marks - mid, axis=1)))
    return mask


def classify_double_intersection(marks_hit: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Thesis 4.3.1's categories from the crossings responded to and those seen at t = 0.

    None: no response; Successive: responses at both crossings; Resolved: a
    response at one, though both showed conflicts at first; Single: one
    response, one conflict seen.
    """
    hit = np.asarray(marks_hit)
    n_hit = (hit & 1) + ((hit >> 1) & 1)
    n_init = (np.asarray(initial) & 1) + ((np.asarray(initial) >> 1) & 1)
    return np.where(n_hit == 0, "None", np.where(n_hit == 2, "Successive", np.where(n_init == 2, "Resolved", "Single")))


# ---- trial builders ---------------------------------------------------------------


def build_double_intersection(p: Params, *, seed: int, trials: Sequence[int]):
    """Tasks and the t = 0 conflict mask of each trial (no planner, no table)."""
    tasks, initial = [], []
    for i in trials:
        path1, path2, marks = double_intersection_paths(trial_rng(seed, i))
        task = scripted_task([[path1], [path2]], p.tau)
        task.marks = marks
        tasks.append(task)
        initial.append(initial_runs_mask(path1, path2, marks, p))
    return tasks, np.asarray(initial)


def _plan_scripted(scene: Scene, p: Params, seed: int, trials, programs_of, planner, workers, cache, progress):
    """Plan the legs (start, goal) of scripted trials with OMPL, then build their tasks.

    programs_of(rng) -> per arm, a list of waypoints and pauses: consecutive
    points become planned legs.
    """
    from planners import PlannerSettings

    planner = planner if planner is not None else PlannerSettings()
    specs, ids, legs, starts, goals = [], [], [], [], []
    for i in trials:
        arms = programs_of(trial_rng(seed, i))
        specs.append(arms)
        leg = 0
        for items in arms:
            pts = [x for x in items if not np.isscalar(x)]
            for a, b in zip(pts[:-1], pts[1:]):
                ids.append(i)
                legs.append(leg)
                starts.append(a)
                goals.append(b)
                leg += 1
    paths, oks, walls = plan_legs(scene, planner, seed=seed, trials=ids, legs=legs, starts=np.reshape(starts, (-1, 3)),
                                  goals=np.reshape(goals, (-1, 3)), workers=workers, cache=cache, progress=progress)
    results = iter(zip(paths, oks.tolist(), walls.tolist()))
    tasks = []
    for arms in specs:
        programs, ok, walls_of = [], True, []
        for items in arms:
            prog, last = [], None
            for x in items:
                if np.isscalar(x):
                    prog.append(float(x))
                    continue
                if last is not None:
                    path, leg_ok, leg_wall = next(results)
                    ok &= leg_ok
                    walls_of.append(leg_wall)
                    prog.append(path)
                last = np.asarray(x, float)
            programs.append(prog)
        task = scripted_task(programs, p.tau, scene.obstacles)
        task.legs_ok[:] = ok  # a failed leg fails the trial when it is taken
        task.planning_time_s = planning_time(walls_of)
        tasks.append(task)
    return tasks


def build_common_goal(scene: Scene, p: Params, *, seed: int, trials, planner=None, workers=None, cache=None,
                      progress=False):
    """Both arms start at random object positions, go to the bowl, drop, go home (thesis 4.3.2)."""
    homes, bowl = np.asarray(scene.homes), np.asarray(scene.bowl)

    def programs(rng):
        starts = sample_objects(scene, 2, rng)
        return [[starts[a], bowl, p.pause_time, homes[a]] for a in range(2)]

    return _plan_scripted(scene, p, seed, trials, programs, planner, workers, cache, progress)


def build_deadlock(scene: Scene, p: Params, *, seed: int, trials, planner=None, workers=None, cache=None,
                   progress=False):
    """Arm 1 from a random start to a random goal in the object range; arm 2 from
    within 1 cm of arm 1's goal to within 1 cm of arm 1's start (thesis 4.3.3)."""
    lo, hi = np.asarray(scene.object_low), np.asarray(scene.object_high)

    def near(rng, c):
        r, a = 0.01 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        return c + np.array([r * math.cos(a), r * math.sin(a), 0.0])

    def programs(rng):
        while True:
            s1, g1 = rng.uniform(lo, hi), rng.uniform(lo, hi)
            if np.linalg.norm(g1 - s1) >= 2 * p.detection_range:
                break
        return [[s1, g1], [near(rng, g1), near(rng, s1)]]

    return _plan_scripted(scene, p, seed, trials, programs, planner, workers, cache, progress)
