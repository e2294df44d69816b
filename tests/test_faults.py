"""Random configs (hypothesis), one progress bar, and a sweep killed at random points.

(The bar's compiling and simulating phases are tested in test_sim.py, where the program
is compiled already.)

`BIVO_FAULT_KILLS` (default 3) sets how many times the sweep is killed;
`BIVO_PROPERTY_EXAMPLES` (default 40) how many random configs each property draws.
"""

from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from bivo_jax.config import load_config
from sweeps import runner
from sweeps.synthetic import synthetic_run_cell

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("BIVO_PROPERTY_EXAMPLES", "40"))
KILLS = int(os.environ.get("BIVO_FAULT_KILLS", "3"))
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# ---- random configs --------------------------------------------------------------------------------

finite = hs.floats(-0.2, 0.2, allow_nan=False)
point = hs.tuples(finite, finite, hs.floats(0.05, 0.35)).map(list)
not_a_number = hs.one_of(hs.text(max_size=3), hs.booleans(), hs.none().map(lambda _: [1, 2]), hs.just({}))
non_finite = hs.sampled_from([math.nan, math.inf, -math.inf])
malformed_point = hs.one_of(
    not_a_number,
    hs.lists(finite, min_size=0, max_size=5).filter(lambda v: len(v) != 3),
    hs.tuples(finite, finite, non_finite).map(list),
)
bad_point = hs.one_of(malformed_point, hs.tuples(hs.floats(1.0, 100.0), finite, finite).map(list))  # or outside

BAD_SCENE_VALUES = {
    "name": hs.one_of(hs.integers(), hs.floats(), hs.just(""), hs.lists(hs.integers(), max_size=2)),
    "homes": hs.one_of(not_a_number, hs.integers(), bad_point.map(lambda p: [p, [0.0, -0.1, 0.2]]),
                       point.map(lambda p: [p, p])),
    "bowl": bad_point,
    "object_low": bad_point,
    "object_high": bad_point,
    "object_spacing": hs.one_of(not_a_number, non_finite, hs.floats(-10, -1e-9)),
    "boxes": hs.one_of(
        not_a_number,
        hs.just([{"center": [0.0, 0.0, 0.0]}]),
        hs.tuples(finite, finite, finite).map(lambda e: [{"center": [0.0, 0.0, 0.0], "half_extents": [e[0], -abs(e[1]) - 1e-3, e[2]]}]),
        malformed_point.map(lambda c: [{"center": c, "half_extents": [0.1, 0.1, 0.01]}]),  # (outside is fine)
    ),
    "spheres": hs.one_of(
        not_a_number,
        hs.just([{"radius": 0.02}]),
        hs.one_of(non_finite, hs.floats(-1.0, 0.0), not_a_number).map(
            lambda r: [{"center": [0.1, 0.0, 0.3], "radius": r}]),
    ),
    "bounds_high": hs.one_of(not_a_number, hs.tuples(finite, finite, non_finite).map(list)),
}

BAD_PARAM_VALUES = {
    "v0": hs.one_of(hs.floats(max_value=0.0), non_finite, not_a_number),
    "tau": hs.one_of(hs.floats(max_value=0.0), hs.floats(0.2, 10.0), not_a_number),
    "velocity_function": hs.text(max_size=5),
    "reset_point": hs.one_of(hs.integers(), hs.just("middle")),
    "max_replans": hs.one_of(hs.integers(max_value=0), hs.integers(101, 10**6), hs.floats(1.5, 2.5)),
    "n_objects": hs.one_of(hs.integers(max_value=0), hs.integers(21, 10**6), not_a_number),
    "collision_distance": hs.one_of(hs.floats(max_value=-1e-9), non_finite, not_a_number),
}


@PROPERTY
@given(field=hs.sampled_from(sorted(BAD_SCENE_VALUES)), data=hs.data())
def test_random_bad_scene_is_refused_naming_the_field(field, data):
    value = data.draw(BAD_SCENE_VALUES[field], label=field)
    with pytest.raises(ValueError) as info:
        load_config(scene={field: value}, run={"n_trials": 1})
    assert field in str(info.value) and str(info.value).startswith("overrides: [")


@PROPERTY
@given(field=hs.sampled_from(sorted(BAD_PARAM_VALUES)), data=hs.data())
def test_random_bad_params_are_refused_naming_the_field(field, data):
    value = data.draw(BAD_PARAM_VALUES[field], label=field)
    with pytest.raises(ValueError) as info:
        load_config(params={field: value})
    assert field in str(info.value)


