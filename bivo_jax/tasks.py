"""Host-side trial descriptions and their padded device form.

A `TrialTask` is one trial as plain NumPy data: a table of legs (waypoint
polylines), and how the arms walk through it:

* `pick_and_place`: objects are claimed at run time (docs/model.md §3); every leg the
  trial can take is planned up front (docs/model.md §4) and indexed by `leg_index`.
* `scripted`: each arm follows a fixed list of legs with a pause after each
  (`scripted_task` builds one from polylines and pauses). Stress scenarios
  and the hand-solved tests use it; users bring their own paths with it.

`stack_tasks` pads a list of tasks to one `TaskArrays` pytree of fixed shapes
(waypoint capacity W, leg count L, script length P), the only form the
simulator sees.

Leg indices for pick-and-place with N objects (26 legs for N = 6):

| legs            | index          |
|-----------------|----------------|
| home_a -> obj_j | a * N + j      |
| obj_j -> bowl   | 2N + j         |
| bowl -> obj_j   | 3N + j         |
| bowl -> home_a  | 4N + a         |
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

PICK_AND_PLACE = 0
SCRIPTED = 1

# Leg kinds: what an arm does on arriving at the leg's end.
KIND_TO_OBJECT = 0  # grab pause, then go to the bowl
KIND_TO_BOWL = 1  # drop pause, then claim the next object
KIND_TO_HOME = 2  # done
KIND_SCRIPTED = 3  # pause given by the script


def leg_home_to_object(arm: int, obj: int, n: int) -> int:
    return arm * n + obj


def leg_object_to_bowl(obj: int, n: int) -> int:
    return 2 * n + obj


def leg_bowl_to_object(obj: int, n: int) -> int:
    return 3 * n + obj


def leg_bowl_to_home(arm: int, n: int) -> int:
    return 4 * n + arm


def pick_and_place_endpoints(homes: np.ndarray, bowl: np.ndarray, objects: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(start, goal) of every pick-and-place leg, in leg-index order."""
    n = len(objects)
    legs: list[tuple[np.ndarray, np.ndarray]] = []
    for a in range(2):
        for j in range(n):
            legs.append((homes[a], objects[j]))
    legs += [(objects[j], bowl) for j in range(n)]
    legs += [(bowl, objects[j]) for j in range(n)]
    legs += [(bowl, homes[a]) for a in range(2)]
    return legs


