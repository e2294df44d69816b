"""The deadlock resolution strategies (docs/model.md §6.11, `deadlock_resolution`): hand-solved
deadlocks whose held arm's goal lies inside the volume, event by event, on the JAX simulator
(through its trace) and on the NumPy oracle; then both simulators trial by trial on randomized
pick-and-place trials of each strategy, with real OMPL escapes, the simulator fast-forwarding.
Each strategy composes with `slow_hysteresis` (docs/model.md §6.11): a hand-solved crossing
that only hysteresis lets a swap resolve, the bowl deadlock deferred under both, and the
randomized trials under both.

`BIVO_RESOLUTION_TRIALS` (default 24) sets the randomized trials per setting, and
`BIVO_RESOLUTION_SETTINGS` which settings run (default four; "all", or their test ids
comma-separated); the check on 1000 trials of every setting is

    BIVO_RESOLUTION_TRIALS=1000 BIVO_RESOLUTION_SETTINGS=all \
        python -m pytest tests/test_deadlock_resolution.py -k trial_by_trial
"""

import math
import multiprocessing as mp
import os

import numpy as np
import pytest
from simkit import first_divergence, straight_pick_and_place

from bivo_jax import status as st
from bivo_jax.api import HostReplanner, build_pick_and_place
from bivo_jax.batch import FAST_FORWARD, SimConfig
from bivo_jax.core.types import DONE, MOVE, PAUSE, WAIT
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import PRESETS, SLOW_HYSTERESES, Params
from bivo_jax.runner import simulate, trace
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import scripted_task, stack_tasks

P = Params()
S0 = P.step_length
B = P.deadlock_box
TRIALS = int(os.environ.get("BIVO_RESOLUTION_TRIALS", "24"))
FIELDS = ("status", "end_tick", "velocity_adjustments", "adjustment_updates", "emergency_stops",
          "path_recalculations", "unresolved_deadlocks", "collisions_arm_arm", "collisions_arm_env", "predictions",
          "collisions_detected")
WINDOW = 4000  # ticks: the longest horizon over which one prediction's outcome acts
# the randomized trials' schedule: quiet ticks fast-forwarded, four motion steps an iteration (as
# on accelerators), so that the oracle checks the batch layer's shortcuts around the new rules too
SCHEDULE = SimConfig(max_skip=FAST_FORWARD, ticks_per_iteration=4)
# the randomized trials' settings: (deadlock_resolution, slow_hysteresis), each strategy under both,
# and the recommended preset (docs/model.md §6.13). By default four of them, each strategy once
# and hysteresis in two (the preset's among them); `BIVO_RESOLUTION_SETTINGS` "all", or their ids
# comma-separated, chooses
ALL_SETTINGS = [(resolution, hysteresis) for hysteresis in SLOW_HYSTERESES
                for resolution in ("swap", "defer", "defer_swap")] + [("recommended",)]
_CHOSEN = os.environ.get("BIVO_RESOLUTION_SETTINGS", "swap-off,defer-off,defer_swap-encounter,recommended")
SETTINGS = [s for s in ALL_SETTINGS if _CHOSEN == "all" or "-".join(s) in _CHOSEN.split(",")]


class Recorder:
    """A replanner that keeps every request it answers, with the answer."""

    def __init__(self, inner):
        self.inner, self.asked = inner, []

    def __call__(self, req):
        path = self.inner(req)
        self.asked.append((req, path))
        return path


def in_box(point, center):
    return float(np.max(np.abs(np.asarray(point) - np.asarray(center)))) < B


def ticks(length):
    """Ticks a leg of this length takes at v0 (docs/model.md §3)."""
    return math.ceil((length - 1e-6) / S0)


def polyline_length(path):
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def run_both(task, p, scene=DEFAULT_SCENE):
    """The trial on both simulators, each with its own recording replanner (OMPL, seed 0):
    (the simulator's row, its trajectory, its requests; the oracle's result, its requests)."""
    mine = Recorder(HostReplanner(scene, p, seed=0))
    fin, trajs = trace(stack_tasks([task], 8), p, obstacles=scene.obstacles, replanner=mine)
    theirs = Recorder(HostReplanner(scene, p, seed=0))
    o = simulate_trial(task, p, theirs, trace=True)
    row = {k: int(fin[k][0]) for k in FIELDS}
    assert row == {k: int(getattr(o, k)) for k in FIELDS}
    np.testing.assert_allclose(trajs[0]["pos"], o.trace, rtol=0, atol=1e-9)
    for (a, path_a), (b, path_b) in zip(mine.asked, theirs.asked, strict=True):
        assert (a.kind, a.arm) == (b.kind, b.arm)
        for f in ("start", "goal", "center"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-12)
        assert (path_a is None) == (path_b is None)
    return row, trajs[0], mine.asked, o


