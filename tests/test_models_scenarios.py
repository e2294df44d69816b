"""Comparison models (docs/model.md §7) and stress scenarios (docs/model.md §9)."""

import numpy as np
import pytest

from bivo_jax import batch, core
from bivo_jax import status as st
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import simulate, trace
from bivo_jax.scenarios import (
    build_double_intersection,
    classify_double_intersection,
    crossings,
    double_intersection_paths,
    segment_distance,
)
from bivo_jax.scene import DEFAULT_SCENE, trial_rng
from bivo_jax.tasks import PICK_AND_PLACE, TrialTask, pick_and_place_endpoints, stack_tasks

P = Params()


def hand_task(objects):
    """Pick-and-place with given objects and straight legs in the default scene."""
    sc = DEFAULT_SCENE
    obj = np.asarray(objects, float)
    legs = [np.stack([a, b]) for a, b in pick_and_place_endpoints(np.asarray(sc.homes), np.asarray(sc.bowl), obj)]
    return TrialTask(PICK_AND_PLACE, np.asarray(sc.homes), legs, np.ones(len(legs), bool), objects=obj,
                     obstacles=sc.obstacles)


def run_model(task, model, p=P):
    fin, (tr,) = trace(stack_tasks([task]), p, obstacles=DEFAULT_SCENE.obstacles, cfg=batch.SimConfig(model=core.coordination.MODELS[model]))
    o = simulate_trial(task, p, model=model, trace=True)
    return fin, tr, o


def test_hcsm_bowl_lock_makes_one_arm_wait_exactly_until_the_other_drop_ends():
    # one object per arm, on its own side, equally far from both homes: both grab at the same tick
    task = hand_task([[0.0, 0.05, 0.033], [0.0, -0.05, 0.033]])
    fin, tr, o = run_model(task, "hcsm")
    assert fin["status"][0] == st.OK and o.status == st.OK
    # arm 1 takes the bowl first (arm 1 before arm 2 within a tick); arm 2 waits at its object
    pos2 = tr["pos"][:, 1]
    obj2 = np.asarray(task.objects[1])
    at_obj = np.linalg.norm(pos2 - obj2, axis=1) < 1e-9
    leave = int(np.nonzero(at_obj)[0][-1]) + 1  # first tick arm 2 has left its object
    # arm 1's drop: it arrives at the bowl, pauses pause_ticks, and the lock is free on the tick it leaves
    bowl = np.asarray(DEFAULT_SCENE.bowl)
    at_bowl = np.nonzero(np.linalg.norm(tr["pos"][:, 0] - bowl, axis=1) < 1e-9)[0]
    drop_end = int(at_bowl[0]) + P.pause_ticks
    assert at_bowl[-1] == drop_end  # arm 1 stood at the bowl until its drop ended
    assert leave == drop_end + 1  # arm 2 left on that very tick (it moves during tick drop_end)
    assert np.nonzero(at_obj)[0][0] + P.pause_ticks < drop_end - 500  # its grab had ended long before


def test_independent_fsm_counts_a_collision_that_vo_avoids_on_the_same_legs():
    # both objects on arm 1's side: the arms reach the shared bowl a moment apart
    task = hand_task([[0.0, 0.08, 0.033], [0.0, 0.04, 0.033]])
    ind, _, o_ind = run_model(task, "independent")
    vo, _, o_vo = run_model(task, "vo")
    assert ind["collisions_arm_arm"][0] >= 1 and o_ind.collisions_arm_arm == ind["collisions_arm_arm"][0]
    assert vo["collisions_arm_arm"][0] == 0 and o_vo.collisions_arm_arm == 0
    assert vo["velocity_adjustments"][0] >= 1 and ind["velocity_adjustments"][0] == 0


def test_sequential_moves_one_arm_at_a_time():
    task = hand_task([[0.0, 0.05, 0.033], [0.05, -0.05, 0.033], [0.08, 0.1, 0.033]])
    fin, tr, o = run_model(task, "sequential")
    assert fin["status"][0] == st.OK and fin["collisions_arm_arm"][0] == 0
    step = np.linalg.norm(np.diff(tr["pos"], axis=0), axis=2) > 0  # (T, 2): who moved
    assert not np.any(step[:, 0] & step[:, 1])
    assert fin["end_tick"][0] == o.end_tick


@pytest.mark.parametrize("seed", range(40))
def test_double_intersection_paths_cross_exactly_twice(seed):
    p1, p2, marks = double_intersection_paths(trial_rng(seed, seed))
    close = crossings(p1, p2, 1e-3)
    assert len(close) == 2
    for (i, j), t in zip(sorted(close), sorted(marks.tolist(), key=lambda m: 0)):
        assert segment_distance(p1[i], p1[i + 1], p2[j], p2[j + 1]) < 1e-9
    # each crossing point lies on P1 and on P2
    for m in marks:
        assert min(segment_distance(p1[i], p1[i + 1], m, m) for i in range(2)) < 1e-9
        assert min(segment_distance(p2[j], p2[j + 1], m, m) for j in range(3)) < 1e-9
    seg = lambda q: np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert np.all((seg(p1) >= 0.2) & (seg(p1) <= 1.8)) and np.all((seg(p2) >= 0.2) & (seg(p2) <= 1.8))
    np.testing.assert_array_equal(p1[0], [0, 0, 0])
    np.testing.assert_array_equal(p2[0], [0.2, 0, 0.3])


def test_double_intersection_categories():
    p = Params(detection_range=0.1, safety_radius=0.03, deadlock_box=0.1)
    tasks, initial = build_double_intersection(p, seed=3, trials=range(24))
    fin = simulate(stack_tasks(tasks), p)
    cats = classify_double_intersection(fin["marks_hit"], initial)
    assert set(cats) <= {"None", "Single", "Resolved", "Successive"}
    # a trial is None exactly when no prediction slowed an arm at a crossing
    assert np.all((cats == "None") == (fin["adjustment_updates"] == 0))
    assert len(set(cats)) >= 2  # the generator produces more than one kind of trial
    assert np.all(fin["collisions_arm_arm"] == 0)
    assert list(classify_double_intersection(np.array([0, 1, 2, 3, 1]), np.array([0, 1, 3, 1, 3]))) == [
        "None", "Single", "Resolved", "Successive", "Resolved"]
