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

from .replan import ReplanRequest
from .params import Params
from .planning import plan_legs, planning_time, tally
from .progress import Progress
from .scene import DEFAULT_SCENE as DEFAULT_SCENE_, Scene, replan_seed, sample_objects, trial_rng
from .tasks import PICK_AND_PLACE, TrialTask, pick_and_place_endpoints, stack_tasks

# Requests are quantised before planning so that the float32 simulator and the
# float64 oracle, whose arm positions differ in the 8th digit, ask the planner
# the same question and get the same path (and so that the cache can hit).
REQUEST_GRID = 1e-4  # m
# the volumetric arm model's metric columns (`core.mjx_arms`), in row order (the tip lags: actuated arms only)
VOLUMETRIC_COLUMNS = ("shaft_collisions", "shaft_env_collisions", "min_shaft_separation_m", "unreachable_samples",
                      "tip_lag_max_m", "tip_lag_mean_m")


def _quantise(p) -> np.ndarray:
    return np.round(np.asarray(p, dtype=float) / REQUEST_GRID) * REQUEST_GRID


def build_pick_and_place(
    scene: Scene,
    params: Params,
    *,
    seed: int,
    trials: Sequence[int],
    planner=None,
    workers: Optional[int] = None,
    cache=None,
    progress=False,
    timings: Optional[dict] = None,
) -> list[TrialTask]:
    """Sample each trial's objects and plan all of its legs (docs/model.md §4, `plan_legs`).

    A leg that fails to plan keeps a placeholder straight segment and is marked
    not ok: the trial ends `planning_failed` if it ever takes that leg.
    `timings`, where given, gains `sample_s` and `plan_legs`' entries.
    """
    from planners import PlannerSettings

    planner = planner if planner is not None else PlannerSettings()
    homes, bowl = np.asarray(scene.homes), np.asarray(scene.bowl)
    t0 = time.perf_counter()
    objects = [sample_objects(scene, params.n_objects, trial_rng(seed, i)) for i in trials]
    ends = [pick_and_place_endpoints(homes, bowl, obj) for obj in objects]
    tally(timings, sample_s=time.perf_counter() - t0)
    n_leg = len(ends[0]) if ends else 0
    pairs = np.asarray(ends, dtype=np.float64).reshape(-1, 2, 3)
    paths, ok, wall = plan_legs(scene, planner, seed=seed, trials=np.repeat(np.asarray(trials), n_leg),
                                legs=np.tile(np.arange(n_leg), len(objects)), starts=pairs[:, 0], goals=pairs[:, 1],
                                workers=workers, cache=cache, progress=progress, timings=timings)
    return [
        TrialTask(
            mode=PICK_AND_PLACE,
            start=homes.copy(),
            legs=paths[t * n_leg:(t + 1) * n_leg],
            legs_ok=ok[t * n_leg:(t + 1) * n_leg].copy(),
            objects=obj,
            planning_time_s=planning_time(wall[t * n_leg:(t + 1) * n_leg]),
            obstacles=scene.obstacles,
        )
        for t, obj in enumerate(objects)
    ]