def deadlock_events(o):
    return [e for e in o.events if e[1] in ("deadlock", "swap", "defer")]


# ---- swap -------------------------------------------------------------------------------

# Arm 1 crosses arm 2's way above the table; arm 2 (faster to its goal just past arm 1's
# stopping point) is held beside it. Arm 2's goal lies in the box at arm 1, arm 1's own goal
# 7 cm from arm 2 on x, outside the box at arm 2.
CROSSING = [[np.array([[-0.12, 0.0, 0.1], [0.05, 0.04, 0.1]])], [np.array([[0.01, 0.14, 0.1], [-0.05, -0.03, 0.1]])]]


def test_swap_replans_the_stopped_arm_while_the_held_arm_waits():
    thesis = simulate_trial(scripted_task(CROSSING, P.tau), P, HostReplanner(DEFAULT_SCENE, P, seed=0))
    p = P.replace(deadlock_resolution="swap")
    row, tr, asked, o = run_both(scripted_task(CROSSING, p.tau), p)
    (t_dl, _, stopped), (t_swap, _, swapped) = deadlock_events(o)
    held = 1 - stopped
    assert (t_swap, swapped) == (t_dl, stopped)
    # the thesis: the same deadlock, the held arm's goal inside the volume, unresolved at once
    assert deadlock_events(thesis) == [(t_dl, "deadlock", stopped)]
    assert (thesis.status, thesis.end_tick, thesis.unresolved_deadlocks) == (st.UNRESOLVED_DEADLOCK, t_dl + 1, 1)
    stops = [e for e in o.events if e[1] == "estop"]
    assert stops == [(t_dl - p.deadlock_ticks + 1, "estop", stopped)]  # 250 ticks stopped and held
    # the request: the stopped arm, from where it stands to its own goal, around the held arm
    (req, path), = asked
    k = t_dl + 1  # the trajectory's row of the tick after the deadlock (it starts at tick 0)
    p_stopped, p_held = tr["pos"][k, stopped], tr["pos"][k, held]
    assert req.arm == stopped and req.kind == "deadlock"
    np.testing.assert_allclose(req.start, p_stopped, atol=1e-12)
    np.testing.assert_allclose(req.center, p_held, atol=1e-12)
    np.testing.assert_allclose(req.goal, CROSSING[stopped][0][-1], atol=1e-12)
    assert in_box(CROSSING[held][0][-1], p_stopped) and not in_box(req.goal, p_held)
    # its path: straight away from the held arm to 5 mm past the box, then around it
    away = (p_stopped - p_held) / np.linalg.norm(p_stopped - p_held)
    exit_t = min((B * np.sign(d) - r) / d for d, r in zip(away, p_stopped - p_held) if d)
    np.testing.assert_allclose(path[1], p_stopped + (exit_t + 0.005) * away, atol=2e-4)  # the request's 0.1 mm grid
    # the held arm waits where it stood until the swapped leg ends, then goes on at v0
    t_end = k + ticks(polyline_length(path))  # the swapped leg at v0 throughout
    phase = tr["phase"]
    assert np.all(phase[k:t_end, held] == WAIT) and np.all(phase[k:t_end, stopped] == MOVE)
    assert phase[k - 1, held] == MOVE and tuple(phase[t_end]) == tuple(np.roll([DONE, MOVE], stopped))
    np.testing.assert_array_equal(tr["pos"][k:t_end, held], np.broadcast_to(p_held, (t_end - k, 3)))
    outside = np.max(np.abs(tr["pos"][k:t_end, stopped] - p_held), axis=1) >= B
    assert outside[np.argmax(outside):].all()  # once out of the volume it stays out
    assert row["status"] == st.OK and row["end_tick"] == t_end + ticks(np.linalg.norm(CROSSING[held][0][-1] - p_held))
    assert (row["path_recalculations"], row["unresolved_deadlocks"], row["emergency_stops"]) == (1, 0, 1)
    assert row["adjustment_updates"] == thesis.adjustment_updates  # nobody was slowed after the deadlock
    assert row["collisions_arm_arm"] == 0


