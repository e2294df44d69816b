"""Properties of the JAX simulator: determinism across batch sizes and chunk
lengths, no recompilation, errors as statuses, symmetry."""

import numpy as np
import pytest
from simkit import P, retreat_straight, run, straight_pick_and_place

from bivo_jax import batch, core, runner
from bivo_jax import status as st
from bivo_jax.runner import simulate
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import scripted_task, stack_tasks


@pytest.fixture(scope="module")
def rows500(trials64):
    """The 64 trials' rows, run in device calls of 500 iterations (no compaction: 64 < COMPACT_MIN)."""
    return run(trials64, np.arange(64), chunk=500)


def test_same_rows_at_batch_sizes_1_7_64_and_two_chunk_lengths(trials64):
    ids = np.arange(64)
    whole = run(trials64, ids)
    assert np.all(whole["status"] != st.RUNNING)
    # deadlocks were resolved through suspension and host replanning, so it was exercised
    assert whole["path_recalculations"].sum() > 0
    for size in (7, 1):
        n = 64 if size == 7 else 12
        parts = [run(trials64[lo : lo + size], ids[lo : lo + size]) for lo in range(0, n, size)]
        for key, v in whole.items():
            np.testing.assert_array_equal(np.concatenate([q[key] for q in parts]), v[:n], err_msg=f"{key} at batch {size}")
    other_chunk = run(trials64, ids, chunk=333)
    for key, v in whole.items():
        np.testing.assert_array_equal(other_chunk[key], v, err_msg=key)
    few_slots = run(trials64, ids, cfg=batch.SimConfig(predict_slots=1))
    for key, v in whole.items():
        np.testing.assert_array_equal(few_slots[key], v, err_msg=f"{key} with one prediction slot")
    tiers = run(trials64, ids, cfg=batch.SimConfig(predict_slots=1, slot_tiers=(1, 3, 50)))
    for key, v in whole.items():
        np.testing.assert_array_equal(tiers[key], v, err_msg=f"{key} with slot tiers 1, 3, 50")
    never = run(trials64, ids, cfg=batch.SimConfig(skip_idle_slots=-1))  # the CPU skips idle slots by default
    for key, v in whole.items():
        np.testing.assert_array_equal(never[key], v, err_msg=f"{key} with the slots' work in every iteration")
    for quick, what in ((-1, "without quick predictions"), (64, "with one quick-prediction slot")):
        other = run(trials64, ids, cfg=batch.SimConfig(quick_divisor=quick))
        for key, v in whole.items():
            np.testing.assert_array_equal(other[key], v, err_msg=f"{key} {what}")
    single = run(trials64, ids, precision="float32")  # the accelerators' precision, with and without quick slots
    for key, v in run(trials64, ids, precision="float32", cfg=batch.SimConfig(quick_divisor=-1)).items():
        np.testing.assert_array_equal(single[key], v, err_msg=f"{key} in float32 without quick predictions")
    two_ticks = run(trials64, ids, cfg=batch.SimConfig(ticks_per_iteration=3))
    for key, v in whole.items():
        np.testing.assert_array_equal(two_ticks[key], v, err_msg=f"{key} with 3 ticks per iteration")
    # the accelerators' automatic schedule (more slots, 4 motion ticks, later call ends), run here
    acc = batch.auto_schedule("gpu")
    runner.SUSPEND_SHARE = acc["suspend_share"]
    try:
        scheduled = run(trials64, ids, cfg=batch.SimConfig(slot_divisor=acc["slot_divisor"],
                                                         ticks_per_iteration=acc["ticks_per_iteration"]))
    finally:
        runner.SUSPEND_SHARE = None
    for key, v in whole.items():
        np.testing.assert_array_equal(scheduled[key], v, err_msg=f"{key} with the accelerators' schedule")


def test_automatic_precision_is_the_backends_and_explicit_values_win(monkeypatch):
    """'auto' is float64 on the CPU and float32 on any accelerator; a named precision (or
    a NumPy dtype) is kept, and an unknown one is refused naming the field."""
    import jax

    assert runner.resolve_precision("auto") == "float64"  # tests run on the CPU
    assert runner.resolve_precision(np.float32) == "float32" and runner.resolve_precision("float64") == "float64"
    for accelerator in ("gpu", "tpu"):
        monkeypatch.setattr(jax, "default_backend", lambda: accelerator)
        assert runner.resolve_precision("auto") == "float32"
        assert runner.resolve_precision("float64") == "float64"
    with pytest.raises(ValueError, match="precision = 'float16'"):
        runner.resolve_precision("float16")