@hs.composite
def valid_scenes(draw):
    """The default table scene with homes, bowl, object box and extra obstacles moved about."""
    homes = [[draw(hs.floats(-0.05, 0.05)), draw(hs.floats(0.05, 0.2)), draw(hs.floats(0.12, 0.3))],
             [draw(hs.floats(-0.05, 0.05)), draw(hs.floats(-0.2, -0.05)), draw(hs.floats(0.12, 0.3))]]
    low = [draw(hs.floats(-0.1, 0.0)), draw(hs.floats(-0.2, -0.05)), 0.033]
    high = [low[0] + draw(hs.floats(0.08, 0.15)), low[1] + draw(hs.floats(0.15, 0.3)), 0.033]
    scene = {"homes": homes, "bowl": [draw(hs.floats(-0.2, -0.1)), draw(hs.floats(-0.05, 0.05)), 0.08],
             "object_low": low, "object_high": high, "object_spacing": draw(hs.floats(0.0, 0.04))}
    if draw(hs.booleans()):  # the table, and a sphere high up where no home is
        scene["boxes"] = [{"center": [0.0, 0.0, 0.0], "half_extents": [0.199, 0.278, 0.015]}]
        scene["spheres"] = [{"center": [draw(hs.floats(0.1, 0.2)), 0.0, 0.35], "radius": draw(hs.floats(0.01, 0.04))}]
    return scene


@PROPERTY
@given(scene=valid_scenes(), n_objects=hs.integers(1, 4))
def test_random_valid_scene_loads(scene, n_objects):
    config = load_config(scene=scene, params={"n_objects": n_objects}, run={"n_trials": 2})
    assert np.allclose(config.scene.homes, scene["homes"]) and config.params.n_objects == n_objects


@settings(max_examples=3, deadline=None, derandomize=True)
@given(scene=valid_scenes())
def test_a_few_random_valid_scenes_run_a_trial(scene):
    """Planned with OMPL, simulated by the NumPy oracle: every trial ends with a final status."""
    from bivo_jax import status as st
    from bivo_jax.api import build_pick_and_place
    from bivo_jax.oracle import simulate_trial

    config = load_config(scene=scene, params={"n_objects": 1}, run={"n_trials": 1})
    (task,) = build_pick_and_place(config.scene, config.params, seed=0, trials=[0], workers=1)
    result = simulate_trial(task, config.params)
    assert st.STATUS_NAMES[result.status] in st.FINAL_STATUSES
    assert 0 < result.end_tick <= config.params.max_ticks


# ---- one progress bar, its phases ------------------------------------------------------------------------


def test_one_bar_for_every_batch_of_a_run(monkeypatch):
    from bivo_jax import api
    from bivo_jax.config import RunConfig
    from bivo_jax.progress import Progress

    seen = []

    def fake_cell(spec, *, trial_range, progress, **kw):
        seen.append(progress)
        progress.advance(trial_range[1] - trial_range[0])
        return pd.DataFrame({"trial": np.arange(*trial_range)})

    monkeypatch.setattr(api, "run_cell", fake_cell)
    api.run_pick_and_place(RunConfig(n_trials=10, batch_size=4), progress=True)
    assert len(seen) == 3 and all(p is seen[0] for p in seen) and isinstance(seen[0], Progress)
    assert (seen[0].bar.total, seen[0].bar.n) == (10, 10)


# ---- a sweep killed at random points --------------------------------------------------------------------

KILLED = textwrap.dedent(
    """
    import sys
    import time
    from bivo_jax.scene import Box
    from planners import plan_batch
    from sweeps.runner import run_sweep, sweep_from_mapping
    from sweeps.synthetic import synthetic_run_cell
    WALL = (Box((0.0, 0.0, 0.1), (0.02, 0.2, 0.1)),)

    def run_cell(spec, *, trial_range, progress=False):  # plans in a pool of two, as run_cell does
        plan_batch([((-0.1, 0.0, 0.1), (0.1, 0.0, 0.1), WALL, ((-0.3, -0.3, 0.0), (0.3, 0.3, 0.4)), s)
                    for s in range(*trial_range)], workers=2, progress=False)
        time.sleep(0.5)  # a part takes a while, as a real one does: 8 parts outlast every kill's deadline
        return synthetic_run_cell(spec, trial_range=trial_range)

    doc = {"sweep": {"name": "k", "trials": 8, "chunk": 2, "out": sys.argv[1]}, "grid": {"model": ["vo", "hcsm"]}}
    run_sweep(sweep_from_mapping(doc, check_names=False), run_cell=run_cell, progress=False)
    """
)


def descendants(pid: int) -> set[int]:
    from test_robustness import children

    found, todo = set(), [pid]
    while todo:
        kids = children(todo.pop())
        found |= kids
        todo += list(kids)
    return found


