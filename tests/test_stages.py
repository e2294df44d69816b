"""Each core stage against its counterpart in the NumPy oracle, on hand-built or random
states of one trial (the collision-run search itself: tests/test_scenes.py, against the
oracle's per-tick run)."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from simkit import straight_pick_and_place

from bivo_jax import oracle
from bivo_jax.core import coordination, velocity
from bivo_jax.core.advance import advance, refresh_segments
from bivo_jax.core.bookkeeping import bookkeeping
from bivo_jax.core.geometry import arm_point
from bivo_jax.core.predict import choose_slow_arm, predict
from bivo_jax.core.structure import Structure
from bivo_jax.core.types import ADJUSTED, DONE, FREE, MOVE, PAUSE
from bivo_jax.params import Params
from bivo_jax.runner import _prepare
from bivo_jax.tasks import PICK_AND_PLACE, scripted_task, stack_tasks

P = Params()
S0 = P.step_length


@pytest.fixture(autouse=True)
def _float64():
    """float64 throughout, as the oracle."""
    with jax.enable_x64(True):
        yield


def one(tree, i=0):
    return jax.tree.map(lambda x: x[i], tree)


def _scripted(programs, p=P):
    """(task, sp, the device task, the state at tick 0) of one scripted trial, float64."""
    task = scripted_task(programs, p.tau)
    sp, tasks, cfg, state = _prepare(stack_tasks([task], 8), p, (), jnp.float64, None)
    return task, sp, one(tasks), one(state), cfg


def line(a, b):
    return np.array([a, b], dtype=float)


# the stages compiled once for every scene of one shape (the scenes are arguments)
@functools.partial(jax.jit, static_argnums=0)
def _book(structure, sp, task, state):
    return bookkeeping(structure, sp, task, state)


@functools.partial(jax.jit, static_argnums=0)
def _book_and_predict(structure, sp, task, state):
    return predict(structure, sp, task, bookkeeping(structure, sp, task, state))


@functools.partial(jax.jit, static_argnums=0)
def _advance(structure, sp, task, state):
    return advance(structure, sp, task, state, ready=True)


@pytest.mark.parametrize("fn", list(velocity.VELOCITY_FUNCTIONS))
def test_velocity_functions_match_the_oracle_on_a_grid(fn):
    p = Params(velocity_function=fn, m=0.05, k_scale=1.3)
    with jax.enable_x64(True):
        sp, *_ = _prepare(stack_tasks([scripted_task([[line([0, 0, 0], [1, 0, 0])]] * 2, p.tau)], 8), p, (),
                          jnp.float64, None)
        mus = np.array([0.0, S0 / 2, S0, 1.5 * S0, 0.003, 0.02, 0.1])
        xs = np.arange(0, 3000, 7)
        f = jax.jit(lambda x, mu: velocity.adjusted_distance(x, mu, velocity.velocity_aux(mu, sp), sp))
        got = np.asarray(jax.vmap(lambda mu: f(jnp.asarray(xs), jnp.full(xs.shape, mu)))(jnp.asarray(mus)))
    want = np.array([[oracle.adjusted_distance(fn, int(x), float(mu), p) for x in xs] for mu in mus])
    # the oracle's quadratic is the thesis' form, a = S0 - b: it cancels ~6 digits away at mu = 0.1 m
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-15)


def test_slow_arm_choice_matches_the_oracle():
    rng = np.random.default_rng(0)
    task, sp, dtask, state, _ = _scripted([[line([0, 0, 0], [1, 0, 0])]] * 2)
    pick = jax.jit(choose_slow_arm)
    for _ in range(40):
        pos, goal = rng.uniform(-0.2, 0.2, (2, 2, 3))
        phase = rng.choice([MOVE, PAUSE, DONE], 2)
        drawn = state.arm.replace(pos=jnp.asarray(pos), goal=jnp.asarray(goal), phase=jnp.asarray(phase, jnp.int32))
        got = int(pick(state.replace(arm=drawn)))
        o = oracle.Oracle(task, P)
        for a, arm in enumerate(o.arms):
            arm.pos, arm.phase, arm.path = tuple(pos[a]), int(phase[a]), oracle.Path(np.stack([pos[a], goal[a]]))
        assert got == o.choose_slow_arm()


@pytest.mark.parametrize("name", list(coordination.MODELS))
def test_first_bookkeeping_matches_the_oracle(name):
    """Tick 0 of a pick-and-place trial: claims, legs and phases under each model's hooks."""
    task = straight_pick_and_place(0)
    with jax.enable_x64(True):
        sp, tasks, cfg, state = _prepare(stack_tasks([task], 8), P, (), jnp.float64, None)
        s = _book(Structure(PICK_AND_PLACE, coordination.MODELS[name]), sp, one(tasks), one(state))
    o = oracle.Oracle(task, P, model=name)
    for a, arm in enumerate(o.arms):
        arm.pause_end = 0
    o.bookkeeping(0)
    assert [int(v) for v in s.arm.leg] == [arm.leg for arm in o.arms]
    assert [int(v) for v in s.arm.phase] == [arm.phase for arm in o.arms]
    assert [int(v) for v in s.arm.carrying] == [arm.carrying for arm in o.arms]
    assert [bool(v) for v in s.trial.claimed] == o.claimed
    assert int(s.trial.bowl_lock) == o.bowl_lock and int(s.trial.turn) == o.turn