@dataclasses.dataclass
class HostReplanner:
    """Plans deadlock escapes and detours around DONE arms on the host (docs/model.md §6).

    Called by both simulators with a `ReplanRequest`; returns the new path
    from the arm's position to its goal, or None when every try failed.
    `plan_many` answers the requests of all trials suspended at one chunk
    boundary at once, across `workers` processes (answers do not depend on
    the worker count: each request carries its own seed).

    With several workers, `submit` / `wait` / `answer` plan in the background:
    `runner.simulate` hands over each device call's requests and runs the next
    call meanwhile (`overlaps`).

    wall_s sums the planners' own times; elapsed_s is the wall time callers
    waited for answers (with several workers, less than wall_s; the pool's
    start-up included; with overlapping, only the time spent blocked).
    """

    scene: Scene
    params: Params
    seed: int = 0
    planner: object = None
    cache: object = None
    workers: int = 1
    wall_s: float = 0.0
    elapsed_s: float = 0.0
    calls: int = 0
    per_trial_s: dict = dataclasses.field(default_factory=dict)
    _inflight: set = dataclasses.field(default_factory=set, repr=False)  # submitted, not yet answered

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

    def _plan(self, req: ReplanRequest) -> Optional[np.ndarray]:
        from planners.legs import plan_escape_job

        return self._finish(req, plan_escape_job(self._job(req)))

    def __call__(self, req: ReplanRequest) -> Optional[np.ndarray]:
        t0 = time.perf_counter()
        try:
            return self._plan(req)
        finally:
            self.elapsed_s += time.perf_counter() - t0

    def plan_many(self, reqs: Sequence[ReplanRequest]) -> list[Optional[np.ndarray]]:
        from planners.batch import pool_use
        from planners.legs import plan_escape_job

        t0 = time.perf_counter()
        try:
            if self.workers <= 1 or len(reqs) < 2:
                return [self._plan(r) for r in reqs]
            with pool_use(self.workers) as pool:
                results = pool.map(plan_escape_job, [self._job(r) for r in reqs], chunksize=1)
            return [self._finish(r, res) for r, res in zip(reqs, results)]
        finally:
            self.elapsed_s += time.perf_counter() - t0

    # Background planning (`runner.simulate` overlaps it with the next device call).

    @property
    def overlaps(self) -> bool:
        """True when requests are planned in worker processes, so `submit` returns at once."""
        return self.workers > 1

    def submit(self, reqs: Sequence[ReplanRequest]) -> list:
        """Start planning `reqs` in the workers; one future per request (see `answer`)."""
        from planners.batch import planner_pool
        from planners.legs import plan_escape_job

        t0 = time.perf_counter()
        try:
            pool = planner_pool(self.workers)
            futures = [pool.apply_async(plan_escape_job, (self._job(r),)) for r in reqs]
            self._inflight.update(futures)
            return futures
        finally:
            self.elapsed_s += time.perf_counter() - t0

    def wait(self, futures: Sequence, block: bool) -> set:
        """The futures that are done; with `block`, after all of them are."""
        t0 = time.perf_counter()
        try:
            if block:
                for f in futures:
                    f.wait()
            return {f for f in futures if f.ready()}
        finally:
            self.elapsed_s += time.perf_counter() - t0

    def answer(self, req: ReplanRequest, future) -> Optional[np.ndarray]:
        """The path for `req` from its finished future, as `__call__` would return it."""
        self._inflight.discard(future)
        return self._finish(req, future.get())

    def close(self):
        """Give up on the answers not collected yet. The workers are the process's planner pool
        (`planners.batch.planner_pool`), kept for later batches: with nothing left in flight
        there is nothing to end."""
        from planners.batch import close_pools

        if self._inflight:
            close_pools()
            self._inflight.clear()


# `bivo run`'s most trials simulated at once, unless `batch_size` says, per JAX backend (on an
# accelerator, per device the batch is split over). On the CPU an iteration's cost grows with the
# batch. On an accelerator it hardly does up to ~10^5 trials (0.76 ms an iteration at 10^5, 3.8 ms at
# 10^6: the H100's steady states, docs/benchmarks.md), and a full run takes about the same ~10^4
# iterations at every size, so batches of 4096 would leave it idle: 10^6 trials would be 245 runs of
# ~10^4 launch-bound iterations instead of 8. 131 072 trials need about 4 GB of device memory.
DEFAULT_BATCH = {"cpu": 4096, "accelerator": 131_072}


def default_batch(backend: Optional[str] = None, devices: Optional[int] = None) -> int:
    """`bivo run`'s batch size where `batch_size` is None: on `backend` (default: JAX's
    default backend), split over at most `devices` of its devices (None: all)."""
    import jax

    from .batch import backend_kind

    if backend_kind(backend) == "cpu":
        return DEFAULT_BATCH["cpu"]
    n = jax.device_count(backend)
    return DEFAULT_BATCH["accelerator"] * max(1, min(n, devices or n))


