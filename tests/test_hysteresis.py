"""Hysteresis in the slow-arm choice (`slow_hysteresis`, docs/model.md §6.1): a hand-solved
flip-flop scene, event by event on the JAX simulator (its trace) and the NumPy oracle, and
the two simulators trial by trial on randomized pick-and-place trials with it on.

The agreement test runs `BIVO_HYSTERESIS_TRIALS` trials, split evenly over the six velocity
function and reset point combinations: 36 by default (the oracle takes about a second for a
trial of the step or quadratic function); the 1000-trial check is
`BIVO_HYSTERESIS_TRIALS=1002 python -m pytest -q tests/test_hysteresis.py`.
"""

import math
import multiprocessing as mp
import os

import numpy as np
import pandas as pd
import pytest
from simkit import first_divergence
from test_oracle_agreement import FIELDS, WINDOW, planner

from bivo_jax import cli
from bivo_jax import status as st
from bivo_jax.api import HostReplanner, build_pick_and_place
from bivo_jax.core.types import MOVE
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import simulate, trace
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import scripted_task, stack_tasks

P = Params()
S0 = P.step_length
SETTINGS = ("off", "encounter")

# Two arms passing each other on parallel lines 2 h apart sideways (docs/model.md §6.1's example).
L, H = 0.1, 0.02
PASSING = [[np.array([[-L, H, 0.1], [L, H, 0.1]])], [np.array([[L, -H, 0.1], [-L, -H, 0.1]])]]


def test_the_setting_comes_from_the_config_file_or_the_option(tmp_path, fake_api, capsys):
    path = tmp_path / "c.toml"
    path.write_text('[params]\nslow_hysteresis = "encounter"\n')
    run = ["run", "--config", str(path), "--trials", "2", "--no-progress", "--out"]
    assert cli.main([*run, str(tmp_path / "a")]) == 0
    assert cli.main([*run, str(tmp_path / "b"), "--slow-hysteresis", "off"]) == 0  # the option wins
    assert [config.params.slow_hysteresis for config, _ in fake_api] == ["encounter", "off"]
    assert (pd.read_parquet(tmp_path / "a" / "trials.parquet")["slow_hysteresis"] == "encounter").all()
    path.write_text('[params]\nslow_hysteresis = "on"\n')
    assert cli.main([*run, str(tmp_path / "c")]) == 2
    assert "slow_hysteresis = 'on': must be one of off, encounter" in capsys.readouterr().err


def _slow_from_events(events, n_ticks):
    """The slowed arm after each tick's motion, from the oracle's events: a prediction's
    slowing (step 2) and a velocity reset (step 7) in the order they happened."""
    out = np.full(n_ticks, -1)
    slow, k = -1, 0
    for t in range(n_ticks):
        while k < len(events) and events[k][0] == t:
            slow = events[k][2] if events[k][1] == "slow" else -1
            k += 1
        out[t] = slow
    return out


def _counted_ticks(tr, counter):
    """The ticks on which a counter of the simulator's trace went up."""
    return list(tr["t"][np.nonzero(np.diff(np.concatenate([[0], tr[counter]])))[0]])


@pytest.fixture(scope="module")
def passing():
    """{setting: (the simulator's row, its trace, the oracle's result)} of the passing scene."""
    task = scripted_task(PASSING, P.tau)
    out = {}
    for setting in SETTINGS:
        p = P.replace(slow_hysteresis=setting)
        fin, trajs = trace(stack_tasks([task], 8), p)
        out[setting] = ({k: int(v[0]) for k, v in fin.items() if k != "min_separation_m"}, trajs[0],
                        simulate_trial(task, p, trace=True))
    return out


def test_passing_arms_flip_flop_without_hysteresis_and_make_one_episode_with_it(passing):
    # within δc while |x1 - x2| <= sqrt(δc² - (2 h)²) = 3 cm; the gap closes by 2 S0 a tick
    k_first = math.ceil((2 * L - math.sqrt(P.detection_range**2 - (2 * H) ** 2)) / (2 * S0))
    assert k_first == 532
    free_ticks = round(2 * L / S0)  # 1250: an arm never slowed
    for setting, (row, tr, o) in passing.items():
        assert [row[f] for f in FIELDS] == [getattr(o, f) for f in FIELDS], setting
        assert o.status == st.OK and o.emergency_stops == 0 and o.collisions_arm_arm == 0
        assert o.adjustment_updates == 191  # the same slowings either way: only the arm differs
        # tick 0: a tie (x1 + x2 = 0) slows arm 1 towards tick k_first; arm 2 reaches its
        # collision point with the move of tick k_first - 1, and the re-check is made on k_first
        assert o.events[:2] == [(0, "slow", 0), (k_first - 1, "reset", 0)]
        # event by event: the simulator's slowed arm, tick by tick, is the oracle's
        np.testing.assert_array_equal(tr["slow"], _slow_from_events(o.events, len(tr["slow"])))
        # every slowing on the oracle's tick, and an episode begins with each slowing of the
        # other arm than the one slowed before
        slowings = [(t, a) for t, kind, a in o.events if kind == "slow"]
        assert _counted_ticks(tr, "adjustment_updates") == [t for t, _ in slowings]
        begins = [t for j, (t, a) in enumerate(slowings) if j == 0 or a != slowings[j - 1][1]]
        assert _counted_ticks(tr, "velocity_adjustments") == begins and len(begins) == o.velocity_adjustments
    _, tr_off, off = passing["off"]
    _, tr_on, on = passing["encounter"]
    # off: arm 2 has gone further than the slowed arm 1 (x1 + x2 < 0), so the re-check slows
    # arm 2, and the rule hands the slowing back and forth while the arms pass
    assert off.events[2] == (k_first, "slow", 1)
    assert off.velocity_adjustments == 36 and off.end_tick == 1461
    # encounter: every re-check slows arm 1 again; arm 2 is never slowed and ends its leg in
    # its free-running time, arm 1 waits at its collision point while arm 2 passes
    assert on.events[2] == (k_first, "slow", 0)
    assert on.velocity_adjustments == 1 and {a for _, kind, a in on.events if kind == "slow"} == {0}
    assert int(np.argmax(tr_on["phase"][:, 1] != MOVE)) == free_ticks
    assert on.end_tick == 1671
    # the encounter ends once arm 2 has drawn level with arm 1: at v0 from there they depart,
    # so the re-check finds no run, and arm 1 is never slowed again
    last = max(t for t, kind, _ in on.events if kind == "slow")
    x = tr_on["pos"][last + 1, :, 0]
    assert abs(x[1] - x[0]) < S0 and np.all(tr_on["slow"][last + 1:] == -1)