def test_first_prediction_matches_the_oracle():
    """The response of tick 0's prediction on random crossings: slow arm, mu, collision point."""
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(12):
        a0, a1, b0, b1 = rng.uniform(-0.12, 0.12, (4, 3))
        programs = [[line(a0, a1)], [line(b0, b1)]]
        task, sp, dtask, state, cfg = _scripted(programs)
        with jax.enable_x64(True):
            s = _book_and_predict(cfg, sp, dtask, state)
        o = oracle.Oracle(task, P)
        o.bookkeeping(0)
        o.predict(0)
        assert int(s.pair.slow) == o.slow
        assert int(s.counters.predictions) == o.r.predictions
        assert int(s.counters.collisions_detected) == o.r.collisions_detected
        if o.slow >= 0:
            checked += 1
            assert float(s.arm.mu[o.slow]) == pytest.approx(o.arms[o.slow].mu, abs=1e-12)
            assert float(s.pair.c_fast) == pytest.approx(o.c_fast, abs=1e-12)  # inf: no path reset
    assert checked >= 3


# arm 0 along x, arm 1 along y, both through the origin
CROSS = [[line([-0.1, 0, 0.1], [0.1, 0, 0.1])], [line([0, -0.1, 0.1], [0, 0.1, 0.1])]]


@pytest.mark.parametrize("case", ["adjusted", "proximity", "already_within"])
def test_estop_and_hold_match_the_oracle(case):
    """Steps (3)–(5) on hand-built states near the crossing: who is stopped, who is held."""
    task, sp, dtask, state, cfg = _scripted(CROSS)
    o = oracle.Oracle(task, P)
    o.bookkeeping(0)
    with jax.enable_x64(True):
        state = _book(cfg, sp, dtask, state)
        s_arc = np.array([0.1 - 0.012, 0.1 - 0.016])  # 2 cm apart, arm 0 nearer the origin
        mu = np.array([0.0, 0.01])
        slow = {"adjusted": 1, "proximity": -1, "already_within": -1}[case]
        prev = {"adjusted": math.inf, "proximity": 0.05, "already_within": 0.025}[case]
        mode = np.array([FREE, ADJUSTED if slow == 1 else FREE])
        pos = jnp.stack([arm_point(dtask, state.arm.path[a], jnp.asarray(s_arc[a])) for a in range(2)])
        state = state.replace(arm=state.arm.replace(s=jnp.asarray(s_arc), anchor_s=jnp.asarray(s_arc),
                                                    x=jnp.zeros(2, jnp.int32), pos=pos,
                                                    mode=jnp.asarray(mode, jnp.int32), mu=jnp.asarray(mu)),
                              pair=state.pair.replace(slow=jnp.asarray(slow, jnp.int32), prev_sep=jnp.asarray(prev),
                                                      c_fast=jnp.asarray(0.2 if slow >= 0 else jnp.inf)),
                              sched=state.sched.replace(pending=jnp.asarray(False), seg_want=jnp.asarray(s_arc),
                                                        seg_due=jnp.asarray(True)))
        state = refresh_segments(state, dtask)
        new = _advance(cfg, sp, dtask, state)
    for a, arm in enumerate(o.arms):
        arm.s = arm.anchor_s = float(s_arc[a])
        arm.x, arm.mode, arm.mu = 0, int(mode[a]), float(mu[a])
        arm.pos = arm.path.at(arm.s)
    o.slow, o.c_fast, o.prev_sep, o.pending = slow, (0.2 if slow >= 0 else math.inf), prev, False
    o.tick(0)
    assert [bool(v) for v in new.arm.estop] == [arm.estop for arm in o.arms]
    assert [bool(v) for v in new.arm.held] == [arm.held for arm in o.arms]
    assert int(new.counters.emergency_stops) == o.r.emergency_stops and int(new.pair.prox_arm) == o.prox_arm
    np.testing.assert_allclose(np.asarray(new.arm.s), [arm.s for arm in o.arms], rtol=0, atol=1e-15)
    assert any(arm.estop for arm in o.arms) == (case != "already_within")