def test_automatic_schedule_is_the_backends_and_explicit_values_win():
    cpu, acc = batch.auto_schedule("cpu"), batch.auto_schedule("gpu")
    assert batch.auto_schedule("tpu") == acc != cpu
    cfg = batch.SimConfig()
    assert cfg.slot_divisor == 0 and cfg.ticks_per_iteration == 0  # automatic
    assert (cfg.divisor(), cfg.motion_ticks()) == (cpu["slot_divisor"], cpu["ticks_per_iteration"])  # tests run on CPU
    assert cfg.slots(1000) == -(-1000 // cpu["slot_divisor"]) and cfg.slots(3) == 1
    mine = batch.SimConfig(slot_divisor=5, ticks_per_iteration=2)
    assert (mine.divisor(), mine.motion_ticks(), mine.slots(1000)) == (5, 2, 200)
    assert batch.SimConfig(predict_slots=7).slots(1000) == 7
    assert cfg.quick_slots(1000) == -(-1000 // cpu["quick_divisor"]) and cfg.quick_slots(3) == 1
    assert batch.SimConfig(quick_divisor=-1).quick_slots(1000) == 0
    assert batch.SimConfig(quick_divisor=10).quick_slots(95) == 10
    assert cfg.skips_idle_slots() is cpu["skip_idle_slots"] is True and acc["skip_idle_slots"] is False
    assert batch.SimConfig(skip_idle_slots=-1).skips_idle_slots() is False
    assert batch.SimConfig(skip_idle_slots=1).skips_idle_slots() is True


def test_idle_slots_are_skipped_by_a_branch_only_where_configured(trials64):
    """With `skip_idle_slots`, an iteration's quick slots and its prediction slots (one tier, or
    several) each sit behind a branch of their own, whose other arm is the identity; without it, none."""
    import jax

    from bivo_jax import runner

    def branches(cfg):
        sp, tasks, cfg, state = runner._prepare(stack_tasks(trials64[:16], 8), P, DEFAULT_SCENE.obstacles,
                                                np.float32, cfg)
        jaxpr = jax.make_jaxpr(lambda s: batch.loop._iteration(cfg, sp, tasks, s))(state)
        return sum(e.primitive.name == "cond" for e in jaxpr.jaxpr.eqns), jaxpr  # the iteration's own branches

    off, _ = branches(batch.SimConfig(skip_idle_slots=-1))
    on, jaxpr = branches(batch.SimConfig(skip_idle_slots=1))
    assert on == off + 2
    tiers_off, _ = branches(batch.SimConfig(skip_idle_slots=-1, slot_tiers=(1, 4)))
    tiers_on, _ = branches(batch.SimConfig(skip_idle_slots=1, slot_tiers=(1, 4)))
    assert tiers_on == tiers_off + 1  # the quick slots' branch; each tier's own sits inside the tiers' switch
    idle = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "cond"
            and any(len(b.jaxpr.eqns) == 0 for b in e.params["branches"])]
    assert len(idle) == 2  # each skip's identity branch computes nothing


def test_second_call_does_not_recompile(trials64):
    tasks = trials64[:5]
    run(tasks, np.arange(5), chunk=500)
    size = batch.run_chunk._cache_size()
    # other parameter values, another chunk length: same compiled program
    simulate(stack_tasks(tasks, 8), P.replace(velocity_function="quadratic", reset_point="last", m=0.05),
             obstacles=DEFAULT_SCENE.obstacles, replanner=retreat_straight, chunk=700)
    assert batch.run_chunk._cache_size() == size


def test_failed_leg_is_a_status_not_a_crash():
    task = straight_pick_and_place(0)
    task.legs_ok[task.legs_ok.size - 1] = False  # bowl -> home of arm 2 did not plan
    out = run([task], np.arange(1))
    assert out["status"][0] == st.PLANNING_FAILED
    assert out["end_tick"][0] > 0


def test_nan_waypoint_is_a_numerical_error_status():
    good = scripted_task([[np.array([[0, 0.2, 0.1], [0.3, 0.2, 0.1]])], [np.array([[0, -0.2, 0.1], [0.3, -0.2, 0.1]])]], P.tau)
    bad = scripted_task([[np.array([[0, 0.2, 0.1], [0.3, 0.2, 0.1]])], [np.array([[0, -0.2, 0.1], [0.3, -0.2, 0.1]])]], P.tau)
    bad.legs[1] = np.array([[0, -0.2, 0.1], [np.nan, -0.2, 0.1]])
    out = simulate(stack_tasks([good, bad], 8), P)
    assert list(out["status"]) == [st.OK, st.NUMERICAL_ERROR]


def test_swapping_the_arms_swaps_nothing_in_the_counts():
    a = np.array([[-0.15, 0.01, 0.1], [0.2, 0.01, 0.1]])
    b = np.array([[0.0, -0.15, 0.1], [0.0, 0.13, 0.1]])
    one = simulate(stack_tasks([scripted_task([[a], [b]], P.tau), scripted_task([[b], [a]], P.tau)], 8), P)
    for key in ("status", "end_tick", "velocity_adjustments", "adjustment_updates", "emergency_stops"):
        assert one[key][0] == one[key][1], key
    assert one["velocity_adjustments"][0] >= 1


def test_straggler_compaction_changes_no_row(trials64, rows500, monkeypatch):
    """Moving the last live trials to a smaller batch (runner.COMPACT_*) leaves every row as
    it was. Without a compile ahead (the CPU) a batch shrinks to its live trials' own size;
    where the next batch's call is compiled ahead (accelerators), to the size compiled
    (1/COMPACT_FACTOR of its rows), never to a size nobody compiled. The device calls'
    rows are read from a `runner.CallLog`."""
    from bivo_jax import runner

    ids = np.arange(64)
    whole = rows500
    monkeypatch.setattr(runner, "COMPACT_MIN", 16)
    monkeypatch.setattr(runner, "COMPACT_FACTOR", 2)

    def batches(log):  # rows of each batch, in order
        rows = [c.rows for c in log.calls]
        return [n for i, n in enumerate(rows) if i == 0 or n != rows[i - 1]]

    log = runner.CallLog()
    compacted = run(trials64, ids, chunk=500, log=log)
    assert len(batches(log)) >= 3 and batches(log)[0] == 64  # it did shrink the batch, more than once
    for key, v in whole.items():
        np.testing.assert_array_equal(compacted[key], v, err_msg=key)
    monkeypatch.setattr(runner, "PRECOMPILE_STRAGGLERS", True)
    ahead = runner.CallLog()
    compiled_ahead = run(trials64, ids, chunk=500, log=ahead)
    sizes = batches(ahead)
    assert sizes == [64, 32, 16, 8][: len(sizes)] and len(sizes) >= 2, sizes
    for key, v in whole.items():
        np.testing.assert_array_equal(compiled_ahead[key], v, err_msg=f"{key}, compiled ahead")
    monkeypatch.setattr(runner, "PRECOMPILE_STRAGGLERS", None)  # the CPU's: none
    # the accelerators' stragglers: compacted batches fast-forward quiet ticks
    monkeypatch.setattr(runner, "STRAGGLER_MAX_SKIP", batch.FAST_FORWARD)
    log = runner.CallLog()
    fast = run(trials64, ids, chunk=500, log=log)
    skips = {(c.rows, c.max_skip) for c in log.calls}
    assert {k for b, k in skips if b == 64} == {1} and {k for b, k in skips if b < 64} == {batch.FAST_FORWARD}
    for key, v in whole.items():
        np.testing.assert_array_equal(fast[key], v, err_msg=f"{key}, stragglers fast-forwarded")
    assert runner._straggler_cfg(batch.SimConfig(max_skip=3)).max_skip == 3  # an explicit value wins


def test_stragglers_batch_compiled_ahead_in_the_background(trials64, monkeypatch):
    """`runner._precompile_stragglers` compiles `run_chunk` for the next compacted batch in
    another thread, with the very signature the loop then calls it with: the call on the
    compacted rows compiles nothing in the calling thread."""
    import jax

    from bivo_jax import runner

    monkeypatch.setattr(runner, "COMPACT_MIN", 16)
    monkeypatch.setattr(runner, "PRECOMPILE_STRAGGLERS", True)
    with jax.enable_x64(True):
        _precompiled_call_compiles_nothing(stack_tasks(trials64, 8), monkeypatch)


EXIT_SCRIPT = """
import atexit, json, threading
import jax
from bivo_jax import batch, core, runner
from bivo_jax.params import Params
from sweeps.gpu_throughput import RETREAT_STRAIGHT, vector_trials

gate, compiled = threading.Event(), []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: compiled.append(threading.current_thread().name)
    if name == "/jax/core/compile/backend_compile_duration" else None)


class Gated:  # batch.run_chunk, whose compile ahead waits for the gate
    def __init__(self, f):
        self.f = f

    def __call__(self, *a, **k):
        return self.f(*a, **k)

    def lower(self, *a, **k):
        gate.wait()
        return self.f.lower(*a, **k)


batch.run_chunk = Gated(batch.run_chunk)
runner.COMPACT_MIN, runner.PRECOMPILE_STRAGGLERS = 16, True
arrs, scene = vector_trials(32, 2)
fin = runner.simulate(arrs, Params(), obstacles=scene.obstacles, replanner=RETREAT_STRAIGHT, precision="float32")
alive = [t.name for t in threading.enumerate() if t.name == "bivo-precompile" and t.is_alive()]
# at exit (after the interpreter has joined the threads it waits for): was the compile ahead done?
atexit.register(lambda: print(json.dumps({"trials": len(fin["status"]), "alive_at_end": len(alive),
                                          "done_at_exit": compiled.count("bivo-precompile")}), flush=True))
gate.set()  # the compile ahead starts only now, a few milliseconds before the interpreter exits
"""


def test_a_process_ending_during_a_compile_ahead_waits_for_it():
    """A compile ahead (accelerators) may still run when `simulate` returns. The interpreter
    must wait for it: a daemon thread inside XLA when the process exits aborts it (rc 134,
    "terminate called after throwing an instance of ''"), after the results were written."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, BIVO_XLA_CACHE_DIR="off", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", EXIT_SCRIPT], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["trials"] == 32 and out["alive_at_end"] == 1  # the compile ahead outlived the run
    assert out["done_at_exit"] >= 1  # and the interpreter let it finish before exiting


def _precompiled_call_compiles_nothing(arrs, monkeypatch):
    import threading
    import warnings

    import jax

    from bivo_jax import runner

    jax.clear_caches()  # earlier tests may have compiled these shapes already
    sp, tasks, cfg, state = runner._prepare(arrs, P, DEFAULT_SCENE.obstacles, np.dtype("float64"), None, 16)
    compiled = []  # (thread, function) of every XLA compile

    def listen(name, secs, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiled.append((threading.current_thread().name, str(kw.get("fun_name"))))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            size, thread, n_dev = runner._precompile_stragglers(cfg, sp, tasks, state, 7)
            thread.join()
        assert not [w for w in caught if "float64" in str(w.message)]  # traced in this thread's precision
        assert size == 64 // runner.COMPACT_FACTOR and ("bivo-precompile", "jit(run_chunk)") in compiled
        assert n_dev == 1  # 8 rows: fewer than MIN_ROWS_PER_DEVICE for a second device
        rows = np.arange(0, 64, 64 // size).astype(np.int32)
        small_state, small_tasks = runner._take_rows(state, tasks, rows)
        del compiled[:]
        out = batch.run_chunk(runner._straggler_cfg(cfg), sp, small_tasks, small_state, 7, np.int32(3))
        jax.block_until_ready(out)
        assert not [c for c in compiled if "run_chunk" in c[1]], compiled
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert runner._precompile_stragglers(cfg, sp, small_tasks, out, 7) is None  # below COMPACT_MIN: no guess
    monkeypatch.setattr(runner, "PRECOMPILE_STRAGGLERS", None)  # the CPU's default: off
    assert runner._precompile_stragglers(cfg, sp, tasks, state, 7) is None


class LateReplanner:
    """A background replanner whose answers come late and out of order: each request's
    answer (`retreat_straight`) is ready only after 0 to 3 non-blocking `wait` calls."""

    overlaps = True

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.pending = []  # [future, request, polls left]
        self.partial = 0  # non-blocking waits that returned some answers while others were still out

    def submit(self, reqs):
        import concurrent.futures

        futures = [concurrent.futures.Future() for _ in reqs]
        self.pending += [[f, r, int(self.rng.integers(0, 4))] for f, r in zip(futures, reqs)]
        return futures

    def wait(self, futures, block):
        for item in self.pending:
            item[2] -= 1
            if item[2] < 0 or (block and item[0] in futures):
                item[0].set_result(retreat_straight(item[1]))
        self.pending = [item for item in self.pending if not item[0].done()]
        done = {f for f in futures if f.done()}
        self.partial += bool(done) and len(done) < len(futures)
        return done

    def answer(self, req, future):
        return future.result()


def test_late_background_answers_change_no_row(trials64, rows500, monkeypatch):
    """Answers that arrive calls later and out of order, while the batch shrinks
    (straggler compaction), give the rows of answers served at once."""
    ids = np.arange(64)
    at_once = rows500
    monkeypatch.setattr(runner, "COMPACT_MIN", 16)
    monkeypatch.setattr(runner, "COMPACT_FACTOR", 2)
    late = LateReplanner(seed=3)
    got = simulate(stack_tasks(trials64, 8), P, obstacles=DEFAULT_SCENE.obstacles, replanner=late, trial_ids=ids,
                   chunk=500)
    assert late.partial > 0 and not late.pending  # answers did come late, and all came
    assert at_once["path_recalculations"].sum() > 0
    for key, v in at_once.items():
        np.testing.assert_array_equal(got[key], v, err_msg=key)


def test_rows_do_not_depend_on_the_device_count(trials64, rows500, monkeypatch):
    """63 trials split over two devices (one padding row), their stragglers on two devices
    and then on one, their replans answered late in the background: every row is the
    one-device run's. The state really is split: each call's rows lie on its devices."""
    import jax

    from bivo_jax import runner

    assert jax.device_count() >= 2  # tests/conftest.py asks for two CPU devices
    monkeypatch.setattr(runner, "MIN_ROWS_PER_DEVICE", 16)
    monkeypatch.setattr(runner, "STRAGGLER_SPLIT_MIN", 16)  # compacted batches split too
    monkeypatch.setattr(runner, "COMPACT_MIN", 16)
    monkeypatch.setattr(runner, "COMPACT_FACTOR", 2)
    calls = []  # (rows, cfg.devices, devices holding the state) of every device call
    real_chunk = batch.run_chunk

    def chunk(cfg, sp, tasks, state, *a):
        calls.append((state.trial.t.shape[0], cfg.devices, len(state.trial.t.sharding.device_set)))
        return real_chunk(cfg, sp, tasks, state, *a)

    monkeypatch.setattr(batch, "run_chunk", chunk)
    late = LateReplanner(seed=5)
    got = simulate(stack_tasks(trials64[:63], 8), P, obstacles=DEFAULT_SCENE.obstacles, replanner=late,
                   trial_ids=np.arange(63), chunk=500, devices=2)
    assert late.partial > 0 and not late.pending
    assert calls[0] == (64, 2, 2)
    assert any(b < 64 and d == n == 2 for b, d, n in calls) and any(d == n == 1 for _, d, n in calls), sorted(set(calls))
    for key, v in rows500.items():
        np.testing.assert_array_equal(got[key], v[:63], err_msg=key)


def test_split_device_call_is_each_devices_rows_run_alone(trials64):
    """With the batch split over two devices, `run_chunk` runs one executable per device on
    that device's rows: the state after the call, after `lower(...).compile()`'s
    executables, and the counted variant's (one limit per device) are those of each
    device's rows run alone on one device. Both halves hold the same 64 trials."""
    import dataclasses

    import jax

    from bivo_jax import runner

    def prepared(n):
        arrs = stack_tasks(trials64[:64] * n, 8)
        return runner._prepare(arrs, P, DEFAULT_SCENE.obstacles, np.float32, batch.SimConfig())

    sp_h, tasks_h, cfg1, state_h = prepared(1)
    sp, tasks, _, state = prepared(2)
    cfg2 = dataclasses.replace(cfg1, devices=2)
    copy = lambda s: jax.tree.map(lambda x: x.copy(), s)
    split = lambda: batch.place(copy(state), 2)
    t2 = batch.place(tasks, 2)
    alone = batch.run_chunk(cfg1, sp_h, tasks_h, copy(state_h), 300)
    assert int(np.sum(np.asarray(alone.trial.t))) > 0

    def same(got):
        assert len(got.trial.t.sharding.device_set) == 2 and got.trial.t.shape == (128,)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(got)):
            np.testing.assert_array_equal(np.concatenate([np.asarray(a)] * 2), np.asarray(b))

    same(batch.run_chunk(cfg2, sp, t2, split(), 300))
    compiled = batch.run_chunk.lower(cfg2, sp, t2, split(), 300).compile()
    assert len(compiled.compiled) == 2 and compiled.cost_analysis() is not None
    same(compiled(sp, t2, split(), 300))
    # one limit per device: device 0's rows stop at their first suspension, device 1's run on
    i_stop, stop = batch.run_chunk_counted(cfg1, sp_h, tasks_h, copy(state_h), 5000, np.int32(1))
    i_on, on = batch.run_chunk_counted(cfg1, sp_h, tasks_h, copy(state_h), 5000, np.int32(10**6))
    assert int(i_stop) < int(i_on)
    i2, c2 = batch.run_chunk_counted(cfg2, sp, t2, split(), 5000, np.array([1, 10**6], np.int32))
    assert int(i2) == int(i_on)  # the most any device ran
    np.testing.assert_array_equal(np.asarray(c2.trial.t),
                                  np.concatenate([np.asarray(stop.trial.t), np.asarray(on.trial.t)]))