def clean_polyline(points: np.ndarray) -> np.ndarray:
    """Drop consecutive duplicate waypoints (zero-length segments)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("a path needs at least one waypoint")
    keep = [0] + [i for i in range(1, len(pts)) if np.any(pts[i] != pts[i - 1])]
    pts = pts[keep]
    if len(pts) == 1:
        pts = np.concatenate([pts, pts])
    return pts


@dataclasses.dataclass
class TrialTask:
    """One trial, host side.

    Attributes:
      mode: PICK_AND_PLACE or SCRIPTED.
      start: (2, 3) initial tool tips, m.
      legs: list of L polylines, each (n_i, 3), m.
      legs_ok: (L,) False where planning failed (the trial fails on taking it).
      objects: (N, 3) object positions (pick-and-place), else (0, 3).
      script_legs: (2, P) leg index per step, -1 padding (scripted).
      script_pauses: (2, P) pause after each step, ticks (scripted).
      initial_pause: (2,) ticks before the first leg (scripted).
      planning_time_s: host planning wall time of this trial's legs.
      obstacles: the scene's static obstacles (arm-environment collisions).
    """

    mode: int
    start: np.ndarray
    legs: list[np.ndarray]
    legs_ok: np.ndarray
    objects: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    script_legs: np.ndarray = dataclasses.field(default_factory=lambda: np.full((2, 1), -1, np.int32))
    script_pauses: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((2, 1), np.int32))
    initial_pause: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, np.int32))
    planning_time_s: float = 0.0
    obstacles: tuple = ()  # static obstacles (scene.Box / scene.Sphere), for arm-env collisions
    marks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))  # points of interest

    def leg_kind(self, leg: int) -> int:
        if self.mode == SCRIPTED:
            return KIND_SCRIPTED
        n = len(self.objects)
        if leg < 2 * n or 3 * n <= leg < 4 * n:
            return KIND_TO_OBJECT
        if leg < 3 * n:
            return KIND_TO_BOWL
        return KIND_TO_HOME


def scripted_task(arm_programs: Sequence[Sequence], tau: float, obstacles: tuple = ()) -> TrialTask:
    """A trial from explicit per-arm programs.

    Each program is a list whose items are polylines ((n, 3) arrays, m) or
    pauses (a float, seconds). Consecutive pauses add up; a leading pause
    delays the first leg; a pause after the last polyline is ignored (the arm
    is done on arriving). An arm with no polyline is done at its start, which
    is then given as a one-point polyline `[[x, y, z]]`.
    """
    if len(arm_programs) != 2:
        raise ValueError(f"arm_programs: expected 2 programs, got {len(arm_programs)}")
    legs: list[np.ndarray] = []
    starts = []
    script_legs: list[list[int]] = []
    script_pauses: list[list[int]] = []
    initial = []
    for a, program in enumerate(arm_programs):
        steps: list[int] = []
        pauses: list[int] = []
        lead = 0.0
        pending_pause = 0.0
        start = None
        for item in program:
            if np.isscalar(item):
                if not (float(item) >= 0.0):
                    raise ValueError(f"arm_programs[{a}]: pause {item!r} must be >= 0 s")
                if steps:
                    pending_pause += float(item)
                else:
                    lead += float(item)
                continue
            pts = np.asarray(item, dtype=np.float64).reshape(-1, 3)
            if not np.all(np.isfinite(pts)):
                raise ValueError(f"arm_programs[{a}]: a polyline has non-finite waypoints")
            if start is None:
                start = pts[0]
            if len(pts) == 1:
                continue
            if steps:
                pauses[-1] = int(round(pending_pause / tau))
            pending_pause = 0.0
            legs.append(clean_polyline(pts))
            steps.append(len(legs) - 1)
            pauses.append(0)
        if start is None:
            raise ValueError(f"arm_programs[{a}]: needs at least one waypoint (its start)")
        starts.append(start)
        script_legs.append(steps)
        script_pauses.append(pauses)
        initial.append(int(round(lead / tau)))
    p = max(1, max(len(s) for s in script_legs))
    sl = np.full((2, p), -1, np.int32)
    sp = np.zeros((2, p), np.int32)
    for a in range(2):
        sl[a, : len(script_legs[a])] = script_legs[a]
        sp[a, : len(script_pauses[a])] = script_pauses[a]
    if not legs:
        legs = [np.stack([starts[0], starts[0]])]
    return TrialTask(
        mode=SCRIPTED,
        start=np.stack(starts),
        legs=legs,
        legs_ok=np.ones(len(legs), bool),
        script_legs=sl,
        script_pauses=sp,
        initial_pause=np.asarray(initial, np.int32),
        obstacles=tuple(obstacles),
    )


@dataclasses.dataclass(frozen=True)
class TaskArrays:
    """A batch of trials as padded arrays (leading axis B = trials).

    legs_pts: (B, L, W, 3) waypoints, padded by repeating the last one.
    legs_cum: (B, L, W) cumulative arc length, +inf on padding.
    legs_len: (B, L) leg length.
    legs_ok: (B, L) bool.
    leg_kind: (B, L) int32 KIND_*.
    start: (B, 2, 3).
    objects: (B, N, 3) (N = 0 for scripted batches).
    side: (B, N) int32, the arm owning each object under HCSM (`hcsm_sides`).
    script_legs, script_pauses: (B, 2, P) int32.
    initial_pause: (B, 2) int32.
    """

    legs_pts: np.ndarray
    legs_cum: np.ndarray
    legs_len: np.ndarray
    legs_ok: np.ndarray
    leg_kind: np.ndarray
    start: np.ndarray
    objects: np.ndarray
    side: np.ndarray
    marks: np.ndarray
    script_legs: np.ndarray
    script_pauses: np.ndarray
    initial_pause: np.ndarray
    mode: int

    @property
    def n_trials(self) -> int:
        return self.legs_pts.shape[0]

    @property
    def waypoints(self) -> int:
        return self.legs_pts.shape[2]

    def take(self, idx: np.ndarray) -> "TaskArrays":
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self) if f.name != "mode"}
        )


def _stack_marks(tasks: Sequence[TrialTask]) -> np.ndarray:
    m = {len(t.marks) for t in tasks}
    if len(m) != 1:
        raise ValueError("stack_tasks: all trials of a batch must have the same number of marks")
    return np.stack([np.asarray(t.marks, float).reshape(-1, 3) for t in tasks])


def hcsm_sides(objects: np.ndarray, n: int | None = None) -> np.ndarray:
    """HCSM's side split (docs/model.md §7): arm 1 (home at +y) owns the objects at or above
    the median y, arm 2 the rest; padded to n entries."""
    objects = np.asarray(objects).reshape(-1, 3)
    n = len(objects) if n is None else n
    side = np.zeros(n, np.int32)
    if len(objects):
        side[: len(objects)] = np.where(objects[:, 1] >= np.median(objects[:, 1]), 0, 1)
    return side


def polyline_arrays(pts: np.ndarray, capacity: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Pad one polyline to `capacity` waypoints; return (pts, cum, length)."""
    out_pts, out_cum, length = _pad_polylines(np.asarray(pts, dtype=np.float64)[None], capacity)
    return out_pts[0], out_cum[0], float(length[0])


