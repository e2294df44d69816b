"""Hand-solved scenes (docs/model.md §5–§6), each checked event by event on the JAX
simulator (through its trace) and on the NumPy oracle."""

import functools
import math

import jax
import numpy as np
import pytest

from bivo_jax import status as st
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import trace
from bivo_jax.tasks import scripted_task, stack_tasks

P = Params()
S0 = P.step_length


def line(a, b):
    return np.array([a, b], dtype=float)


def run_both(programs, p=P, replanner=None):
    task = scripted_task(programs, p.tau)
    fin, trajs = trace(stack_tasks([task], 8), p, replanner=replanner)
    o = simulate_trial(task, p, replanner=replanner, trace=True)
    jax_row = {k: int(v[0]) for k, v in fin.items() if k != "min_separation_m"}
    jax_row["min_separation_m"] = float(fin["min_separation_m"][0])
    return jax_row, trajs[0], o


def transitions(values):
    """Ticks (indices) at which a per-tick sequence changes value."""
    v = np.asarray(values)
    return np.nonzero(v[1:] != v[:-1])[0] + 1


def test_parallel_legs_far_apart_no_adjustment():
    length = 0.3
    jx, tr, o = run_both([[line([0, 0.2, 0.1], [length, 0.2, 0.1])], [line([0, -0.2, 0.1], [length, -0.2, 0.1])]])
    expected = math.ceil(length / S0 - 1e-9)  # 1875 ticks = 0.3 m / 0.32 m/s
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["end_tick"] == expected
        assert row["velocity_adjustments"] == 0 and row["adjustment_updates"] == 0
        assert row["emergency_stops"] == 0
    assert np.all(tr["slow"] == -1)
    assert jx["end_tick"] * P.tau == pytest.approx(length / P.v0, abs=P.tau)


def test_perpendicular_crossing_equal_times():
    # Both arms reach the crossing (origin) after D / v0. Arm 2's goal is nearer arm 1,
    # so the rule slows arm 2: |g1 - p2| = 0.25 > |g2 - p1| = 0.1803.
    d = 0.15
    arm1 = line([-d, 0, 0.1], [0.20, 0, 0.1])
    arm2 = line([0, -d, 0.1], [0, 0.10, 0.1])
    jx, tr, o = run_both([[arm1], [arm2]])
    # first tick k with sqrt(2) (D - k S0) <= dc
    k_first = math.ceil((d - P.detection_range / math.sqrt(2)) / S0)
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["velocity_adjustments"] == 1  # one episode, re-predictions keep arm 2 slowed
        assert row["emergency_stops"] == 0
        assert row["collisions_arm_arm"] == 0
    # the first prediction (tick 0) slows arm 2 (index 1); arm 1 is never slowed
    assert tr["slow"][0] == 1
    assert set(np.unique(tr["slow"])) <= {-1, 1}
    # the first reset: arm 1 reaches its collision point, its position at tick k_first
    reset_tick = int(np.argmax(tr["slow"] == -1))
    assert reset_tick == k_first - 1  # the move of tick k_first - 1 lands on it
    fast_at_reset = tr["pos"][reset_tick + 1, 0]
    np.testing.assert_allclose(fast_at_reset, [-d + k_first * S0, 0, 0.1], atol=1e-6)
    assert [e for e in o.events if e[1] == "reset"][0] == (k_first - 1, "reset", 1)
    # arm 2 waited: it finishes after arm 1, later than its free-running time
    assert jx["end_tick"] > math.ceil(0.25 / S0)
    assert jx["min_separation_m"] > P.safety_radius


def test_shared_goal_slows_the_farther_arm_until_the_nearer_leaves():
    goal = [0.0, 0.0, 0.1]
    near = [[line([-0.1, 0, 0.1], goal), 1.0, line(goal, [0, 0.2, 0.1])]]  # arrives at 625, leaves 2000 ticks later
    far = [[line([0.25, 0, 0.1], goal)]]
    jx, tr, o = run_both([near[0], far[0]])
    arrive = math.ceil(0.1 / S0 - 1e-9)
    leave = arrive + int(round(1.0 / P.tau))
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["velocity_adjustments"] == 1
        assert row["emergency_stops"] == 0
    # tick 0: no run within the near arm's horizon, leg ends within dc: common goal, far arm slowed
    assert tr["slow"][0] == 1
    assert np.all(tr["slow"][:leave] == 1)
    # the far arm waits outside dc of the occupied goal while the near arm drops
    gap = np.linalg.norm(tr["pos"][arrive:leave, 1] - np.asarray(goal), axis=1)
    assert np.all(gap >= P.detection_range - S0)
    # a prediction re-decides at the nearer arm's arrival and again when it leaves
    # (the reset of thesis 3.6); the far arm then follows it out at a distance
    updates = np.concatenate([[0], tr["adjustment_updates"]])
    assert list(np.nonzero(np.diff(updates))[0][:3]) == [0, arrive, leave]
    assert o.events[:3] == [(0, "slow", 1), (arrive, "slow", 1), (leave, "slow", 1)]
    assert jx["min_separation_m"] >= P.detection_range - S0


