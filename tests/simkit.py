"""Shared pieces of the simulator's tests (tests/test_sim.py, tests/test_shortcuts.py, the
oracle agreements): trials whose legs are straight, a deterministic stand-in replanner, a run
of them, and where a trial's two simulations part."""

import numpy as np

from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import simulate, trace
from bivo_jax.scene import DEFAULT_SCENE, sample_objects, trial_rng
from bivo_jax.tasks import PICK_AND_PLACE, TrialTask, pick_and_place_endpoints, stack_tasks

P = Params()


def straight_pick_and_place(trial, seed=0, p=P, scene=DEFAULT_SCENE):
    """A pick-and-place trial whose legs are straight segments (all free in the default scene)."""
    obj = sample_objects(scene, p.n_objects, trial_rng(seed, trial))
    legs = [np.stack([a, b]) for a, b in pick_and_place_endpoints(np.asarray(scene.homes), np.asarray(scene.bowl), obj)]
    return TrialTask(PICK_AND_PLACE, np.asarray(scene.homes), legs, np.ones(len(legs), bool), objects=obj,
                     obstacles=scene.obstacles)


def retreat_straight(req):
    """A deterministic stand-in replanner: back off 8 cm from the stopped arm, lift, then go."""
    away = req.start - req.center
    away = away / (np.linalg.norm(away) or 1.0)
    up = np.array([0.0, 0.0, 0.08])
    return np.stack([req.start, req.start + 0.08 * away, req.start + 0.08 * away + up, req.goal + up, req.goal])


def run(tasks, ids, **kw):
    """`runner.simulate` of `tasks` (legs padded to 8 waypoints), escapes by `retreat_straight`."""
    return simulate(stack_tasks(tasks, 8), P, obstacles=DEFAULT_SCENE.obstacles, replanner=retreat_straight,
                    trial_ids=ids, **kw)


def first_divergence(task, p, rep, i, precision):
    """(the first tick at which the oracle's and the simulator's positions of trial `task`
    differ by more than 10 µm, or the shorter run's length; the oracle's result)."""
    o = simulate_trial(task, p, rep, trace=True, trial=i)
    _, trajs = trace(stack_tasks([task], 32), p, obstacles=DEFAULT_SCENE.obstacles, replanner=rep, trial_ids=[i],
                     precision=precision)
    a, b = o.trace, trajs[0]["pos"]
    n = min(len(a), len(b))
    far = np.max(np.abs(a[:n] - b[:n]), axis=(1, 2)) > 1e-5
    return int(np.argmax(far)) if far.any() else n, o