def test_device_quotas_and_counts():
    """Each device's call ends on its own trials' suspensions (those planned for in the
    background count where they lie); `devices` is checked with the field's name."""
    import jax

    from bivo_jax import runner

    where = np.concatenate([np.arange(10) * 3, [-1, -1]])  # 12 rows: 10 trials and two padding rows
    live = np.array([1, 1, 1, 1, 1, 1, 0, 1, 1, 1, 0, 0], bool)
    inflight = {0: None, 3: None, 6: None}  # trial positions 0, 3, 6: rows 0, 1, 2, on device 0 of 2
    np.testing.assert_array_equal(runner._quotas(2, live, where, inflight, 2), [3 + 3, 0 + 2])
    np.testing.assert_array_equal(runner._quotas(3, live, where, inflight, 4), [3 + 1, 0 + 1, 0 + 1])
    assert runner._quotas(1, live, where, inflight, 4) == 3 + 3
    assert runner.devices_for(10_000, 1) == 1
    # a compacted batch splits only from STRAGGLER_SPLIT_MIN rows (each device compiles its own)
    small, large = runner.STRAGGLER_SPLIT_MIN // 2, runner.STRAGGLER_SPLIT_MIN
    assert runner._straggler_layout(small - 3, None) == (small, 1)
    assert runner._straggler_layout(large - 3, None) == (large, jax.device_count())
    assert runner._straggler_layout(large - 3, 1) == (large, 1)
    assert runner.devices_for(2 * runner.MIN_ROWS_PER_DEVICE - 1) == 1
    assert runner.devices_for(10_000) == jax.device_count() >= 2
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ValueError, match="devices"):
            runner.devices_for(100, bad)
    with pytest.raises(ValueError, match="devices = 99"):
        runner.devices_for(100, 99)