# A crossing that hysteresis decides (docs/model.md §6.1). Without it, the first re-check (tick
# 527, after the velocity reset of tick 526) hands the slowing to arm 2, and the deadlock stops
# arm 2, whose own goal lies in the box at arm 1: the swap is refused. With `encounter` every
# re-check slows arm 1 again, the deadlock stops arm 1, and the swap resolves it.
HANDOVER = [[np.array([[-0.125, -0.008, 0.1], [0.041, 0.039, 0.1]])],
            [np.array([[0.041, 0.116, 0.1], [-0.051, -0.03, 0.1]])]]


def slowed(o, until):
    """The arms the oracle's predictions slowed up to tick `until`, in order."""
    return [e[2] for e in o.events if e[1] == "slow" and e[0] <= until]


def test_swap_composes_with_hysteresis():
    task = scripted_task(HANDOVER, P.tau)
    swap = P.replace(deadlock_resolution="swap")
    rule = simulate_trial(task, swap, HostReplanner(DEFAULT_SCENE, swap, seed=0))
    (t_rule, _, stopped_rule), (_, _, swapped_rule) = deadlock_events(rule)
    assert slowed(rule, 527) == [0, 1] and stopped_rule == swapped_rule == 1
    assert (rule.status, rule.end_tick, rule.unresolved_deadlocks) == (st.UNRESOLVED_DEADLOCK, t_rule + 1, 1)
    enc = P.replace(slow_hysteresis="encounter")
    thesis = simulate_trial(task, enc, HostReplanner(DEFAULT_SCENE, enc, seed=0))
    (t_dl, _, stopped), = deadlock_events(thesis)
    assert stopped == 0 and set(slowed(thesis, t_dl)) == {0} and len(slowed(thesis, t_dl)) > 2
    assert (thesis.status, thesis.end_tick) == (st.UNRESOLVED_DEADLOCK, t_dl + 1)
    p = enc.replace(deadlock_resolution="swap")
    row, tr, asked, o = run_both(task, p)  # the simulator and the oracle agree throughout
    held = 1 - stopped
    assert deadlock_events(o) == [(t_dl, "deadlock", stopped), (t_dl, "swap", stopped)]
    assert slowed(o, t_dl) == slowed(thesis, t_dl)
    (req, path), = asked
    assert req.arm == stopped and path is not None
    np.testing.assert_allclose(req.goal, HANDOVER[stopped][0][-1], atol=1e-12)
    # the held arm waits until the swapped leg ends, then goes on
    k = t_dl + 1
    phase = tr["phase"]
    t_end = k + int(np.argmax(phase[k:, stopped] != MOVE))
    assert t_end > k and np.all(phase[k:t_end, held] == WAIT)
    assert tuple(phase[t_end]) == tuple(np.roll([DONE, MOVE], stopped))
    assert row["status"] == st.OK and (row["path_recalculations"], row["unresolved_deadlocks"]) == (1, 0)


# ---- the default scene's goal-in-volume deadlock (seed 0, trial 0) -------------------------


def thesis_bowl_deadlock(base):
    """Trial 0 of seed 0 under the thesis' rule (and `base`'s other parameters): it ends at its
    first deadlock, at the bowl, the held arm's object inside the volume at the stopped arm
    (docs/model.md §6.11): (the task, the deadlock's tick, the stopped arm, both arms'
    positions, the held arm's goal)."""
    task = straight_pick_and_place(0)
    rec = Recorder(HostReplanner(DEFAULT_SCENE, base, seed=0))
    o = simulate_trial(task, base, rec, trace=True)
    (t_dl, _, stopped), = deadlock_events(o)
    (req, path), = rec.asked
    assert (o.status, o.end_tick, path) == (st.UNRESOLVED_DEADLOCK, t_dl + 1, None)
    assert req.arm == 1 - stopped and in_box(req.goal, req.center)
    pos = np.stack([req.start, req.center][:: 1 if stopped else -1])  # where the arms stand after the tick
    return task, t_dl, stopped, pos, req.goal


@pytest.fixture(scope="module")
def bowl_deadlock():
    return thesis_bowl_deadlock(P)


