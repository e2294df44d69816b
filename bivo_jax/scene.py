"""Scenes are data: static obstacles, homes, bowl and object sampling ranges.

The default scene is the thesis' pick-and-place table (docs/model.md §1), scaled from
the thesis' 0.1 m units to metres. A user adds a scene by building a `Scene`
(or loading one from a TOML table with `Scene.from_mapping`); the simulator
and the planners read nothing else.

Obstacles are axis-aligned boxes (centre, half extents) and spheres (centre,
radius). A point is *inside* an obstacle when it is strictly inside it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]

    def contains(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        d = np.abs(p - np.asarray(self.center)) < np.asarray(self.half_extents)
        return np.all(d, axis=-1)


@dataclasses.dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float

    def contains(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return np.linalg.norm(p - np.asarray(self.center), axis=-1) < self.radius


Obstacle = Box | Sphere


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    bad = ValueError(f"{name} = {value!r}: must be three finite numbers (x, y, z) in metres")
    if isinstance(value, (str, bytes)) or any(isinstance(v, (bool, str, bytes)) for v in np.ravel(value)):
        raise bad
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise bad from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise bad
    return tuple(float(v) for v in arr)


def _length(name: str, value: Any, zero_ok: bool = False) -> float:
    """A finite number of metres (not a bool or a string), > 0 or with `zero_ok` >= 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not np.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
        raise ValueError(f"{name} = {value!r}: must be a finite number {'>=' if zero_ok else '>'} 0 (metres)")
    return float(value)


def _entry(table: str, i: int, entry: Any, keys: tuple[str, ...]) -> dict[str, Any]:
    """One `{key = value, ...}` item of a scene's boxes or spheres list, with exactly `keys`."""
    name = f"{table}[{i}]"
    if not isinstance(entry, Mapping):
        raise ValueError(f"{name} = {entry!r}: must be a table {{{', '.join(f'{k} = ...' for k in keys)}}}")
    missing = [k for k in keys if k not in entry]
    unknown = sorted(set(entry) - set(keys))
    if missing or unknown:
        what = f"missing {missing[0]!r}" if missing else f"unknown key {unknown[0]!r}"
        raise ValueError(f"{name} = {dict(entry)!r}: {what}; an item has exactly {', '.join(keys)}")
    return dict(entry)