def _pad_polylines(group: np.ndarray, capacity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`polyline_arrays` of m polylines of n waypoints each, (m, n, 3)."""
    n = group.shape[1]
    if n > capacity:
        raise ValueError(f"a path has {n} waypoints, more than max_waypoints = {capacity}")
    seg = np.linalg.norm(np.diff(group, axis=1), axis=2)
    cum = np.concatenate([np.zeros((len(group), 1)), np.cumsum(seg, axis=1)], axis=1)
    out_pts = np.concatenate([group, np.repeat(group[:, -1:], capacity - n, axis=1)], axis=1)
    out_cum = np.concatenate([cum, np.full((len(group), capacity - n), np.inf)], axis=1)
    return out_pts, out_cum, cum[:, -1]


def padded_polylines(paths, capacity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`polyline_arrays(clean_polyline(p), capacity)` for many paths at once:
    (m, capacity, 3) points, (m, capacity) arc lengths, (m,) lengths. `paths` is a
    sequence of (n_i, 3) paths, or one (m, n, 3) array of them. Paths of one length
    are padded together; the few with repeated waypoints are cleaned first."""
    if isinstance(paths, np.ndarray) and paths.ndim == 3:
        groups = [(np.arange(len(paths)), paths.astype(np.float64, copy=False))]
    else:
        arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in paths]
        groups = [(np.asarray(js), np.stack([arrays[j] for j in js])) for js in _by_length(arrays)]
    pts_out = np.empty((sum(len(js) for js, _ in groups), capacity, 3))
    cum_out = np.empty((len(pts_out), capacity))
    len_out = np.empty(len(pts_out))
    todo = []
    for js, g in groups:
        repeats = (g.shape[1] < 2) | np.any(np.all(g[:, 1:] == g[:, :-1], axis=2), axis=1)
        if not repeats.any():
            todo.append((js, g))
            continue
        todo.append((js[~repeats], g[~repeats]))
        cleaned = [clean_polyline(p) for p in g[repeats]]
        todo += [(js[repeats][ks], np.stack([cleaned[k] for k in ks])) for ks in _by_length(cleaned)]
    for js, g in todo:
        if len(js):
            pts_out[js], cum_out[js], len_out[js] = _pad_polylines(g, capacity)
    return pts_out, cum_out, len_out


