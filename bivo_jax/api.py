"""End-to-end jobs: sample scenes, plan on the host, simulate on the device, tabulate.

`run_pick_and_place` is what `bivo run` calls. `build_pick_and_place` and
`HostReplanner` are the host-side halves, usable on their own (the oracle
tests feed the same planned trials and the same replanner to both
simulators).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional, Sequence

import numpy as np

from .oracle import ReplanRequest
from .params import Params
from .scene import Scene, sample_objects, trial_rng
from .tasks import PICK_AND_PLACE, TrialTask, pick_and_place_endpoints, stack_tasks

# Requests are quantised before planning so that the float32 simulator and the
# float64 oracle, whose arm positions differ in the 8th digit, ask the planner
# the same question and get the same path (and so that the cache can hit).
REQUEST_GRID = 1e-4  # m

# Planner seed streams: legs planned up front, and replans (SPEC §11).
STREAM_LEGS = 1
STREAM_REPLANS = 2


def _quantise(p) -> np.ndarray:
    return np.round(np.asarray(p, dtype=float) / REQUEST_GRID) * REQUEST_GRID


def leg_seed(seed: int, trial: int, leg: int) -> int:
    return int(np.random.SeedSequence([seed, trial, STREAM_LEGS, leg]).generate_state(1)[0])


def replan_seed(seed: int, trial: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, trial, STREAM_REPLANS, index]).generate_state(1)[0])


def build_pick_and_place(
    scene: Scene,
    params: Params,
    *,
    seed: int,
    trials: Sequence[int],
    planner=None,
    workers: Optional[int] = None,
    cache=None,
    progress: bool = False,
) -> list[TrialTask]:
    """Sample each trial's objects and plan all of its legs (SPEC §4).

    A leg that fails to plan keeps a placeholder straight segment and is marked
    not ok: the trial ends `planning_failed` if it ever takes that leg.
    """
    from planners import PlannerSettings, plan_batch

    planner = planner if planner is not None else PlannerSettings()
    homes, bowl = np.asarray(scene.homes), np.asarray(scene.bowl)
    objects, requests = [], []
    for i in trials:
        obj = sample_objects(scene, params.n_objects, trial_rng(seed, i))
        objects.append(obj)
        for leg, (a, b) in enumerate(pick_and_place_endpoints(homes, bowl, obj)):
            requests.append((a, b, scene.obstacles, (scene.bounds_low, scene.bounds_high), leg_seed(seed, i, leg)))
    results = plan_batch(requests, planner, workers=workers, cache=cache, progress=progress)
    n_leg = len(requests) // max(1, len(objects))
    tasks = []
    for t, obj in enumerate(objects):
        legs, ok, wall = [], [], 0.0
        for leg in range(n_leg):
            r = results[t * n_leg + leg]
            a, b = requests[t * n_leg + leg][:2]
            legs.append(r.path if r.ok else np.stack([a, b]))
            ok.append(r.ok)
            wall += r.wall_s
        tasks.append(
            TrialTask(
                mode=PICK_AND_PLACE,
                start=homes.copy(),
                legs=legs,
                legs_ok=np.asarray(ok),
                objects=obj,
                planning_time_s=wall,
                obstacles=scene.obstacles,
            )
        )
    return tasks


@dataclasses.dataclass
class HostReplanner:
    """Plans deadlock escapes and detours around DONE arms on the host (SPEC §6).

    Called by both simulators with a `ReplanRequest`; returns the new path
    from the arm's position to its goal, or None when every try failed.
    `plan_many` answers the requests of all trials suspended at one chunk
    boundary at once, across `workers` processes (answers do not depend on
    the worker count: each request carries its own seed).
    """

    scene: Scene
    params: Params
    seed: int = 0
    planner: object = None
    cache: object = None
    workers: int = 1
    wall_s: float = 0.0
    calls: int = 0
    per_trial_s: dict = dataclasses.field(default_factory=dict)
    _pool: object = dataclasses.field(default=None, repr=False)

    def _job(self, req: ReplanRequest) -> dict:
        from planners import PlannerSettings

        return dict(
            start=_quantise(req.start),
            goal=_quantise(req.goal),
            avoid_point=_quantise(req.center),
            temp_shape=req.shape,
            half_extent=float(req.size),
            escape=req.escape,
            obstacles=tuple(self.scene.obstacles),
            bounds_low=self.scene.bounds_low,
            bounds_high=self.scene.bounds_high,
            settings=self.planner if self.planner is not None else PlannerSettings(),
            seed=replan_seed(self.seed, req.trial, req.seed_index),
            max_replans=self.params.max_replans,
            cache=self.cache,
        )

    def _finish(self, req: ReplanRequest, result) -> Optional[np.ndarray]:
        self.calls += 1
        self.wall_s += result.wall_s
        self.per_trial_s[req.trial] = self.per_trial_s.get(req.trial, 0.0) + result.wall_s
        if not result.ok:
            return None
        path = np.array(result.path, dtype=float)
        path[0] = req.start  # the arm starts where it is and ends at its own goal,
        path[-1] = req.goal  # not at the quantised points
        return path

    def __call__(self, req: ReplanRequest) -> Optional[np.ndarray]:
        from planners.legs import plan_escape_job

        return self._finish(req, plan_escape_job(self._job(req)))

    def plan_many(self, reqs: Sequence[ReplanRequest]) -> list[Optional[np.ndarray]]:
        from planners.legs import plan_escape_job

        if self.workers <= 1 or len(reqs) < 2:
            return [self(r) for r in reqs]
        if self._pool is None:
            import concurrent.futures
            import multiprocessing

            self._pool = concurrent.futures.ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))
        results = list(self._pool.map(plan_escape_job, [self._job(r) for r in reqs]))
        return [self._finish(r, res) for r, res in zip(reqs, results)]

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def run_pick_and_place(config, progress: bool = True):
    """`bivo run`: plan, simulate and tabulate `config.n_trials` pick-and-place trials.

    Returns the trial table (one row per trial, SPEC §8).
    """
    import pandas as pd

    from planners import PlanCache

    from .results import to_dataframe
    from .runner import simulate

    params, scene = config.params.validate(), config.scene
    planner = config.planner_settings()
    cache = PlanCache() if getattr(config, "cache", True) else None
    batch = config.batch_size or 4096
    frames = []
    trials = np.arange(config.n_trials)
    for lo in range(0, config.n_trials, batch):
        ids = trials[lo : lo + batch]
        t0 = time.perf_counter()
        tasks = build_pick_and_place(scene, params, seed=config.seed, trials=ids, planner=planner,
                                     workers=config.workers, cache=cache, progress=progress)
        replanner = HostReplanner(scene, params, config.seed, planner, cache)
        final = simulate(stack_tasks(tasks, planner.max_waypoints), params, obstacles=scene.obstacles,
                         replanner=replanner, trial_ids=ids, chunk=config.chunk_ticks or 4096, progress=progress)
        final["planning_time_s"] = np.array([t.planning_time_s for t in tasks])
        frames.append(to_dataframe(final, params, seed=config.seed, trial_index=ids, scene=scene.name, model="vo",
                                   extra={"predictions": final["predictions"]}))
    return pd.concat(frames, ignore_index=True)