def _homes(value: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ValueError(f"homes = {value!r}: must be two points [[x, y, z], [x, y, z]], one per arm")
    return tuple(_vec3(f"homes[{i}]", h) for i, h in enumerate(value))


def _inside(name: str, value, low, high) -> None:
    p, lo, hi = (np.asarray(v, dtype=float) for v in (value, low, high))
    if np.any(p < lo) or np.any(p > hi):
        raise ValueError(f"{name} = {tuple(value)!r}: lies outside the planning bounds "
                         f"[{tuple(low)!r}, {tuple(high)!r}]")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A pick-and-place workspace.

    Attributes:
      name: label written into result rows.
      homes: (2, 3) tool-tip home of arm 1 and arm 2, m.
      bowl: (3,) drop point, m.
      obstacles: static obstacles (boxes and spheres).
      object_low, object_high: (3,) sampling box of object positions, m.
      object_spacing: minimum pairwise distance between objects, m.
      bounds_low, bounds_high: (3,) planning volume, m.
    """

    name: str = "pick_and_place"
    homes: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.00, 0.10, 0.20),
        (0.00, -0.10, 0.20),
    )
    bowl: tuple[float, float, float] = (-0.10, 0.00, 0.08)
    obstacles: tuple[Obstacle, ...] = (
        Box(center=(0.0, 0.0, 0.0), half_extents=(0.398 / 2, 0.556 / 2, 0.030 / 2)),
    )
    object_low: tuple[float, float, float] = (-0.05, -0.15, 0.033)
    object_high: tuple[float, float, float] = (0.10, 0.15, 0.033)
    object_spacing: float = 0.04
    bounds_low: tuple[float, float, float] = (-0.25, -0.30, -0.02)
    bounds_high: tuple[float, float, float] = (0.25, 0.30, 0.40)

    def __post_init__(self):
        self.validate()

    def validate(self) -> "Scene":
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name = {self.name!r}: must be a non-empty string")
        homes = _homes(self.homes)
        if homes[0] == homes[1]:
            raise ValueError(f"homes = {self.homes!r}: the two arms' homes must differ")
        _vec3("bowl", self.bowl)
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, (Box, Sphere)):
                raise ValueError(f"obstacles[{i}] = {ob!r}: must be a Box or a Sphere")
        for i, box in enumerate(self.boxes):
            _vec3(f"boxes[{i}].center", box.center)
            if min(_vec3(f"boxes[{i}].half_extents", box.half_extents)) <= 0:
                raise ValueError(f"boxes[{i}].half_extents = {box.half_extents!r}: must all be > 0")
        for i, sphere in enumerate(self.spheres):
            _vec3(f"spheres[{i}].center", sphere.center)
            _length(f"spheres[{i}].radius", sphere.radius)
        lo, hi = np.asarray(_vec3("object_low", self.object_low)), np.asarray(_vec3("object_high", self.object_high))
        if np.any(lo > hi):
            raise ValueError(f"object_low = {self.object_low!r}: must not exceed object_high = {self.object_high!r}")
        blo, bhi = np.asarray(_vec3("bounds_low", self.bounds_low)), np.asarray(_vec3("bounds_high", self.bounds_high))
        if np.any(blo >= bhi):
            raise ValueError(f"bounds_low = {self.bounds_low!r}: must be below bounds_high = {self.bounds_high!r}")
        _length("object_spacing", self.object_spacing, zero_ok=True)
        for i, h in enumerate(self.homes):
            _inside(f"homes[{i}]", h, self.bounds_low, self.bounds_high)
        _inside("bowl", self.bowl, self.bounds_low, self.bounds_high)
        _inside("object_low", self.object_low, self.bounds_low, self.bounds_high)
        _inside("object_high", self.object_high, self.bounds_low, self.bounds_high)
        for name, p in [("homes[0]", self.homes[0]), ("homes[1]", self.homes[1]), ("bowl", self.bowl)]:
            if self.inside_obstacle(np.asarray(p)):
                raise ValueError(f"{name} = {p!r}: lies inside a static obstacle")
        return self

    def inside_obstacle(self, p: np.ndarray) -> np.ndarray:
        """True where the point(s) p (..., 3) lie strictly inside any obstacle."""
        p = np.asarray(p, dtype=float)
        out = np.zeros(p.shape[:-1], dtype=bool)
        for ob in self.obstacles:
            out |= ob.contains(p)
        return out

    @property
    def boxes(self) -> tuple[Box, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Box))

    @property
    def spheres(self) -> tuple[Sphere, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, Sphere))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "Scene":
        """Build a scene from a TOML-like mapping.

        Obstacles are given as `boxes = [{center = [...], half_extents = [...]}]`
        and `spheres = [{center = [...], radius = r}]`; giving either list (even
        an empty one) replaces the default obstacles (the table).
        """
        values = dict(values)
        known = ({f.name for f in dataclasses.fields(cls)} - {"obstacles"}) | {"boxes", "spheres"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown scene field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        obstacles: list[Obstacle] = []
        replaces_table = "boxes" in values or "spheres" in values
        for table in ("boxes", "spheres"):
            items = values.get(table, [])
            if not isinstance(items, list):
                raise ValueError(f"{table} = {items!r}: must be a list of tables [{{...}}, ...]")
        for i, b in enumerate(values.pop("boxes", [])):
            b = _entry("boxes", i, b, ("center", "half_extents"))
            obstacles.append(Box(_vec3(f"boxes[{i}].center", b["center"]), _vec3(f"boxes[{i}].half_extents", b["half_extents"])))
        for i, s in enumerate(values.pop("spheres", [])):
            s = _entry("spheres", i, s, ("center", "radius"))
            obstacles.append(Sphere(_vec3(f"spheres[{i}].center", s["center"]), _length(f"spheres[{i}].radius", s["radius"])))
        if replaces_table:
            values["obstacles"] = tuple(obstacles)
        if "homes" in values:
            values["homes"] = _homes(values["homes"])
        for key in ("bowl", "object_low", "object_high", "bounds_low", "bounds_high"):
            if key in values:
                values[key] = _vec3(key, values[key])
        return cls(**values)


DEFAULT_SCENE = Scene()


# A trial's random streams (docs/model.md §11): its scene (`trial_rng`'s default stream), the planner
# seeds of its legs, planned before it runs, and of its replans.
STREAM_LEGS = 1
STREAM_REPLANS = 2


def trial_rng(seed: int, trial_index: int, stream: int = 0) -> np.random.Generator:
    """The random stream of one trial: depends on (seed, trial index) only (docs/model.md §11)."""
    return np.random.default_rng([int(seed), int(trial_index), int(stream)])


def leg_seed(seed: int, trial: int, leg: int) -> int:
    """The planner seed of leg `leg` of trial `trial`."""
    return int(np.random.SeedSequence([seed, trial, STREAM_LEGS, leg]).generate_state(1)[0])


def replan_seed(seed: int, trial: int, index: int) -> int:
    """The planner seed of the `index`-th replan trial `trial` asks for."""
    return int(np.random.SeedSequence([seed, trial, STREAM_REPLANS, index]).generate_state(1)[0])


def sample_objects(scene: Scene, n: int, rng: np.random.Generator, max_tries: int = 100_000) -> np.ndarray:
    """Objects uniform in the scene's object box, pairwise >= object_spacing apart.

    Returns (n, 3) positions, m. Rejection sampling, one candidate at a time.
    """
    lo, hi = np.asarray(scene.object_low), np.asarray(scene.object_high)
    pts: list[np.ndarray] = []
    for _ in range(max_tries):
        if len(pts) == n:
            break
        c = rng.uniform(lo, hi)
        if scene.inside_obstacle(c):
            continue
        if all(np.linalg.norm(c - q) >= scene.object_spacing for q in pts):
            pts.append(c)
    if len(pts) < n:
        raise ValueError(
            f"n_objects = {n}: could not place that many objects {scene.object_spacing} m apart "
            f"in the object box of scene {scene.name!r} (outside its obstacles): {len(pts)} placed "
            f"in {max_tries} tries"
        )
    return np.stack(pts)


PLACEMENT_PROBE = 8  # trials whose objects are placed before a run starts


def check_placeable(scene: Scene, n: int, seed: int, n_trials: int) -> None:
    """Place the objects of the first `PLACEMENT_PROBE` trials (of `n_trials`) before a run
    computes anything: a scene whose object box cannot hold `n` objects raises a ValueError
    naming n_objects. Two cases are told at once: an object box inside one box obstacle, and
    one whose diagonal is shorter than the spacing (it holds one object); the rest are
    `sample_objects`' (it gives up after its tries)."""
    lo, hi = np.asarray(scene.object_low), np.asarray(scene.object_high)
    where = f"n_objects = {n}: the object box [{scene.object_low!r}, {scene.object_high!r}] of scene {scene.name!r}"
    for i, box in enumerate(scene.boxes):
        c, e = np.asarray(box.center), np.asarray(box.half_extents)
        if np.all(lo > c - e) and np.all(hi < c + e):
            raise ValueError(f"{where} lies inside boxes[{i}]: no object can be placed")
    if n > 1 and np.linalg.norm(hi - lo) < scene.object_spacing:
        raise ValueError(f"{where} holds one object {scene.object_spacing} m from any other, not {n}")
    for i in range(min(int(n_trials), PLACEMENT_PROBE)):
        sample_objects(scene, n, trial_rng(seed, i))