def _by_length(arrays: Sequence[np.ndarray]) -> list[list[int]]:
    """Indices of `arrays`, grouped by their length."""
    groups: dict[int, list[int]] = {}
    for j, a in enumerate(arrays):
        groups.setdefault(len(a), []).append(j)
    return list(groups.values())


def _pow2(n: int) -> int:
    return 1 << max(1, int(n - 1).bit_length())


def stack_tasks(tasks: Sequence[TrialTask], waypoints: int | None = None) -> TaskArrays:
    """Pad and stack trials. All tasks must share a mode; legs are padded to
    `waypoints` points (default: the batch's longest leg, rounded up to a power
    of two, so that few batch shapes compile). Padding never changes a result.
    """
    if not tasks:
        raise ValueError("stack_tasks: no tasks given")
    mode = tasks[0].mode
    if any(t.mode != mode for t in tasks):
        raise ValueError("stack_tasks: all trials of a batch must have the same mode")
    n_leg = max(len(t.legs) for t in tasks)
    n_obj = max(len(t.objects) for t in tasks)
    p = max(t.script_legs.shape[1] for t in tasks)
    b = len(tasks)
    longest = max(len(leg) for t in tasks for leg in t.legs)
    if waypoints is None:
        waypoints = _pow2(longest)
    if longest > waypoints:
        raise ValueError(f"a path has {longest} waypoints, more than max_waypoints = {waypoints}")
    pts = np.zeros((b, n_leg, waypoints, 3))
    cum = np.full((b, n_leg, waypoints), np.inf)
    length = np.zeros((b, n_leg))
    ok = np.zeros((b, n_leg), bool)
    kind = np.zeros((b, n_leg), np.int32)
    same = all(len(t.legs) == n_leg and all(len(leg) == longest for leg in t.legs) for t in tasks)
    if same:
        # the common case (e.g. every leg a straight segment): no per-leg Python
        legs = np.asarray([t.legs for t in tasks], dtype=np.float64)  # (B, L, n, 3)
        pts[:, :, :longest] = legs
        pts[:, :, longest:] = legs[:, :, -1:]
        c = np.concatenate([np.zeros((b, n_leg, 1)), np.cumsum(np.linalg.norm(np.diff(legs, axis=2), axis=-1), axis=-1)], -1)
        cum[:, :, :longest] = c
        length[:] = c[:, :, -1]
    for i, t in enumerate(tasks):
        if not same:
            for j, leg in enumerate(t.legs):
                pts[i, j], cum[i, j], length[i, j] = polyline_arrays(leg, waypoints)
        ok[i, : len(t.legs)] = t.legs_ok
        kind[i, : len(t.legs)] = [t.leg_kind(j) for j in range(len(t.legs))]
    objects = np.zeros((b, n_obj, 3))
    sl = np.full((b, 2, p), -1, np.int32)
    sp = np.zeros((b, 2, p), np.int32)
    for i, t in enumerate(tasks):
        objects[i, : len(t.objects)] = t.objects
        sl[i, :, : t.script_legs.shape[1]] = t.script_legs
        sp[i, :, : t.script_pauses.shape[1]] = t.script_pauses
    return TaskArrays(
        legs_pts=pts,
        legs_cum=cum,
        legs_len=length,
        legs_ok=ok,
        leg_kind=kind,
        start=np.stack([t.start for t in tasks]),
        objects=objects,
        side=np.stack([hcsm_sides(t.objects, n_obj) for t in tasks]).astype(np.int32),
        marks=_stack_marks(tasks),
        script_legs=sl,
        script_pauses=sp,
        initial_pause=np.stack([t.initial_pause for t in tasks]).astype(np.int32),
        mode=mode,
    )
