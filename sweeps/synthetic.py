"""A synthetic stand-in for `bivo_jax.api.run_cell`: plausible rows, no simulation.

For tests and for trying the sweep and report machinery without a simulator.
Rows have the columns of `bivo_jax.results.to_dataframe` plus `scenario` (and
`category` for the double intersection, and the volumetric and arms columns of MJX arms
where the spec has an `[arms]` table: docs/arms.md). They are deterministic per (spec,
trial index), whatever the range is split into, and trials of one
(seed, scenario) share a base time across models, so that paired comparisons
have something to pair. The effects are invented (roughly the thesis' shape);
never report them as results.
"""

from __future__ import annotations

import os
import time
import zlib

import numpy as np
import pandas as pd

from bivo_jax import status as st
from bivo_jax.arms_config import ArmsConfig
from bivo_jax.params import Params
from bivo_jax.results import to_dataframe

CATEGORIES = ("Successive", "Resolved", "Single", "None")
_TIME = {"pick_and_place": 10.0, "double_intersection": 5.7, "common_goal": 4.0, "deadlock": 3.2}
_MODEL_TIME = {"vo": 1.0, "independent": 0.88, "hcsm": 1.13, "sequential": 1.8}
_MODEL_COLLISIONS = {"vo": 0.0, "independent": 3.2, "hcsm": 0.95, "sequential": 0.0}
_VF_TIME = {"step": 1.3, "quadratic": 1.06, "natlog": 1.0}


def _code(text: str) -> int:
    return zlib.crc32(text.encode())


def synthetic_run_cell(spec: dict, *, trial_range: tuple[int, int], progress: bool = False,
                       delay_s: float = 0.0, crash_once: str | os.PathLike | None = None) -> pd.DataFrame:
    """Rows for trials [lo, hi) of `spec` (same contract as `bivo_jax.api.run_cell`).

    delay_s: sleep this long per call (to test interruption). crash_once: a file path; the
    first call that creates it ends its process at once (`os._exit`), as a dying worker would,
    and the calls after it find it and go on (to test retries).
    """
    if crash_once is not None:
        try:
            os.close(os.open(crash_once, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            pass
        else:
            os._exit(1)
    if delay_s:
        time.sleep(delay_s)
    lo, hi = trial_range
    params = Params.from_mapping(spec.get("params", {}))
    model, scenario, seed = spec["model"], spec["scenario"], int(spec["seed"])
    trials = np.arange(lo, hi)
    n = len(trials)
    cols = {k: np.zeros(n, dtype=np.int64) for k in (
        "end_tick", "velocity_adjustments", "adjustment_updates", "emergency_stops", "path_recalculations",
        "unresolved_deadlocks", "collisions_arm_arm", "collisions_arm_env")}
    status = np.full(n, st.OK)
    min_sep = np.zeros(n)
    category = []
    detected = np.zeros(n, dtype=np.int64)
    for i, trial in enumerate(trials):
        base = np.random.default_rng([seed, int(trial), _code(scenario)])
        noise = np.random.default_rng([seed, int(trial), _code(scenario), _code(model),
                                       _code(params.velocity_function), _code(params.reset_point),
                                       params.n_objects, int(round(params.collision_distance * 1e4))])
        t = _TIME.get(scenario, 5.0) * (params.n_objects / 6 if scenario == "pick_and_place" else 1.0)
        t *= _MODEL_TIME.get(model, 1.0) * (1 + 0.06 * base.standard_normal())
        if model == "vo":
            t *= _VF_TIME[params.velocity_function] * (1.2 if params.reset_point == "last" else 1.0)
        deadlock_p = {"vo": 0.15 * (3.0 if params.reset_point == "last" else 1.0)}.get(model, 0.0)
        if scenario == "deadlock":
            deadlock_p = 0.2
        unresolved = noise.random() < deadlock_p
        coll = noise.poisson(_MODEL_COLLISIONS.get(model, 0.0) * params.collision_distance / 0.02
                             * (params.n_objects / 6 if scenario == "pick_and_place" else 1.0))
        cols["end_tick"][i] = int(round(t * (0.5 if unresolved else 1.0) / params.tau))
        cols["velocity_adjustments"][i] = noise.poisson(2.8) if model == "vo" else 0
        cols["adjustment_updates"][i] = cols["velocity_adjustments"][i] + (noise.poisson(1.0) if model == "vo" else 0)
        cols["emergency_stops"][i] = noise.poisson(0.4) if model == "vo" else 0
        cols["path_recalculations"][i] = noise.poisson(0.3) if model == "vo" else 0
        cols["unresolved_deadlocks"][i] = int(unresolved)
        cols["collisions_arm_arm"][i] = coll
        status[i] = st.UNRESOLVED_DEADLOCK if unresolved else st.OK
        min_sep[i] = 0.005 + 0.03 * base.random()
        category.append(CATEGORIES[int(noise.integers(0, 4))])
        detected[i] = noise.poisson(1.15)
    extra = {"scenario": scenario}
    if "arms" in spec:  # MJX arms: shafts collide where tips do and more; capsule prediction fewer, slower
        arms = ArmsConfig.from_mapping(spec["arms"])
        capsule = arms.prediction == "capsule"
        shafts = [np.random.default_rng([seed, int(trial), _code(scenario), _code(model), _code(arms.prediction)])
                  for trial in trials]
        extra.update(arms.columns())
        extra["shaft_collisions"] = np.array([r.poisson(0.2 if capsule else 0.8) for r in shafts]) + (
            0 if capsule else cols["collisions_arm_arm"])
        extra["shaft_env_collisions"] = np.array([r.poisson(0.1) for r in shafts])
        extra["min_shaft_separation_m"] = min_sep - 0.012 + (0.01 if capsule else 0.0)
        extra["unreachable_samples"] = np.zeros(n, dtype=np.int64)
        if capsule:
            cols["end_tick"] = np.round(cols["end_tick"] * 1.15).astype(np.int64)
    final = {"status": status, "min_separation_m": min_sep, "planning_time_s": np.full(n, 0.01), **cols}
    if scenario == "double_intersection":
        extra["category"] = np.array(category, dtype=object)
        extra["collisions_detected"] = detected
    scene = "pick_and_place" if scenario in ("pick_and_place", "common_goal", "deadlock") else scenario
    return to_dataframe(final, params, seed=seed, trial_index=trials, scene=scene, model=model, extra=extra)