def grabs(tr, objects):
    """Each object's first grab: (tick, arm), where an arm pauses at it."""
    out = {}
    for j, obj in enumerate(objects):
        tick, arm = np.nonzero(np.all(np.abs(tr["pos"] - obj) < 1e-12, axis=2) & (tr["phase"] == PAUSE))
        if len(tick):
            out[j] = (int(tick[0]), int(arm[0]))
    return out


@pytest.mark.parametrize("hysteresis", SLOW_HYSTERESES)
def test_defer_gives_the_object_up_for_the_nearest_outside_the_volume(bowl_deadlock, hysteresis):
    base = P.replace(slow_hysteresis=hysteresis)
    task, t_dl, stopped, pos, goal = bowl_deadlock if base == P else thesis_bowl_deadlock(base)
    held, objects = 1 - stopped, task.objects
    p = base.replace(deadlock_resolution="defer")
    row, tr, asked, o = run_both(task, p)
    np.testing.assert_allclose(tr["pos"][t_dl + 1], pos, atol=1e-12)  # the thesis' deadlock, as it was
    (deferred,) = np.nonzero(np.all(objects == goal, axis=1))[0]
    # the nearest unclaimed object outside the volume at the stopped arm, from where the held
    # arm stands: claimed are the objects grabbed before, and the deferred one
    before = {j for j, (tick, _) in grabs(tr, objects).items() if tick <= t_dl}
    free = [j for j in range(len(objects)) if j not in before | {deferred} and not in_box(objects[j], pos[stopped])]
    new = min(free, key=lambda j: (np.linalg.norm(objects[j] - pos[held]), j))
    assert deadlock_events(o)[:2] == [(t_dl, "deadlock", stopped), (t_dl, "defer", held, deferred, new)]
    (req, path), *_ = asked
    assert req.arm == held and path is not None
    np.testing.assert_allclose(req.goal, objects[new], atol=0)
    np.testing.assert_allclose(req.center, pos[stopped], atol=1e-12)
    np.testing.assert_allclose(req.start, pos[held], atol=1e-12)
    # it grabs the new object at the end of its replanned leg; the deferred one comes later
    got = grabs(tr, objects)
    assert got[new][1] == held and t_dl < got[new][0] < got[deferred][0]
    assert row["status"] == st.OK and len(got) == len(objects)  # every object placed
    assert row["unresolved_deadlocks"] == 0 and row["path_recalculations"] == len(asked)


def test_swap_does_not_help_at_the_bowl(bowl_deadlock, agreement):
    """The stopped arm's goal is the bowl, which the held arm has just left: it lies in the
    volume at the held arm, so the swap is refused, and the trial ends unresolved where the
    thesis' does, on both simulators (trial 0 of the randomized swap trials)."""
    task, t_dl, stopped, pos, _ = bowl_deadlock
    runs = agreement[0][("swap", "off")]
    assert runs["events"][0] == [(t_dl, "deadlock", stopped), (t_dl, "swap", stopped)]
    for asked in (runs["sim_asked"][0], runs["oracle_asked"][0]):
        (arm, goal, center, answered), = asked
        assert arm == stopped and not answered
        np.testing.assert_allclose(goal, DEFAULT_SCENE.bowl, atol=0)
        np.testing.assert_allclose(center, pos[1 - stopped], atol=1e-9)
        assert in_box(goal, center)
    for rows in (runs["sim"], runs["oracle"]):
        status, end_tick, unresolved = (rows[0][FIELDS.index(f)] for f in ("status", "end_tick",
                                                                          "unresolved_deadlocks"))
        assert (status, end_tick, unresolved) == (st.UNRESOLVED_DEADLOCK, t_dl + 1, 1)


# ---- defer_swap: defer where it can, swap elsewhere ---------------------------------------


def _same_run(a, b):
    """Two runs of `run_both` that are one run: rows, trajectories, requests and answers."""
    (row_a, tr_a, asked_a, o_a), (row_b, tr_b, asked_b, o_b) = a, b
    assert row_a == row_b
    np.testing.assert_array_equal(tr_a["pos"], tr_b["pos"])
    np.testing.assert_array_equal(tr_a["phase"], tr_b["phase"])
    assert [(r.arm, r.goal.tolist(), r.center.tolist(), path is None) for r, path in asked_a] == \
        [(r.arm, r.goal.tolist(), r.center.tolist(), path is None) for r, path in asked_b]
    assert deadlock_events(o_a) == deadlock_events(o_b)