def test_slot_tiers_serve_every_due_trial_at_once(trials64):
    """At tick 0 every trial's prediction is due: one slot serves one trial per iteration,
    tiers up to the batch serve them all in the first iteration."""
    from bivo_jax import runner

    arrs = stack_tasks(trials64[:16], 8)
    served = {}
    for tiers in ((1,), (1, 4, 16)):
        sp, tasks, cfg, state = runner._prepare(arrs, P, DEFAULT_SCENE.obstacles, np.float32,
                                                batch.SimConfig(predict_slots=1, slot_tiers=tiers))
        assert cfg.tiers(16) == tuple(sorted(set(min(16, m) for m in tiers)))
        state = batch.run_chunk(cfg, sp, tasks, state, 1)
        served[tiers] = int(np.sum(np.asarray(state.counters.predictions)))
    assert served[(1,)] == 1
    assert served[(1, 4, 16)] == 16


def test_early_stop_for_suspended_trials_changes_no_row(trials64, monkeypatch):
    """A device call that stops at the first suspended trial (runner.SUSPEND_SHARE) leaves
    every row as a call that runs its whole chunk."""
    from bivo_jax import runner

    ids = np.arange(64)
    calls = []
    real = batch.run_chunk

    def counting(*a):
        calls.append(a[-1])
        return real(*a)

    monkeypatch.setattr(batch, "run_chunk", counting)
    monkeypatch.setattr(runner, "SUSPEND_SHARE", 10**6)  # stop as soon as one trial waits
    eager = run(trials64, ids, chunk=5000)
    n_eager = len(calls)
    monkeypatch.setattr(runner, "SUSPEND_SHARE", 1)  # stop only when every live trial waits
    calls.clear()
    late = run(trials64, ids, chunk=5000)
    assert eager["path_recalculations"].sum() > 0
    assert n_eager > len(calls)  # the eager calls did stop early
    for key, v in late.items():
        np.testing.assert_array_equal(eager[key], v, err_msg=key)


