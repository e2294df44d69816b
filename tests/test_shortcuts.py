"""The simulator's shortcuts against the long way: quiet ticks fast-forwarded
(`SimConfig.max_skip`), the bookkeeping skipped where `booking_due` is False, and the
quick predictions (`_quick_run_start`); and the state invariants the tick relies on."""

import numpy as np
import pytest
from simkit import P, retreat_straight, run

from bivo_jax import batch, core, runner
from bivo_jax import status as st
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import stack_tasks


def _prepared(trials, cfg, dtype):
    return runner._prepare(stack_tasks(trials, 8), P, DEFAULT_SCENE.obstacles, dtype, cfg, 16)


def _through_a_run(sp, cfg, tasks, state, points=40, chunk=437):
    """(state, tasks) at the ends of `points` device calls of `chunk` iterations, each
    call's replans served by `retreat_straight`."""
    for _ in range(points):
        state = batch.run_chunk(cfg, sp, tasks, state, chunk)
        state, tasks = runner._serve_replans(state, tasks, P, retreat_straight, np.arange(state.trial.t.shape[0]))
        yield state, tasks


@pytest.mark.parametrize("model", ["vo", "hcsm", "sequential"])
def test_skipped_bookkeeping_is_a_no_op(trials64, model):
    """Where `booking_due` is False, the full bookkeeping changes nothing but `booked`, and
    in a trial not running or already booked it changes nothing at all: checked on every
    trial at 40 points of a run, through leg ends, pauses, locks and turns."""
    import jax
    import jax.numpy as jnp

    cfg = batch.SimConfig(model=core.coordination.MODELS[model], max_skip=1)  # tick by tick: the 40 looks are spread over the run
    sp, tasks, cfg, state = _prepared(trials64[:32], cfg, jnp.float32)
    book = jax.jit(jax.vmap(lambda s, t: core.bookkeeping.bookkeeping(cfg, sp, t, s)))
    due_fn = jax.jit(jax.vmap(lambda s: batch.loop.booking_due(s, sp, cfg.model)))
    checked = events = 0

    def same_rows(a, b):  # field path (".sched.booked") -> per trial: is the field unchanged?
        return {jax.tree_util.keystr(path): np.asarray(x == y).reshape(32, -1).all(axis=1)
                for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b))}

    for state, tasks in _through_a_run(sp, cfg, tasks, state):
        due = np.asarray(due_fn(state))
        quiet = ~due & (np.asarray(state.trial.status) == st.RUNNING) & ~np.asarray(state.sched.booked)
        # a trial not running, or already booked this tick, comes out whole: every write
        # is masked where it is made (no select of the whole state afterwards)
        passive = (np.asarray(state.trial.status) != st.RUNNING) | np.asarray(state.sched.booked)
        for name, same in same_rows(state, book(state, tasks)).items():
            if name != ".sched.booked":
                assert same[quiet].all(), f"{model}: bookkeeping changed {name} where booking_due is False"
            assert same[passive].all(), f"{model}: bookkeeping changed {name} of a trial not running or booked"
        # and every trial made so: all booked, booked at the tick limit, or all suspended
        all_booked = state.replace(sched=state.sched.replace(booked=jnp.ones_like(state.sched.booked)))
        trial = state.trial
        at_limit = all_booked.replace(trial=trial.replace(t=jnp.full_like(trial.t, sp.max_ticks)))
        suspended = state.replace(trial=trial.replace(status=jnp.full_like(trial.status, st.SUSPENDED)))
        for how, forced in [("booked", all_booked), ("booked at the tick limit", at_limit), ("suspended", suspended)]:
            for name, same in same_rows(forced, book(forced, tasks)).items():
                assert same.all(), f"{model}: bookkeeping of {how} trials changed {name}"
        checked += int(quiet.sum())
        events += int(due.sum())
    assert checked > 500 and events > 0


def test_state_invariants_the_tick_relies_on(trials64):
    """At 40 points of a run, in every running trial: an e-stopped arm is inside an
    e-stop episode (what `emergency_stops` counts), and an arm off v0 is the slow arm of
    the active adjustment or awaits the prediction that re-anchors it (a velocity reset
    leaves the anchor to that prediction)."""
    import jax
    import jax.numpy as jnp

    off_v0_seen = estop_seen = 0
    with jax.enable_x64(True):  # the CPU's default precision, as `runner.simulate` runs it
        sp, tasks, cfg, state = _prepared(trials64[:32], batch.SimConfig(max_skip=1), jnp.float64)
        assert state.arm.s.dtype == jnp.float64
        for state, _ in _through_a_run(sp, cfg, tasks, state):
            running = np.asarray(state.trial.status) == st.RUNNING
            estop, episode = np.asarray(state.arm.estop), np.asarray(state.arm.estop_episode)
            assert not (estop & ~episode)[running].any(), "an e-stopped arm outside an e-stop episode"
            off_v0 = np.asarray(state.arm.mode) != core.types.FREE
            is_slow = np.asarray(state.pair.slow)[:, None] == np.arange(2)
            awaiting = np.asarray(state.sched.pending)[:, None]
            assert not (off_v0 & ~is_slow & ~awaiting)[running].any(), "an arm off v0 that is neither slow nor re-anchored"
            off_v0_seen += int(off_v0[running].sum())
            estop_seen += int(estop[running].sum())
    assert off_v0_seen > 0 and estop_seen > 0


@pytest.mark.parametrize("model,precision", [("vo", "float64"), ("vo", "float32"), ("independent", "float64"),
                                             ("hcsm", "float64"), ("sequential", "float64")])