# ---- the simulator against the oracle, trial by trial, hysteresis on -------------------------

TRIALS = int(os.environ.get("BIVO_HYSTERESIS_TRIALS", "36"))
COMBOS = [(vf, rp) for vf in ("step", "quadratic", "natlog") for rp in ("first", "last")]
PER_COMBO = TRIALS // len(COMBOS)
SEED = 11


def _params(combo):
    vf, rp = COMBOS[combo]
    return Params(velocity_function=vf, reset_point=rp, slow_hysteresis="encounter")


def _tasks(combo):
    """This combination's trials: its own range of trial indices of one sweep."""
    ids = range(combo * PER_COMBO, (combo + 1) * PER_COMBO)
    return build_pick_and_place(DEFAULT_SCENE, _params(combo), seed=SEED, trials=ids, planner=planner(), workers=1)


def _oracle_rows(args):
    combo, part, cache_dir = args
    from planners import PlanCache

    p = _params(combo)
    tasks = _tasks(combo)
    rep = HostReplanner(DEFAULT_SCENE, p, SEED, planner(), PlanCache(cache_dir))
    first = combo * PER_COMBO
    return [[getattr(simulate_trial(tasks[i], p, rep, trial=first + i), f) for f in FIELDS]
            for i in range(part, PER_COMBO, 2)]


@pytest.fixture(scope="module")
def agreement(tmp_path_factory):
    """{combo: (simulator rows with hysteresis, without, oracle rows with it)} and the tasks."""
    from planners import PlanCache

    cache_dir = str(tmp_path_factory.mktemp("plans"))
    jobs = [(c, part, cache_dir) for c in range(len(COMBOS)) for part in (0, 1)]
    with mp.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        parts = pool.map(_oracle_rows, jobs)
    out, tasks = {}, {}
    for c in range(len(COMBOS)):
        tasks[c] = _tasks(c)
        oracle = np.empty((PER_COMBO, len(FIELDS)), np.int64)
        oracle[0::2], oracle[1::2] = parts[2 * c], parts[2 * c + 1]
        ids = np.arange(c * PER_COMBO, (c + 1) * PER_COMBO)
        rows = {}
        for setting in SETTINGS:
            p = _params(c).replace(slow_hysteresis=setting)
            rep = HostReplanner(DEFAULT_SCENE, p, SEED, planner(), PlanCache(cache_dir))
            fin = simulate(stack_tasks(tasks[c], 32), p, obstacles=DEFAULT_SCENE.obstacles, replanner=rep,
                           trial_ids=ids, precision="float64")
            rows[setting] = np.stack([fin[f] for f in FIELDS], axis=1)
        out[c] = (rows["encounter"], rows["off"], oracle)
    return out, tasks, cache_dir


def test_simulator_agrees_with_the_oracle_with_hysteresis(agreement):
    """At least 99 % of the trials agree exactly (status, every counter, the end tick), as
    tests/test_oracle_agreement.py asks in float64; each one that differs first diverges
    after a comparison the oracle logged as within float32 rounding of its threshold."""
    from planners import PlanCache

    out, tasks, cache_dir = agreement
    differing = [(c, i) for c, (sim, _, oracle) in out.items() for i in range(PER_COMBO)
                 if list(sim[i]) != list(oracle[i])]
    total = len(COMBOS) * PER_COMBO
    assert len(differing) <= 0.01 * total, f"{len(differing)} of {total} trials differ: {differing}"
    for c, i in differing:
        p = _params(c)
        rep = HostReplanner(DEFAULT_SCENE, p, SEED, planner(), PlanCache(cache_dir))
        t_div, o = first_divergence(tasks[c][i], p, rep, c * PER_COMBO + i, "float64")
        assert [e for e in o.near_boundary if t_div - WINDOW <= e[0] <= t_div], (c, i, t_div)


def test_hysteresis_changes_the_trials_it_is_compared_on(agreement):
    """Guard against a vacuous comparison: the setting changes many of these trials, and
    their mean of velocity adjustments falls."""
    out, _, _ = agreement
    va = FIELDS.index("velocity_adjustments")
    on = np.concatenate([v[0] for v in out.values()])
    off = np.concatenate([v[1] for v in out.values()])
    assert np.mean(np.any(on != off, axis=1)) > 0.1
    assert on[:, va].mean() < 0.5 * off[:, va].mean()