def test_device_path_table_is_the_padded_legs_then_the_replan_slots(trials64):
    """`batch.to_device_tasks` pads on the device: each leg's own points then its last point
    repeated (arc lengths inf), then per arm a replan slot holding its start (0, 0, inf...),
    exactly as a NumPy fill of the table gives."""
    import jax

    arrs = stack_tasks(trials64[:5], 4)
    for w in (4, 8):
        with jax.enable_x64(True):
            tasks = batch.to_device_tasks(arrs, np.float64, w)
        b, n_leg, n = arrs.legs_pts.shape[:3]
        pts = np.empty((b, n_leg + 2, w, 3))
        pts[:, :n_leg, :n] = arrs.legs_pts
        pts[:, :n_leg, n:] = arrs.legs_pts[:, :, -1:]
        pts[:, n_leg:] = arrs.start[:, :, None]
        cum = np.full((b, n_leg + 2, w), np.inf)
        cum[:, :n_leg, :n] = arrs.legs_cum
        cum[:, n_leg:, :2] = 0.0
        np.testing.assert_array_equal(np.asarray(tasks.paths_pts), pts)
        np.testing.assert_array_equal(np.asarray(tasks.paths_cum), cum)
        assert np.asarray(tasks.paths_n)[:, n_leg:].tolist() == [[2, 2]] * b
    assert batch.to_device_tasks(arrs, np.float32, 8).paths_pts.dtype == np.float32