def test_defer_swap_defers_at_the_bowl(bowl_deadlock):
    """The held arm is on its way to an object with another outside the volume: `defer_swap`
    defers, event by event as `defer` (and the trial ends ok, where `swap`'s is refused)."""
    task, t_dl, stopped, _, _ = bowl_deadlock
    runs = {r: run_both(task, P.replace(deadlock_resolution=r)) for r in ("defer", "defer_swap")}
    _same_run(runs["defer"], runs["defer_swap"])
    assert deadlock_events(runs["defer_swap"][3])[1][:2] == (t_dl, "defer")
    assert runs["defer_swap"][0]["status"] == st.OK


@pytest.mark.parametrize("scene,hysteresis", [(CROSSING, "off"), (HANDOVER, "encounter")])
def test_defer_swap_swaps_where_nothing_is_deferred(scene, hysteresis):
    """Scripted legs have no object to defer to: `defer_swap` swaps, event by event as `swap`
    (the two hand-solved swaps above), where `defer` leaves the thesis' unresolved deadlock."""
    base, task = P.replace(slow_hysteresis=hysteresis), scripted_task(scene, P.tau)
    runs = {r: run_both(task, base.replace(deadlock_resolution=r)) for r in ("swap", "defer_swap", "defer")}
    _same_run(runs["swap"], runs["defer_swap"])
    assert [e[1] for e in deadlock_events(runs["defer_swap"][3])] == ["deadlock", "swap"]
    assert runs["defer_swap"][0]["status"] == st.OK
    assert runs["defer"][0]["status"] == st.UNRESOLVED_DEADLOCK


def test_a_run_against_the_waiting_arm_slows_nobody():
    """Trial 291 of the deadlock scenario (seed 0) under the recommended preset: the swapped leg,
    planned around a sphere of exactly δc at the held arm, dips 0.06 mm below δc beside it. Slowed
    for the waiting arm, the swapped arm would rest at its collision point for good (the trial
    timed out at 120 s before the rule); it goes on at v0, and the trial ends ok (docs/model.md
    §6.11, "no slowing for a waiting arm")."""
    from planners import PlannerSettings

    from bivo_jax.scenarios import build_deadlock, scenario_scene

    p, scene = Params(**PRESETS["recommended"]), scenario_scene("deadlock")
    task, = build_deadlock(scene, p, seed=0, trials=[291], planner=PlannerSettings(), workers=1)
    row, tr, asked, o = run_both(task, p, scene)
    (t_dl, _, stopped), (t_swap, _, swapped) = deadlock_events(o)
    held, k = 1 - stopped, t_dl + 1
    assert (t_swap, swapped) == (t_dl, stopped) and len(asked) == 1
    phase, pos = tr["phase"], tr["pos"]
    t_end = k + int(np.argmax(phase[k:, stopped] != MOVE))
    assert t_end > k and np.all(phase[k:t_end, held] == WAIT)
    sep = np.linalg.norm(pos[k:t_end, stopped] - pos[k:t_end, held], axis=1)
    left = int(np.argmax(sep >= p.detection_range))  # the retreat takes it out of δc...
    assert left > 0 and sep[left:].min() < p.detection_range  # ...and the leg dips back in
    assert [e for e in o.events if e[1] == "slow" and k <= e[0] < t_end] == []
    assert np.all(tr["slow"][k:t_end] == -1)  # nobody slowed: at v0 throughout
    assert row["status"] == st.OK and row["unresolved_deadlocks"] == 0 and row["collisions_arm_arm"] == 0


# ---- randomized: the simulator against the oracle, trial by trial --------------------------


def planner():
    from planners import PlannerSettings

    return PlannerSettings(planner="RRTConnect", max_iterations=2000)  # quick replans, as the oracle agreement


def _tasks():
    return build_pick_and_place(DEFAULT_SCENE, P, seed=0, trials=range(TRIALS), planner=planner(), workers=1)


def _replanner(p, cache_dir):
    from planners import PlanCache

    return Recorder(HostReplanner(DEFAULT_SCENE, p, 0, planner(), PlanCache(cache_dir)))


def _asked(rec):
    by_trial = {}
    for req, path in rec.asked:
        by_trial.setdefault(req.trial, []).append((req.arm, req.goal, req.center, path is not None))
    return by_trial