def test_fast_forward_changes_no_row(trials64, model, precision):
    """Quiet ticks advanced at once (`batch.fast_forward.quiet_ticks`) give the rows of tick-by-tick
    stepping exactly, the separation minimum included; and the loop does skip."""
    import jax.numpy as jnp

    from bivo_jax import runner

    ids = np.arange(24)
    cfg = lambda k: batch.SimConfig(model=core.coordination.MODELS[model], max_skip=k)
    stepped = run(trials64[:24], ids, cfg=cfg(1), precision=precision)
    skipped = run(trials64[:24], ids, cfg=cfg(512), precision=precision)
    for key, v in stepped.items():
        np.testing.assert_array_equal(skipped[key], v, err_msg=f"{model}, {precision}: {key}")
    assert np.all(stepped["status"] != st.RUNNING)
    clocks = {}
    with runner._x64(precision):
        for k in (1, 512):
            sp, tasks, c, state = runner._prepare(stack_tasks(trials64[:24], 8), P, DEFAULT_SCENE.obstacles,
                                                  jnp.dtype(precision), cfg(k), 16)
            clocks[k] = np.asarray(batch.run_chunk(c, sp, tasks, state, 1500).trial.t).sum()
    assert clocks[512] > 1.2 * clocks[1]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_quick_predictions_are_the_predictions_they_replace(trials64, dtype):
    """Wherever `_quick_run_start` holds, the search finds a run from k = 0 and `predict`
    gives the state `_predict_now` gives, field by field; it holds often along a run. In
    float32 too (the accelerators' precision), where the margins matter."""
    cfg = batch.SimConfig()
    with runner._x64(dtype):
        _quick_predictions_match(trials64, cfg, np.dtype(dtype))


def _quick_predictions_match(trials64, cfg, dtype):
    import jax

    sp, tasks, cfg, state = _prepared(trials64, cfg, dtype)
    quick_start = jax.jit(jax.vmap(batch.quick._quick_run_start, in_axes=(0, None)))
    search = jax.jit(jax.vmap(lambda x, t: core.predict.collision_run(core.predict.predict_setup(x), t, sp)))
    predict = jax.jit(jax.vmap(lambda x, t: core.predict.predict(cfg, sp, t, x)))
    predict_now = jax.jit(jax.vmap(batch.quick._predict_now, in_axes=(0, None, 0, 0, 0)))
    seen = 0
    for state, tasks in _through_a_run(sp, cfg, tasks, state, points=25, chunk=701):
        ok, slow = quick_start(state, sp)
        ok = np.asarray(ok) & (np.asarray(state.trial.status) == st.RUNNING)
        if not ok.any():
            continue
        seen += int(ok.sum())
        found, k_first, _ = search(state, tasks)
        assert np.all(np.asarray(found)[ok]) and np.all(np.asarray(k_first)[ok] == 0)
        full = predict(state, tasks)
        quick = predict_now(state, sp, tasks.marks, ok, slow)
        for (where, a), b in zip(jax.tree_util.tree_leaves_with_path(full), jax.tree_util.tree_leaves(quick)):
            np.testing.assert_array_equal(np.asarray(a)[ok], np.asarray(b)[ok], err_msg=jax.tree_util.keystr(where))
    assert seen >= 10  # the case is common, so the check above is not vacuous


@pytest.mark.parametrize("apart,skips", [(0.0299, False), (0.035, True)])
def test_fast_forward_reads_the_ticks_own_separation(apart, skips):
    """A trial whose arms are within r_s at tick t, an arm slowed, stops that arm at tick t (step
    (3) reads tick t's positions, docs/model.md §6.8), so it is not fast-forwarded, even where
    the arms are beyond r_s from tick t+1 on as the window sees them moving (a slowed arm
    decelerating: the dense window, which begins at tick t+1). Beyond r_s the same trial skips."""
    import jax
    import jax.numpy as jnp

    from bivo_jax.batch.fast_forward import quiet_ticks
    from bivo_jax.core.velocity import velocity_aux
    from bivo_jax.tasks import scripted_task

    # arm 1 `apart` behind arm 0 on x, the two heading away from each other (2 S0 a tick)
    task = scripted_task([[np.array([[0.0, 0.0, 0.1], [0.25, 0.0, 0.1]])],
                          [np.array([[-apart, 0.0, 0.1], [-apart - 0.1, 0.0, 0.1]])]], P.tau)
    with jax.enable_x64(True):
        cfg = batch.SimConfig(max_skip=batch.FAST_FORWARD)
        sp, tasks, cfg, state = _prepared([task], cfg, jnp.float64)
        tasks, state = jax.tree.map(lambda x: x[0], (tasks, state))
        state = core.bookkeeping.bookkeeping(cfg, sp, tasks, state)  # tick 0: both legs start
        arm, mu = state.arm, jnp.asarray(0.05)
        # as a prediction of tick 0 leaves it: arm 0 slowed towards a collision point 5 cm on
        state = state.replace(
            arm=arm.replace(mode=arm.mode.at[0].set(core.types.ADJUSTED), mu=arm.mu.at[0].set(mu),
                            vf_aux=arm.vf_aux.at[0].set(velocity_aux(mu, sp))),
            pair=state.pair.replace(slow=jnp.int32(0)), sched=state.sched.replace(pending=jnp.asarray(False)))
        assert np.all(np.asarray(state.arm.phase) == core.types.MOVE) and not np.any(state.arm.estop)
        k, _ = quiet_ticks(cfg, sp, tasks, state, cfg.max_skip)
    assert (int(k) > 1) == skips, int(k)