def test_padded_polylines_equal_one_by_one():
    """`tasks.padded_polylines` (the replan serving's batch conversion) gives bit for bit
    what `polyline_arrays(clean_polyline(p))` gives path by path, with repeated waypoints,
    one-point paths and lists mixed in."""
    from bivo_jax.tasks import clean_polyline, padded_polylines, polyline_arrays

    rng = np.random.default_rng(0)
    paths = []
    for i in range(200):
        p = rng.uniform(-1, 1, (int(rng.integers(1, 9)), 3))
        if i % 5 == 0 and len(p) > 1:
            p[1] = p[0]
        if i % 7 == 0 and len(p) > 1:
            p[-1] = p[-2]
        paths.append(p if i % 2 else p.tolist())
    pts, cum, length = padded_polylines(paths, 16)
    for j, p in enumerate(paths):
        one = polyline_arrays(clean_polyline(p), 16)
        np.testing.assert_array_equal(pts[j], one[0])
        np.testing.assert_array_equal(cum[j], one[1])
        assert length[j] == one[2]
    assert padded_polylines([], 16)[0].shape == (0, 16, 3)


def test_serving_answers_each_suspended_trial():
    """`runner._serve_replans` on 40 trials forced to ask (deadlock and DONE-arm requests,
    either arm): a failed plan ends the trial at its clock (unresolved deadlock, or planning
    failed), a plan resumes it on its arm's replan slot holding that path; the other trials
    are untouched."""
    import jax.numpy as jnp

    from bivo_jax import runner
    from bivo_jax.tasks import padded_polylines
    from sweeps.gpu_throughput import retreat_straight, vector_trials

    b = 40
    arrs, sc = vector_trials(b, P.n_objects, seed=2)
    sp, tasks, cfg, state = runner._prepare(arrs, P, sc.obstacles, np.dtype("float32"), None)
    state = batch.run_chunk(cfg, sp, tasks, state, 50)
    rows = np.arange(b)
    asks = rows % 5 != 4
    kind = np.where(rows % 3 == 0, core.types.REQ_DONE_ARM, core.types.REQ_DEADLOCK)
    arm = rows % 2
    status = state.trial.status
    state = state.replace(trial=state.trial.replace(status=jnp.where(asks, st.SUSPENDED, status).astype(status.dtype)),
                          request=state.request.replace(kind=jnp.asarray(kind, state.request.kind.dtype),
                                                        arm=jnp.asarray(arm, state.request.arm.dtype)))
    before = jax_tree_np(state)
    asked = []

    def planner(req):
        asked.append(req.trial)
        row = req.trial - 100
        assert req.kind == ("done_arm" if row % 3 == 0 else "deadlock") and req.arm == row % 2
        return None if req.trial % 7 == 0 else retreat_straight(req)

    new, new_tasks = runner._serve_replans(state, tasks, P, planner, rows + 100)
    after, paths_pts = jax_tree_np(new), np.asarray(new_tasks.paths_pts)
    assert asked == list(rows[asks] + 100)
    n_leg = arrs.legs_ok.shape[1]
    for i in rows:
        if not asks[i]:
            assert after.trial.status[i] == before.trial.status[i]
            assert after.request.n_replans[i] == before.request.n_replans[i]
        elif (i + 100) % 7 == 0:
            failed = st.PLANNING_FAILED if kind[i] == core.types.REQ_DONE_ARM else st.UNRESOLVED_DEADLOCK
            assert after.trial.status[i] == failed
            assert after.trial.end_tick[i] == before.trial.t[i]
        else:
            assert after.trial.status[i] == st.RUNNING and after.arm.path[i, arm[i]] == n_leg + arm[i]
            req_path = retreat_straight(type("R", (), dict(start=before.arm.pos[i, arm[i]].astype(float),
                                                           goal=before.arm.goal[i, arm[i]].astype(float),
                                                           center=before.arm.pos[i, 1 - arm[i]].astype(float)))())
            want = padded_polylines([req_path], paths_pts.shape[-2])[0][0]
            np.testing.assert_allclose(paths_pts[i, n_leg + arm[i]], want, rtol=1e-6, atol=1e-7)
            assert after.request.n_replans[i] == before.request.n_replans[i] + 1 and after.arm.s[i, arm[i]] == 0