def test_sweep_killed_at_random_points_resumes_to_the_uninterrupted_rows(tmp_path):
    from test_robustness import alive, wait_until

    doc = {"sweep": {"name": "k", "trials": 8, "chunk": 2}, "grid": {"model": ["vo", "hcsm"]}}
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    rng = random.Random(38)
    finished_early = 0
    for _ in range(KILLS):
        proc = subprocess.Popen([sys.executable, "-c", KILLED, str(killed)], cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        seen: set[int] = set()
        deadline = time.monotonic() + rng.uniform(1.0, 4.0)
        while time.monotonic() < deadline and proc.poll() is None:
            seen |= descendants(proc.pid)
            time.sleep(0.05)
        if proc.poll() is None:
            seen |= descendants(proc.pid)
            proc.send_signal(signal.SIGKILL)
        else:
            finished_early += 1
        proc.wait()
        wait_until(lambda: not any(alive(p) for p in seen), 60, f"processes {seen} outlived the killed sweep")
    config = runner.sweep_from_mapping(doc, out=killed, check_names=False)
    runner.run_sweep(config, run_cell=synthetic_run_cell, progress=False)
    runner.run_sweep(runner.sweep_from_mapping(doc, out=clean, check_names=False), run_cell=synthetic_run_cell,
                     progress=False)
    resumed = runner.load_results(killed).sort_values(["cell_id", "trial"]).reset_index(drop=True)
    uninterrupted = runner.load_results(clean).sort_values(["cell_id", "trial"]).reset_index(drop=True)
    assert len(resumed) == 16 and not resumed.duplicated(["cell_id", "trial"]).any()
    pd.testing.assert_frame_equal(resumed, uninterrupted)
    assert finished_early < KILLS  # at least one kill landed mid-sweep


# ---- the soak's checks --------------------------------------------------------------------------------


def test_soak_draws_a_registered_velocity_function_and_reset_point_per_chunk():
    from bivo_jax.core.registry import VELOCITY_FUNCTIONS
    from bivo_jax.params import RESET_POINTS
    from sweeps.soak import chunk_draws

    draws = chunk_draws(0, 40)
    assert draws == chunk_draws(0, 40) and len({d["seed"] for d in draws}) == 40
    assert {d["velocity_function"] for d in draws} == set(VELOCITY_FUNCTIONS)
    assert {d["reset_point"] for d in draws} == set(RESET_POINTS)


def test_soak_checks_flag_each_kind_of_bad_row(tmp_path, capsys):
    from bivo_jax.scenarios import SCENARIOS
    from sweeps import soak

    cells = soak.soak_cells()
    assert {s for s, _ in cells} == set(SCENARIOS) and ("pick_and_place", "sequential") in cells
    assert all(m in soak.MODELS_EVERYWHERE for s, m in cells if s != "pick_and_place")
    rows = pd.concat([synthetic_run_cell({"model": m, "scenario": "pick_and_place", "seed": 0, "params": {}},
                                         trial_range=(0, 4)) for m in ("vo", "hcsm")], ignore_index=True)
    rows["scenario"] = "pick_and_place"
    assert not soak.check_rows(rows).to_numpy().any()
    rows.loc[0, "status"] = "running"
    rows.loc[1, "completion_time_s"] = rows.loc[1, "max_time"] + 1
    rows.loc[2, "min_separation_m"] = math.nan
    rows.loc[3, "collisions_arm_arm"] = 1  # a vo row
    rows.loc[4, "collisions_arm_arm"] = 1  # an hcsm row: no check
    failed = soak.check_rows(rows)
    assert [failed.index[failed[c]].tolist() for c in soak.CHECKS] == [[0], [1], [2], [3]]
    summary = soak.summarize_soak(rows).set_index("model")
    assert summary.loc["vo", list(soak.CHECKS)].tolist() == [1, 1, 1, 1] and summary.loc["hcsm", "trials"] == 4
    (tmp_path / "taken").write_text("")
    assert soak.main(["--trials", "0", "--out", str(tmp_path / "o")]) == 2
    assert soak.main(["--out", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("error: --trials: trials = 0") and err[1].startswith("error: --out: out = ")


def test_soak_writes_each_chunk_and_a_rerun_reads_them_instead_of_computing(tmp_path):
    from sweeps import soak

    calls = []

    def run(spec, *, trial_range, progress=False):
        calls.append((spec["scenario"], spec["model"], trial_range))
        df = synthetic_run_cell(spec, trial_range=trial_range)
        return df.assign(scenario=spec["scenario"])

    first = soak.run_soak(5, 2, 0, None, False, tmp_path, run=run)
    n_cells = len(soak.soak_cells())
    assert len(calls) == 3 * n_cells and len(first) == 5 * n_cells
    assert len(list((tmp_path / "parts").rglob("part-*.parquet"))) == 3 * n_cells
    victim = sorted((tmp_path / "parts").rglob("part-2-4.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[:100])  # a truncated chunk is computed again
    calls.clear()
    again = soak.run_soak(5, 2, 0, None, False, tmp_path, run=run)
    assert len(calls) == 1 and calls[0][2] == (2, 4)
    pd.testing.assert_frame_equal(again, first)