def run_pick_and_place(config, progress: bool = True, timings: Optional[dict] = None):
    """`bivo run`: plan, simulate and tabulate `config.n_trials` pick-and-place trials.

    Returns the trial table (one row per trial, docs/model.md §8). timings: as for `run_cell`,
    summed over the batches.
    """
    import pandas as pd

    from planners import PlanCache

    spec = {
        "model": "vo",
        "scenario": "pick_and_place",
        "seed": config.seed,
        "params": config.params.validate().to_dict(),
        "planner": dict(config.planner),
    }
    from .runner import batch_ranges

    cache = PlanCache()
    # batches of one size (the smaller ones padded), so that every batch runs one compiled program
    ranges, rows = batch_ranges(config.n_trials, config.batch_size or default_batch(devices=config.devices))
    bar = Progress.start(config.n_trials, "bivo run") if progress else False  # one bar for every batch
    try:
        frames = [
            run_cell(spec, trial_range=r, progress=bar, workers=config.workers, cache=cache, scene=config.scene,
                     devices=config.devices, rows=rows, chunk_ticks=config.chunk_ticks, timings=timings,
                     arms=config.arms)
            for r in ranges
        ]
    finally:
        if bar:
            bar.close()
    return pd.concat(frames, ignore_index=True)


def cell_params(spec: dict) -> Params:
    """A cell's parameters: the scenario's defaults (docs/model.md §9), then the spec's."""
    from .scenarios import SCENARIO_PARAMS, check_scenario

    scenario = check_scenario(spec.get("scenario", "pick_and_place"))
    return Params.from_mapping({**SCENARIO_PARAMS[scenario], **dict(spec.get("params", {}))})