def test_replan_batch_reads_as_the_requests_and_serves_arrays_as_lists():
    """`runner._read_requests` gives a `ReplanBatch`: indexed, each request carries the
    suspended row's own fields (kind, arm, position, goal, centre, sizes, seeds); and a
    replanner answering with one (m, n, 3) array leaves the state and table bit for bit
    as the same paths answered as a list."""
    import jax
    import jax.numpy as jnp

    from bivo_jax import runner
    from sweeps.gpu_throughput import RETREAT_STRAIGHT, vector_trials

    b = 24
    arrs, sc = vector_trials(b, P.n_objects, seed=5)
    sp, tasks, cfg, state = runner._prepare(arrs, P, sc.obstacles, np.dtype("float32"), None)
    state = batch.run_chunk(cfg, sp, tasks, state, 30)
    rows = np.arange(b)
    kind = np.where(rows % 3 == 0, core.types.REQ_DONE_ARM, core.types.REQ_DEADLOCK)
    status = state.trial.status
    suspended = jnp.where(rows % 4 != 1, st.SUSPENDED, status).astype(status.dtype)
    state = state.replace(trial=state.trial.replace(status=suspended),
                          request=state.request.replace(kind=jnp.asarray(kind, state.request.kind.dtype),
                                                        arm=jnp.asarray(rows % 2, state.request.arm.dtype),
                                                        size=jnp.asarray(0.01 * rows, state.request.size.dtype),
                                                        n_replans=jnp.asarray(rows % 5, state.request.n_replans.dtype)))
    host = jax_tree_np(state)
    idx = np.nonzero(host.trial.status == st.SUSPENDED)[0]
    reqs, ticks = runner._read_requests(state, idx, P, idx + 1000)
    assert isinstance(reqs, runner.ReplanBatch) and len(reqs) == len(idx) == len(list(reqs))
    np.testing.assert_array_equal(ticks, host.trial.t[idx])
    for j, i in enumerate(idx):
        req, arm = reqs[j], i % 2
        assert req.kind == ("done_arm" if i % 3 == 0 else "deadlock") and req.arm == arm and req.trial == i + 1000
        assert req.seed_index == i % 5
        np.testing.assert_array_equal(req.start, host.arm.pos[i, arm].astype(float))
        np.testing.assert_array_equal(req.goal, host.arm.goal[i, arm].astype(float))
        np.testing.assert_array_equal(req.center, host.arm.pos[i, 1 - arm].astype(float))  # the other arm's position
        if req.kind == "deadlock":
            assert (req.shape, req.size) == (P.deadlock_shape, P.deadlock_box)
        else:
            assert req.shape == "sphere" and req.size == np.float32(0.01 * i)
    assert reqs[-1].trial == idx[-1] + 1000 and [r.trial for r in reqs[1:3]] == list(idx[1:3] + 1000)
    with pytest.raises(IndexError):
        reqs[len(idx)]
    whole = RETREAT_STRAIGHT.plan_many(reqs)
    assert isinstance(whole, np.ndarray) and whole.shape == (len(idx), 5, 3)
    np.testing.assert_array_equal(whole, RETREAT_STRAIGHT.plan_many(list(reqs)))
    outcomes = []
    for reqs, paths in ((reqs, whole), (list(reqs), list(whole))):
        copy = jax.tree.map(jnp.array, (state, tasks))  # `_apply_replans` donates its inputs
        outcomes.append(jax_tree_np(runner._apply_answers(*copy, idx, reqs, ticks, paths)))
    for a, c in zip(jax.tree.leaves(outcomes[0]), jax.tree.leaves(outcomes[1])):
        np.testing.assert_array_equal(a, c)
    assert np.all(outcomes[0][0].trial.status[idx] == st.RUNNING)