def test_arm_stopping_on_the_others_path_slows_the_other():
    # arm 2 ends its leg on arm 1's straight path, pauses there for 1 s, then leaves ahead of arm 1
    stop = [0.0, 0.0, 0.1]
    arm2 = [line([0, -0.06, 0.1], stop), 1.0, line(stop, [0.3, 0, 0.1])]
    arm1 = [line([-0.15, 0, 0.1], [0.15, 0, 0.1])]
    jx, tr, o = run_both([arm1, arm2])
    arrive = math.ceil(0.06 / S0 - 1e-9)
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["collisions_arm_arm"] == 0
    # the prediction on arm 2's leg end (it became stationary) slows arm 1
    assert tr["slow"][arrive] == 0
    # arm 1 stops short of the stationary arm: the first tick within dc
    leave = arrive + int(round(1.0 / P.tau))
    while_paused = tr["pos"][arrive:leave]
    sep = np.linalg.norm(while_paused[:, 0] - while_paused[:, 1], axis=1)
    assert sep.min() >= P.detection_range - S0
    assert np.all(tr["slow"][arrive:leave] == 0)
    # before arm 2 stopped there, arm 1 ran free (its path was clear while arm 2 moved)
    assert np.all(tr["slow"][:arrive] == -1)
    # natlog brought arm 1 to rest at its collision point, the first tick within dc
    still = np.linalg.norm(np.diff(tr["pos"][arrive:leave, 0], axis=0), axis=1) < 1e-7
    assert still[-500:].all() and not still[:100].any()
    assert sep[-1] == pytest.approx(P.detection_range, abs=S0)


def _search_and_dense(pts):
    """(found, k_first, k_last) of the simulator's collision-run search, and the oracle's
    per-tick run (None if none), at tick 0 of the two-polyline scene `pts`."""
    import jax.numpy as jnp

    from bivo_jax.oracle import Oracle
    from bivo_jax.runner import _prepare

    task = scripted_task([[pts[0]], [pts[1]]], P.tau)
    o = Oracle(task, P)
    o.bookkeeping(0)
    dense = o.collision_run(0)
    sp, tasks, cfg, state = _prepare(stack_tasks([task], 8), P, (), jnp.float32, None)
    found, k1, k2 = _first_search(cfg.mode, jax_tree_index(state, 0), jax_tree_index(tasks, 0), sp)
    return (bool(found), int(k1), int(k2)), dense


@functools.partial(jax.jit, static_argnums=0)
def _first_search(mode, one, task, sp):
    """The search of a trial's first prediction (after its first bookkeeping), compiled
    once for every scene of one shape: the scenes are arguments, not constants."""
    from bivo_jax.core.bookkeeping import bookkeeping
    from bivo_jax.core.predict import collision_run
    from bivo_jax.core.structure import Structure

    return collision_run(bookkeeping(Structure(mode=mode), sp, task, one), task, sp)