def _params(setting):
    if setting == ("recommended",):
        return Params(**PRESETS["recommended"])
    resolution, hysteresis = setting
    return P.replace(deadlock_resolution=resolution, slow_hysteresis=hysteresis)


def _oracle_part(args):
    setting, idx, cache_dir = args
    p = _params(setting)
    tasks = _tasks()
    out = []
    for i in idx:
        rec = _replanner(p, cache_dir)
        r = simulate_trial(tasks[i], p, rec, trial=i)
        out.append((i, [getattr(r, f) for f in FIELDS], deadlock_events(r), r.near_boundary, _asked(rec).get(i, [])))
    return out


@pytest.fixture(scope="module")
def agreement(tmp_path_factory):
    """For each setting (strategy, hysteresis): the simulator's and the oracle's rows of the
    randomized trials, the oracle's deadlock events, and each one's requests (arm, goal, centre,
    answered) by trial."""
    cache_dir = str(tmp_path_factory.mktemp("plans"))
    jobs = [(s, list(range(k, TRIALS, 2)), cache_dir) for s in SETTINGS for k in (0, 1)]
    with mp.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        parts = pool.map(_oracle_part, jobs)
    tasks = _tasks()
    out = {}
    for s in SETTINGS:
        p = _params(s)
        rec = _replanner(p, cache_dir)
        fin = simulate(stack_tasks(tasks, 32), p, obstacles=DEFAULT_SCENE.obstacles, replanner=rec,
                       precision="float64", cfg=SCHEDULE)
        sim_asked = _asked(rec)
        runs = {"sim": np.stack([fin[f] for f in FIELDS], axis=1), "oracle": {}, "events": {}, "near": {},
                "oracle_asked": {}, "sim_asked": {i: sim_asked.get(i, []) for i in range(TRIALS)}}
        for (setting, _, _), part in zip(jobs, parts):
            if setting != s:
                continue
            for i, row, events, near, asked in part:
                runs["oracle"][i], runs["events"][i], runs["near"][i], runs["oracle_asked"][i] = row, events, near, asked
        runs["oracle"] = np.array([runs["oracle"][i] for i in range(TRIALS)])
        out[s] = runs
    return out, tasks


@pytest.mark.parametrize("setting", SETTINGS, ids="-".join)
def test_simulator_matches_the_oracle_trial_by_trial(agreement, setting, tmp_path):
    """At least 99 % of the trials agree exactly (every counter, status and end tick) and ask the
    planner the same questions; a trial that differs first diverges after a comparison the
    oracle logged as within rounding of its threshold (as tests/test_oracle_agreement.py)."""
    out, tasks = agreement
    runs, p = out[setting], _params(setting)
    resolution = p.deadlock_resolution
    differing = [i for i in range(TRIALS) if list(runs["sim"][i]) != list(runs["oracle"][i])]
    print(f"{setting}: {len(differing)} of {TRIALS} trials differ {differing}")  # shown with -s
    assert len(differing) <= 0.01 * TRIALS, f"{len(differing)} of {TRIALS} trials differ: {differing}"
    for i in set(range(TRIALS)) - set(differing):
        mine, theirs = runs["sim_asked"][i], runs["oracle_asked"][i]
        assert [(a, ok) for a, _, _, ok in mine] == [(a, ok) for a, _, _, ok in theirs], i
        for (_, g1, c1, _), (_, g2, c2, _) in zip(mine, theirs):
            np.testing.assert_allclose(g1, g2, atol=1e-9)
            np.testing.assert_allclose(c1, c2, atol=1e-9)
    for i in differing:
        t_div, o = first_divergence(tasks[i], p, _replanner(p, str(tmp_path)), i, "float64")
        assert [e for e in o.near_boundary if t_div - WINDOW <= e[0] <= t_div], f"trial {i} diverges at {t_div}"
    # not vacuous: the strategy acted, and resolved deadlocks the thesis leaves unresolved
    acts = ("swap", "defer") if resolution == "defer_swap" else (resolution,)
    acted = sum(1 for ev in runs["events"].values() for e in ev if e[1] in acts)
    assert acted >= 0.1 * TRIALS
    if resolution in ("defer", "defer_swap"):
        unresolved = runs["sim"][:, FIELDS.index("unresolved_deadlocks")]
        assert unresolved.mean() < 0.1
