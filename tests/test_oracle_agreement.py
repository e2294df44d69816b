"""The JAX simulator against the NumPy oracle, trial by trial.

For each of the 6 combinations of velocity function and reset point, 200
randomized pick-and-place trials (half with 2 objects, the thesis' text, half
with 6, the reference code's count) run through both, with real OMPL deadlock
replans. At the CPU's default precision (float64) at least 99% must agree
exactly (status, every counter, completion tick). In float32 (the GPU default),
run with quiet ticks fast-forwarded (`SimConfig.max_skip`), at least 90% must. Every trial
that differs must be explained: its trajectories first diverge within a few
thousand ticks after a comparison that the oracle logged as within float32
rounding of its threshold.

Why float32 differs more: a slowed arm comes to rest at its collision point,
the first tick within δc, so the re-predictions that follow compare separations
within a tick's travel of δc, many times per trial; float32 resolves 5 cm to ~4
nm.
"""

import multiprocessing as mp
import os

import numpy as np
import pytest
from simkit import first_divergence

from bivo_jax.api import HostReplanner, build_pick_and_place
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import simulate
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.batch import FAST_FORWARD, SimConfig
from bivo_jax.tasks import stack_tasks

FIELDS = ("status", "end_tick", "velocity_adjustments", "adjustment_updates", "emergency_stops",
          "path_recalculations", "unresolved_deadlocks", "collisions_arm_arm", "collisions_arm_env", "predictions",
          "collisions_detected")
COMBOS = [(vf, rp) for vf in ("step", "quadratic", "natlog") for rp in ("first", "last")]
TRIALS = 200
OVERLAP_KEY = ("natlog", "first", 6)  # also run with replans planned in the background
WINDOW = 4000  # ticks: the longest horizon over which one prediction's outcome acts


def planner():
    from planners import PlannerSettings

    # The comparison is about the simulators; a quick planner keeps the replans cheap.
    return PlannerSettings(planner="RRTConnect", max_iterations=2000)


def _tasks(n_objects):
    p = Params(n_objects=n_objects)
    return build_pick_and_place(DEFAULT_SCENE, p, seed=11, trials=range(TRIALS // 2), planner=planner(), workers=1)


def _oracle_rows(args):
    vf, rp, n_objects, idx, cache_dir = args
    from planners import PlanCache

    p = Params(velocity_function=vf, reset_point=rp, n_objects=n_objects)
    tasks = _tasks(n_objects)
    rep = HostReplanner(DEFAULT_SCENE, p, 11, planner(), PlanCache(cache_dir))
    out = []
    for i in idx:
        r = simulate_trial(tasks[i], p, rep, trial=i)
        out.append(([getattr(r, f) for f in FIELDS], r.near_boundary))
    return out


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("plans"))


@pytest.fixture(scope="module")
def results(cache_dir):
    """(jax rows, oracle rows, near-boundary logs) for every combination and object count."""
    from planners import PlanCache

    tasks = {n: _tasks(n) for n in (2, 6)}
    jobs = [(vf, rp, n, list(range(k, TRIALS // 2, 2)), cache_dir) for vf, rp in COMBOS for n in (2, 6) for k in (0, 1)]
    with mp.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        oracle_parts = pool.map(_oracle_rows, jobs)
    out = {}
    for (vf, rp, n, idx, _), part in zip(jobs, oracle_parts):
        p = Params(velocity_function=vf, reset_point=rp, n_objects=n)
        key = (vf, rp, n)
        if key not in out:
            out[key] = {"oracle": {}, "near": {}}
            for precision in ("float64", "float32"):
                rep = HostReplanner(DEFAULT_SCENE, p, 11, planner(), PlanCache(cache_dir))
                # float32 with quiet ticks fast-forwarded; float64 tick by tick (the default)
                cfg = SimConfig(max_skip=FAST_FORWARD if precision == "float32" else 1)
                fin = simulate(stack_tasks(tasks[n], 32), p, obstacles=DEFAULT_SCENE.obstacles, replanner=rep,
                               precision=precision, cfg=cfg)
                out[key][precision] = np.stack([fin[f] for f in FIELDS], axis=1)
            if key == OVERLAP_KEY:
                # the same run with the replans planned in 2 worker processes during the device calls
                rep = HostReplanner(DEFAULT_SCENE, p, 11, planner(), PlanCache(cache_dir), workers=2)
                try:
                    fin = simulate(stack_tasks(tasks[n], 32), p, obstacles=DEFAULT_SCENE.obstacles, replanner=rep,
                                   precision="float64")
                finally:
                    rep.close()
                out[key]["overlapped"] = np.stack([fin[f] for f in FIELDS], axis=1)
                out[key]["overlapped_calls"] = rep.calls
        for i, (row, near) in zip(idx, part):
            out[key]["oracle"][i] = row
            out[key]["near"][i] = near
    return out, tasks


@pytest.mark.parametrize("precision,share", [("float64", 0.99), ("float32", 0.90)])
@pytest.mark.parametrize("vf,rp", COMBOS)
def test_jax_matches_oracle_trial_by_trial(results, vf, rp, precision, share, cache_dir):
    from planners import PlanCache

    out, tasks = results
    differing = []
    total = 0
    for n in (2, 6):
        r = out[(vf, rp, n)]
        for i in range(TRIALS // 2):
            total += 1
            if list(r[precision][i]) != list(r["oracle"][i]):
                differing.append((n, i))
    assert total == TRIALS
    assert len(differing) <= (1 - share) * total, f"{len(differing)} of {total} trials differ: {differing}"
    for n, i in differing:
        p = Params(velocity_function=vf, reset_point=rp, n_objects=n)
        rep = HostReplanner(DEFAULT_SCENE, p, 11, planner(), PlanCache(cache_dir))
        t_div, o = first_divergence(tasks[n][i], p, rep, i, precision)
        near = [e for e in o.near_boundary if t_div - WINDOW <= e[0] <= t_div]
        assert near, f"trial {i} ({n} objects) diverges at tick {t_div} with no near-boundary comparison before it"


def test_the_comparison_covers_the_interesting_events(results):
    """Guard against a vacuous comparison: the trials exercise every mechanism."""
    out, _ = results
    rows = np.concatenate([v["float64"] for v in out.values()])
    col = {f: rows[:, k] for k, f in enumerate(FIELDS)}
    assert (col["velocity_adjustments"] > 0).mean() > 0.5
    assert (col["emergency_stops"] > 0).sum() > 20
    assert (col["path_recalculations"] > 0).sum() > 20
    assert (col["status"] == 1).sum() > 0.5 * len(rows)


def test_background_replans_give_the_same_rows(results):
    """Replans planned by OMPL in 2 worker processes while the next device call runs
    (`HostReplanner.overlaps`) give every trial the row of replans planned in the main
    process while the device waits."""
    out, _ = results
    r = out[OVERLAP_KEY]
    assert r["overlapped_calls"] > 20  # the background planner did answer many replans
    np.testing.assert_array_equal(r["overlapped"], r["float64"])