def test_block_search_finds_the_same_run_as_the_dense_check():
    """The block-and-skip collision run equals the per-tick check (docs/model.md §5)."""
    rng = np.random.default_rng(3)
    checked = 0
    for trial in range(60):
        pts = [rng.uniform(-0.15, 0.15, size=(rng.integers(2, 5), 3)) for _ in range(2)]
        # push half of the pairs together so that runs are common
        if trial % 2:
            pts[1][-1] = pts[0][len(pts[0]) // 2] + rng.normal(0, 0.02, 3)
        (found, k1, k2), dense = _search_and_dense(pts)
        if dense is None:
            assert not found
        else:
            checked += 1
            assert found and (k1, k2) == dense
    assert checked >= 15


def test_block_search_follows_long_runs_across_segments():
    """Arms that keep company near δc for thousands of ticks, over several segments each:
    the search's long skips (solved on each pair of straight segments) end on the same
    ticks as the per-tick check, inside, outside and grazing δc."""
    rng = np.random.default_rng(11)
    lengths, checked = [], 0
    for trial in range(24):
        base = np.cumsum(rng.uniform(-0.06, 0.06, size=(rng.integers(3, 7), 3)), axis=0)
        offset = rng.normal(size=3)
        offset *= rng.uniform(0.035, 0.065) / np.linalg.norm(offset)
        pts = [base, base + offset + rng.normal(0, 0.004, base.shape)]
        (found, k1, k2), dense = _search_and_dense(pts)
        assert found == (dense is not None)
        if dense is not None:
            checked += 1
            lengths.append(dense[1] - dense[0])
            assert (k1, k2) == dense
    assert checked >= 8 and max(lengths) > 10 * 32  # runs many blocks long


@pytest.mark.parametrize("tail_lanes", [1, 64])
def test_slot_search_runs_each_lanes_own_search(monkeypatch, tail_lanes):
    """`batch.slots.search_slots` (every slot's first SEARCH_TRIPS trips together, the searches
    still going gathered into slots / TAIL_DIVISOR lanes) returns each lane's
    `collision_run`, and the per-tick check's run, on a batch of scenes where many
    searches outlast the first trips and more of them than the tail has lanes (so the
    tail runs several rounds), and with a floor of tail lanes above the slot count (one
    round); lanes whose prediction is not due find nothing."""
    import jax
    import jax.numpy as jnp

    from bivo_jax import batch, core
    from bivo_jax.oracle import Oracle
    from bivo_jax.runner import _prepare

    rng = np.random.default_rng(5)
    scenes = []
    for trial in range(48):
        if trial % 2:  # company near δc over several segments: long searches
            base = np.cumsum(rng.uniform(-0.06, 0.06, size=(rng.integers(3, 7), 3)), axis=0)
            offset = rng.normal(size=3)
            offset *= rng.uniform(0.035, 0.065) / np.linalg.norm(offset)
            scenes.append([base, base + offset + rng.normal(0, 0.004, base.shape)])
        else:
            pts = [rng.uniform(-0.15, 0.15, size=(rng.integers(2, 5), 3)) for _ in range(2)]
            pts[1][-1] = pts[0][len(pts[0]) // 2] + rng.normal(0, 0.02, 3)
            scenes.append(pts)
    tasks_np = [scripted_task([[p[0]], [p[1]]], P.tau) for p in scenes]
    sp, tasks, cfg, state = _prepare(stack_tasks(tasks_np, 8), P, (), jnp.float32, None)
    pre = jax.jit(jax.vmap(lambda s_, t: core.predict.predict_setup(core.bookkeeping.bookkeeping(cfg, sp, t, s_))))(state, tasks)
    rows = jnp.arange(len(scenes))
    due = jnp.asarray(np.arange(len(scenes)) % 8 != 7)
    monkeypatch.setattr(batch.slots, "TAIL_DIVISOR", 12)  # 4 tail lanes, or all 48 (the accelerators' floor)
    monkeypatch.setitem(batch.AUTO_SCHEDULE["cpu"], "tail_lanes", tail_lanes)

    def trips(s_, i):
        task = batch.slots.slot_task(tasks, i)
        c, n = jax.lax.while_loop(lambda cn: cn[0][1] != core.predict.FINISHED,
                                  lambda cn: (core.predict.search_trip(s_, task, sp, cn[0]), cn[1] + 1),
                                  (core.predict.search_start(s_, sp), 0))
        return n

    n_trips = np.asarray(jax.jit(jax.vmap(trips))(pre, rows))
    long = np.asarray(due) & (n_trips > batch.slots.SEARCH_TRIPS)
    assert long.sum() > 2 * (len(scenes) // 12), long.sum()  # several tail rounds
    found, k1, k2 = (np.asarray(v) for v in jax.jit(
        lambda p, r, d: batch.slots.search_slots(cfg, sp, tasks, p, r, d))(pre, rows, due))
    own = jax.jit(jax.vmap(lambda s_, i: core.predict.collision_run(s_, batch.slots.slot_task(tasks, i), sp)))(pre, rows)
    checked = 0
    for j, task in enumerate(tasks_np):
        if not due[j]:
            assert not found[j]
            continue
        assert (found[j], k1[j], k2[j]) == tuple(np.asarray(v)[j] for v in own)
        o = Oracle(task, P)
        o.bookkeeping(0)
        dense = o.collision_run(0)
        assert bool(found[j]) == (dense is not None)
        if dense is not None:
            checked += 1
            assert (int(k1[j]), int(k2[j])) == dense
    assert checked >= 10


def jax_tree_index(tree, i):
    import jax

    return jax.tree.map(lambda x: x[i], tree)


HEAD_ON = [[line([-0.15, 0, 0.1], [0.15, 0, 0.1])], [line([0.15, 0, 0.1], [-0.15, 0, 0.1])]]


def head_on(shape, escape):
    from bivo_jax.api import HostReplanner
    from bivo_jax.scene import Scene

    p = P.replace(deadlock_shape=shape, deadlock_escape=escape)
    return p, run_both(HEAD_ON, p, HostReplanner(Scene(obstacles=()), p, seed=0))


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_head_on_estop_deadlock_retreat_replan_success(shape):
    p, (jx, tr, o) = head_on(shape, "retreat")
    stops = [e for e in o.events if e[1] == "estop"]
    deadlocks = [e for e in o.events if e[1] == "deadlock"]
    assert len(stops) == 1 and len(deadlocks) == 1
    stop_tick, stopped = stops[0][0], stops[0][2]
    # deadlock: deadlock_time / tau consecutive ticks of one arm stopped and the other held
    assert deadlocks[0] == (stop_tick + p.deadlock_ticks - 1, "deadlock", stopped)
    assert np.all(tr["estop"][stop_tick : deadlocks[0][0] + 1, stopped])
    assert np.all(tr["held"][stop_tick + 1 : deadlocks[0][0] + 1, 1 - stopped])
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["emergency_stops"] == 1
        assert row["path_recalculations"] == 1
        assert row["unresolved_deadlocks"] == 0
        assert row["collisions_arm_arm"] == 0
    # the held arm retreats straight away from the stopped one, out of the volume by 5 mm
    mover = 1 - stopped
    t_dl = deadlocks[0][0] + 1
    center = tr["pos"][t_dl, stopped]
    start = tr["pos"][t_dl, mover]
    after = tr["pos"][t_dl:, mover]
    rel = after - center
    outside = (np.max(np.abs(rel), axis=1) if shape == "box" else np.linalg.norm(rel, axis=1)) >= p.deadlock_box
    first_out = int(np.argmax(outside))
    away = (start - center) / np.linalg.norm(start - center)
    straight = after[: first_out + 1] - start
    np.testing.assert_allclose(np.cross(straight, away), 0, atol=1e-6)
    # the e-stop acts on start-of-tick positions: the gap closes at most one tick's travel past r_s
    sep = np.linalg.norm(tr["pos"][:, 0] - tr["pos"][:, 1], axis=1)
    assert p.safety_radius - 2 * S0 <= sep.min() <= p.safety_radius


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_head_on_without_escape_is_an_unresolved_deadlock(shape):
    p, (jx, tr, o) = head_on(shape, "none")
    deadlock = [e for e in o.events if e[1] == "deadlock"]
    assert len(deadlock) == 1
    for row in (jx, vars(o)):
        assert row["status"] == st.UNRESOLVED_DEADLOCK
        assert row["unresolved_deadlocks"] == 1
        assert row["path_recalculations"] == 0
        assert row["end_tick"] == deadlock[0][0] + 1  # the trial ends there: no hang


def test_arms_that_start_within_the_safety_radius_and_part_are_not_stopped():
    # 2.5 cm apart at tick 0 (inside r_s = 3 cm and δc = 5 cm), moving straight apart: they
    # have not *come* within r_s, and the prediction sees them departing, so nothing happens
    half = 0.0125
    length = 0.2 - half
    jx, tr, o = run_both([[line([0, half, 0.1], [0, 0.2, 0.1])], [line([0, -half, 0.1], [0, -0.2, 0.1])]])
    expected = math.ceil(length / S0 - 1e-9)
    for row in (jx, vars(o)):
        assert row["status"] == st.OK
        assert row["end_tick"] == expected  # neither arm waited a tick
        assert row["emergency_stops"] == 0
        assert row["velocity_adjustments"] == 0 and row["adjustment_updates"] == 0
    assert not tr["estop"].any()
    assert [e for e in o.events if e[1] in ("estop", "slow")] == []
    assert jx["min_separation_m"] == pytest.approx(2 * half)


@pytest.mark.parametrize("extra", [0.0, 2.0**-10])
def test_goal_within_safety_radius_of_a_done_arm_fails_planning(extra):
    # Arm 2 is DONE at its start; arm 1's leg ends r_s + extra short of it. Dyadic lengths, so
    # the distance is exactly r_s when extra = 0: "within r_s" includes it (≤), no replan can
    # end there and the trial ends planning_failed at the tick-0 prediction. Just beyond r_s,
    # the leg is replanned around a sphere of radius r_s (here a straight path to the goal).
    r_s = 2.0**-5
    p = P.replace(safety_radius=r_s)
    done_at = np.array([0.0, 0.0, 0.125])
    goal = done_at - [r_s + extra, 0.0, 0.0]
    asked = []

    def straight(req):
        asked.append(req)
        return np.stack([req.start, req.goal])

    jx, tr, o = run_both([[line([-0.25, 0.0, 0.125], goal)], [done_at[None, :]]], p, replanner=straight)
    if extra == 0.0:
        for row in (jx, vars(o)):
            assert row["status"] == st.PLANNING_FAILED
            assert row["end_tick"] == 0
            assert row["path_recalculations"] == 0
        assert asked == []
    else:
        for row in (jx, vars(o)):
            assert row["status"] == st.OK
            assert row["path_recalculations"] == 1
        assert asked and all(r.kind == "done_arm" and r.size == pytest.approx(r_s) for r in asked)