def run_cell(spec: dict, *, trial_range: tuple[int, int], progress=False, workers: Optional[int] = None,
             cache=None, scene: Optional[Scene] = None, precision: str = "auto", devices: Optional[int] = None,
             rows: Optional[int] = None, chunk_ticks: Optional[int] = None, timings: Optional[dict] = None,
             arms=None):
    """Simulate trials [lo, hi) of one sweep cell; one row per trial (docs/model.md §8).

    spec: model ("vo", "independent", "hcsm", "sequential"), scenario
    ("pick_and_place", "double_intersection", "common_goal", "deadlock"),
    seed, params (Params fields), planner (PlannerSettings fields). Rows
    depend on (spec, trial index) only, however the range is split (docs/model.md §11).
    All models of one seed run on the same planned legs, so model differences
    are paired. rows: the simulated batch's rows (`runner.simulate`), at least hi - lo.
    chunk_ticks: the ticks a device call advances a trial at most (rounded up to whole
    loop iterations; None: the backend's). No row depends on rows or chunk_ticks.
    arms: the arm model, an `arms_config.ArmsConfig` (None: point arms); MJX arms add the
    volumetric columns (docs/arms.md); a spec's "arms" (an `[arms]` table) is the same.
    progress: True for bars of its own, or a `bivo_jax.progress.Progress` shared with the caller.
    timings: where given, gains the seconds of each stage (`tally`): building the trials
    (`build_s`, of which pick-and-place's `sample_s`, `shortcut_s`, `ompl_s`), `stack_s`,
    `simulate_s` (device calls, host serving and waiting for escapes), of which
    `replan_wait_s`, the escapes' own `replan_planner_s`, their count `replans` and
    `trials_replanned`, and `tabulate_s`.
    """
    import pandas as pd
    from planners import PlannerSettings

    from . import scenarios as sc
    from .batch import SimConfig
    from .core.coordination import MODELS
    from .results import to_dataframe
    from .runner import simulate

    unknown = sorted(set(spec) - {"model", "scenario", "seed", "params", "planner", "arms"})
    if unknown:
        raise ValueError(f"cell spec: unknown key(s) {', '.join(unknown)}")
    model = spec.get("model", "vo")
    if model not in MODELS:
        raise ValueError(f"model = {model!r}: must be one of {', '.join(MODELS)}")
    scenario = sc.check_scenario(spec.get("scenario", "pick_and_place"))
    if scenario != "pick_and_place" and model in ("hcsm", "sequential"):
        raise ValueError(f"model = {model!r}: needs objects and a bowl; scenario {scenario!r} has none")
    seed = int(spec.get("seed", 0))
    lo, hi = trial_range
    if not 0 <= lo <= hi:
        raise ValueError(f"trial_range = {trial_range!r}: must be 0 <= lo <= hi")
    p = cell_params(spec)
    planner = PlannerSettings(**dict(spec.get("planner", {})))
    world = sc.scenario_scene(scenario, scene or DEFAULT_SCENE_)
    ids = np.arange(lo, hi)
    if len(ids) == 0:
        return pd.DataFrame()
    extra = {"scenario": np.full(len(ids), scenario)}
    t0 = time.perf_counter()
    if scenario == "pick_and_place":
        tasks = build_pick_and_place(world, p, seed=seed, trials=ids, planner=planner, workers=workers, cache=cache,
                                     progress=progress, timings=timings)
    elif scenario == "double_intersection":
        tasks, initial = sc.build_double_intersection(p, seed=seed, trials=ids)
    elif scenario == "common_goal":
        tasks = sc.build_common_goal(world, p, seed=seed, trials=ids, planner=planner, workers=workers, cache=cache,
                                     progress=progress)
    else:
        tasks = sc.build_deadlock(world, p, seed=seed, trials=ids, planner=planner, workers=workers, cache=cache,
                                  progress=progress)
    import os

    t1 = time.perf_counter()
    arrs = stack_tasks(tasks)
    t2 = time.perf_counter()
    cfg = SimConfig(mode=tasks[0].mode, model=MODELS[model])
    chunk = None if chunk_ticks is None else max(1, -(-int(chunk_ticks) // cfg.motion_ticks()))
    if arms is None and "arms" in spec:  # a sweep cell's [arms] table
        from .arms_config import ArmsConfig

        arms = ArmsConfig.from_mapping(spec["arms"])
    arm_model = arms.build(p.tau) if arms is not None else None
    replanner = HostReplanner(world, p, seed, planner, cache, workers=workers or os.cpu_count() or 1)
    try:
        final = simulate(arrs, p, obstacles=world.obstacles, replanner=replanner,
                         max_waypoints=planner.max_waypoints + 2,  # + start and retreat point
                         trial_ids=ids, cfg=cfg, chunk=chunk,
                         precision=precision, progress=progress, desc=f"{model}/{scenario}", devices=devices,
                         rows=rows, arms=arm_model)
    finally:
        replanner.close()
    t3 = time.perf_counter()
    final["planning_time_s"] = np.array([t.planning_time_s + replanner.per_trial_s.get(int(i), 0.0)
                                         for t, i in zip(tasks, ids)])
    extra["predictions"] = final["predictions"]
    extra["collisions_detected"] = final["collisions_detected"]
    if arms is not None:  # the arm model's own columns (none for point arms)
        extra.update(arms.columns())
        extra.update({k: final[k] for k in VOLUMETRIC_COLUMNS if k in final})
    if scenario == "double_intersection":
        extra["category"] = sc.classify_double_intersection(final["marks_hit"], initial)
    table = to_dataframe(final, p, seed=seed, trial_index=ids, scene=world.name, model=model, extra=extra)
    tally(timings, build_s=t1 - t0, stack_s=t2 - t1, simulate_s=t3 - t2, replan_wait_s=replanner.elapsed_s,
          replan_planner_s=replanner.wall_s, replans=replanner.calls, trials_replanned=len(replanner.per_trial_s),
          tabulate_s=time.perf_counter() - t3)
    return table