def jax_tree_np(tree):
    import jax

    return jax.tree.map(np.asarray, tree)


def test_serving_buckets_hold_every_count_in_few_sizes():
    """`runner._bucket` pads any count of suspended trials to a size that holds it, drawn
    from BUCKET_MIN × BUCKET_GROWTH^k only (each size compiles the serving once)."""
    from bivo_jax import runner

    counts = np.unique(np.r_[1:3000, np.geomspace(3000, 3e6, 400).astype(int)])
    sizes = np.array([runner._bucket(n) for n in counts])
    assert np.all(sizes >= counts) and np.all(np.diff(sizes) >= 0)
    allowed = {runner.BUCKET_MIN * runner.BUCKET_GROWTH ** k for k in range(12)}
    assert set(sizes.tolist()) <= allowed and len(set(sizes.tolist())) == 7
    assert np.all(sizes < np.maximum(counts * runner.BUCKET_GROWTH, runner.BUCKET_MIN + 1))


def test_batches_padded_to_one_size_share_one_program_and_their_rows(trials64, rows500):
    from bivo_jax.bench import compile_timer

    ids = np.arange(11)
    whole = {key: v[:11] for key, v in rows500.items()}  # the rows of one batch of 64
    first = run(trials64[:5], ids[:5], rows=7)  # compiles the 7-row program (if nothing did before)
    with compile_timer() as compiling:
        second = run(trials64[5:11], ids[5:11], rows=7)
    assert not [f for f in compiling["by_fun"] if "run_chunk" in f], compiling["by_fun"]
    for key, v in whole.items():
        np.testing.assert_array_equal(np.concatenate([first[key], second[key]]), v, err_msg=key)
    for bad in (4, 2.5, True):
        with pytest.raises(ValueError, match="rows"):
            run(trials64[:5], ids[:5], rows=bad)


def test_batch_ranges_are_the_fewest_and_as_equal_as_can_be():
    for n, most in ((10_000, 4096), (8192, 4096), (1, 4096), (4097, 4096), (7, 3), (12, 12)):
        ranges, rows = runner.batch_ranges(n, most)
        sizes = [hi - lo for lo, hi in ranges]
        assert ranges[0][0] == 0 and ranges[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
        assert len(ranges) == -(-n // most) and rows == max(sizes) <= most
        assert max(sizes) - min(sizes) <= 1
    assert runner.batch_ranges(10_000, 4096) == ([(0, 3333), (3333, 6666), (6666, 10_000)], 3334)
    assert runner.batch_ranges(0, 5) == ([], 0)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="batch_size"):
            runner.batch_ranges(10, bad)


def test_device_calls_take_the_backends_chunk_unless_given(trials64, monkeypatch):
    chunks = []
    real_chunk = batch.run_chunk
    monkeypatch.setattr(batch, "run_chunk", lambda cfg, sp, tasks, state, chunk, *a: (
        chunks.append(int(chunk)), real_chunk(cfg, sp, tasks, state, chunk, *a))[1])
    ids = np.arange(2)
    default = run(trials64[:2], ids)
    assert set(chunks) == {batch.auto_schedule("cpu")["chunk"]} and len(chunks) > 1
    chunks.clear()
    given = run(trials64[:2], ids, chunk=3000)
    assert set(chunks) == {3000}
    for key, v in default.items():
        np.testing.assert_array_equal(given[key], v, err_msg=key)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="chunk"):
            run(trials64[:2], ids, chunk=bad)


def test_a_shared_bar_shows_compiling_then_simulating(trials64):
    """A caller's `Progress` (one bar for a whole run): the first device call is labelled
    compiling, the rest simulating; finished trials are counted on it, and it is left open.
    (Batch size 1 is compiled by the first test of this module already.)"""
    import io

    from tqdm import tqdm

    from bivo_jax.progress import Progress

    text = io.StringIO()
    bar = Progress(tqdm(total=5, file=text, mininterval=0), prefix="job: ")
    run(trials64[:1], np.arange(1), progress=bar)  # the job's first trial of 5
    out = text.getvalue()
    assert out.index("job: compiling") < out.index("job: simulating") and bar.bar.n == 1
    assert "1/5" in out  # the bar is the caller's: left open, counting on
