"""The host side of the simulator: chunks of jitted iterations, replans between them.

`simulate` runs a padded batch (`TaskArrays`) to the end: it calls the jitted
`run_chunk` repeatedly, and between chunks serves the trials that suspended
themselves to ask for a plan (a deadlock escape, or a detour around a DONE
arm). A served trial resumes with its clock unchanged, so neither the chunk
length nor the batch composition changes any trial's result (docs/model.md §11).

`trace` runs a few trials in the recording mode and returns their full
trajectories for plots.

`CallLog`, given to `simulate` as `log`, records what the run did: per device call
the trials running, the rows, loop iterations, trial-ticks advanced and seconds, and
the host's time moving the batch to the device and results off it (benchmarks).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import batch, cpu_devices
from . import status as st
from .core.arms import ArmModel, PointArms
from .core.state import other
from .core.types import COUNTERS, FREE, REQ_DEADLOCK, REQ_NONE, SimParams, State, Task
from .params import Params
from .progress import Progress, shared
from .replan import ReplanBatch, Replanner, ReplanRequest
from .tasks import TaskArrays, padded_polylines

# Every device run goes through this module: JAX's CPU backend gets one device per core
# here, before any JAX operation starts it (`bivo_jax.cpu_devices`).
cpu_devices.configure()

PRECISIONS = ("auto", "float32", "float64")


@dataclasses.dataclass(frozen=True)
class DeviceCall:
    """One device call of `simulate`, as a `CallLog` records it."""

    running: int  # trials running at its start
    rows: int  # batch rows (live trials, finished ones and padding)
    devices: int  # devices the rows were split over
    max_skip: int  # quiet ticks fast-forwarded at once (`SimConfig.max_skip`)
    iterations: int  # loop iterations it ran (split over devices: the most any device ran)
    trial_ticks: int  # ticks advanced, summed over the rows
    seconds: float  # from its dispatch until its results were ready


@dataclasses.dataclass
class CallLog:
    """What `simulate(..., log=CallLog())` did, filled in as it runs.

    With a log every device call runs `batch.run_chunk_counted` and is waited for, and the
    batch's move to the device is waited for, so that each is timed alone; no row changes.
    Without one (the default) the runner adds no waits.

    calls: one `DeviceCall` per device call, in order.
    prepare_s: seconds building the device arrays (parameters, task table, initial state).
    collect_s: seconds copying final metrics off the device into the results.
    """

    calls: list = dataclasses.field(default_factory=list)
    prepare_s: float = 0.0
    collect_s: float = 0.0

    def run_chunk(self, cfg: batch.SimConfig, sp: SimParams, tasks: Task, state: State, chunk,
                  max_suspended) -> State:
        """`batch.run_chunk`, counted and timed into `calls`."""
        t = np.asarray(state.trial.t, np.int64)
        running = int(np.sum(np.asarray(state.trial.status) == st.RUNNING))
        t0 = time.perf_counter()
        iterations, state = batch.run_chunk_counted(cfg, sp, tasks, state, chunk, max_suspended)
        iterations = int(iterations)  # waits for the call
        seconds = time.perf_counter() - t0
        ticks = int(np.asarray(state.trial.t, np.int64).sum() - t.sum())
        self.calls.append(DeviceCall(running=running, rows=len(t), devices=cfg.devices, max_skip=cfg.max_skip,
                                     iterations=iterations, trial_ticks=ticks, seconds=seconds))
        return state


def resolve_precision(precision) -> str:
    """'auto' is float64 on the CPU (as fast there, and faithful to the 1 nm and
    1 µm thresholds of docs/model.md §5–§6) and float32 on accelerators."""
    if not isinstance(precision, str):
        precision = np.dtype(precision).name
    if precision not in PRECISIONS:
        raise ValueError(f"precision = {precision!r}: must be one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "float64" if batch.backend_kind() == "cpu" else "float32"
    return precision


def _x64(precision: str):
    """float64 needs JAX's x64 mode; it is switched on for the simulation only."""
    return jax.enable_x64(precision == "float64")


def _prepare(arrs: TaskArrays, params: Params, obstacles: Sequence, dtype, cfg: Optional[batch.SimConfig],
             slot_waypoints: int = 32, arms: Optional[ArmModel] = None):
    from .scene import Box, Sphere

    boxes = [o for o in obstacles if isinstance(o, Box)]
    spheres = [o for o in obstacles if isinstance(o, Sphere)]
    sp = SimParams.build(params, boxes, spheres, dtype, arms=arms if arms is not None else PointArms())
    tasks = batch.to_device_tasks(arrs, dtype, slot_waypoints)
    cfg = cfg or batch.SimConfig(mode=arrs.mode)
    if cfg.mode != arrs.mode:
        cfg = dataclasses.replace(cfg, mode=arrs.mode)
    state = batch.init_batch(tasks, sp, cfg.mode)
    return sp, tasks, cfg, state


def _read_requests(state: State, rows: np.ndarray, params: Params,
                   trials: np.ndarray) -> tuple[Sequence[ReplanRequest], np.ndarray]:
    """The requests of suspended batch rows `rows` (trial ids `trials`), as a `ReplanBatch`
    ([] for no rows), and their clocks."""
    m = len(rows)
    if m == 0:
        return [], np.zeros(0, np.int64)
    padded_rows = np.full(_bucket(m), rows[0], np.int32)
    padded_rows[:m] = rows
    host = {k: v[:m] for k, v in jax.device_get(_requests(state, padded_rows)).items()}
    arms = host["arm"].astype(np.int64)
    at = np.arange(m)
    batch = ReplanBatch(
        deadlock=host["kind"] == REQ_DEADLOCK, arm=arms, start=host["pos"][at, arms].astype(float),
        goal=host["goal"][at, arms].astype(float), center=host["center"].astype(float),
        size=host["size"].astype(float), seed_index=host["n_replans"].astype(np.int64),
        trial=np.asarray(trials, np.int64)[:m], params=params)
    return batch, host["t"].astype(np.int64)


# The host's serving of suspended trials after each device call is reported as a
# `jax.monitoring` duration event (seconds from the call's end to the trials' resumption):
# what `bench.serving_timer` listens to.
SERVING_EVENT = "/bivo/runner/serve_duration"


def _reports_serving(serve):
    @functools.wraps(serve)
    def timed(state, *args):
        jax.block_until_ready(state)  # the device call before it ran asynchronously: not serving time
        t0 = time.perf_counter()
        try:
            return serve(state, *args)
        finally:
            jax.monitoring.record_event_duration_secs(SERVING_EVENT, time.perf_counter() - t0)

    return timed


@_reports_serving
def _serve_replans(state: State, tasks: Task, params: Params, replanner: Optional[Replanner],
                   trial_ids: np.ndarray) -> tuple[State, Task]:
    """Plan for every suspended trial on the host (and wait), then resume or end it."""
    idx = np.nonzero(np.asarray(state.trial.status) == st.SUSPENDED)[0]
    if len(idx) == 0:
        return state, tasks
    reqs, ticks = _read_requests(state, idx, params, trial_ids[idx])
    if replanner is None:
        paths = [None] * len(reqs)
    elif hasattr(replanner, "plan_many"):
        paths = replanner.plan_many(reqs)
    else:
        paths = [replanner(r) for r in reqs]
    return _apply_answers(state, tasks, idx, reqs, ticks, paths)


def _apply_answers(state: State, tasks: Task, idx: np.ndarray, reqs: Sequence[ReplanRequest],
                   ticks: np.ndarray, paths: Sequence[Optional[np.ndarray]]) -> tuple[State, Task]:
    """Resume suspended rows `idx` on their new paths (row L + arm of the task table),
    or end them where the answer is None (or longer than the table's rows)."""
    if len(idx) == 0:
        return state, tasks
    w = tasks.paths_pts.shape[-2]
    dtype = tasks.paths_pts.dtype
    n_req = len(idx)
    rows_ = np.arange(n_req)
    if isinstance(reqs, ReplanBatch):
        arms, deadlock = reqs.arm, reqs.deadlock
    else:
        arms = np.array([r.arm for r in reqs], np.int64)
        deadlock = np.array([r.kind == "deadlock" for r in reqs], bool)
    if isinstance(paths, np.ndarray) and paths.ndim == 3:  # a path for every request, all of one length
        ok = rows_ if paths.shape[1] <= w else rows_[:0]
        ok_paths = paths[ok]
    else:
        ok = np.array([j for j, path in enumerate(paths) if path is not None and len(path) <= w], np.int64)
        ok_paths = [paths[j] for j in ok]
    fail = np.setdiff1d(rows_, ok)
    unresolved = deadlock[fail]  # a deadlock with no escape; else planning failed
    ok_pts, ok_cum, ok_len = padded_polylines(ok_paths, w)
    upd = {
        "ok_idx": idx[ok], "ok_arm": arms[ok], "pts": ok_pts, "cum": ok_cum, "len": ok_len,
        "start": ok_pts[:, 0], "n": np.sum(np.isfinite(ok_cum), axis=1),
        "fail_idx": idx[fail], "fail_status": np.where(unresolved, st.UNRESOLVED_DEADLOCK, st.PLANNING_FAILED),
        "fail_tick": np.asarray(ticks)[fail], "fail_unres": unresolved.astype(np.int32),
    }
    b = state.trial.t.shape[0]
    size = _bucket(len(idx))

    def padded(values, shape, dtype_, fill=0):
        out = np.full((size,) + shape, fill, dtype_)
        if len(values):
            out[: len(values)] = np.asarray(values, dtype_).reshape((len(values),) + shape)
        return out

    np_dtype = np.dtype(dtype)
    state, tasks = _apply_replans(
        state, tasks,
        padded(idx, (), np.int32, b),
        padded(upd["ok_idx"], (), np.int32, b), padded(upd["ok_arm"], (), np.int32),
        padded(upd["pts"], (w, 3), np_dtype), padded(upd["cum"], (w,), np_dtype, np.inf),
        padded(upd["n"], (), np.int32, 2), padded(upd["len"], (), np_dtype), padded(upd["start"], (3,), np_dtype),
        padded(upd["fail_idx"], (), np.int32, b), padded(upd["fail_status"], (), np.int32),
        padded(upd["fail_tick"], (), np.int32), padded(upd["fail_unres"], (), np.int32),
    )
    return state, tasks


@jax.jit
def _requests(state: State, rows) -> dict:
    """The request fields of batch rows `rows` (padded to a `_bucket` length: one compile per bucket).
    The volume's centre is the other arm's position (`Request`)."""
    req = state.request
    arm, pos = req.arm[rows], state.arm.pos[rows]
    center = jnp.take_along_axis(pos, other(arm)[:, None, None], axis=1)[:, 0]
    return dict(kind=req.kind[rows], arm=arm, center=center,
                size=req.size[rows], pos=pos, goal=state.arm.goal[rows], t=state.trial.t[rows],
                n_replans=req.n_replans[rows])


# Padded lengths of the serving's index arrays: BUCKET_MIN × 4^k. Each bucket compiles
# `_requests` and `_apply_replans` once; padding costs little (dropped scatter rows, a few
# hundred kilobytes of host arrays), a compile far more (0.3-0.4 s each on the CPU).
BUCKET_MIN = 1024
BUCKET_GROWTH = 4


def _bucket(n: int) -> int:
    """Padded length of the index arrays of `_requests` and `_apply_replans`, so that they
    compile once per bucket rather than once per count of suspended trials."""
    size = BUCKET_MIN
    while size < n:
        size *= BUCKET_GROWTH
    return size


@functools.partial(jax.jit, donate_argnames=("state", "tasks"))
def _apply_replans(state: State, tasks: Task, req_idx, ok_idx, ok_arm, pts, cum, n, length, start, fail_idx,
                   fail_status, fail_tick, fail_unres) -> tuple[State, Task]:
    """The device side of `_apply_answers`. Index arrays are padded with B (out of
    range: those updates are dropped). Trials `req_idx` had a request answered; trials
    `ok_idx` resume on the new path in their arm's replan slot; trials `fail_idx` end. The state and
    the task table are donated: at 10^6 trials the table is ~15 GB in float32, and a copy per
    device call would double the peak memory."""
    n_leg = tasks.legs_ok.shape[1]
    drop = dict(mode="drop")
    req = state.request
    state = state.replace(request=req.replace(n_replans=req.n_replans.at[req_idx].add(1, **drop),
                                              kind=req.kind.at[req_idx].set(REQ_NONE, **drop)))
    tasks = dataclasses.replace(
        tasks,
        paths_pts=tasks.paths_pts.at[ok_idx, n_leg + ok_arm].set(pts, **drop),
        paths_cum=tasks.paths_cum.at[ok_idx, n_leg + ok_arm].set(cum, **drop),
        paths_n=tasks.paths_n.at[ok_idx, n_leg + ok_arm].set(n, **drop),
        paths_len=tasks.paths_len.at[ok_idx, n_leg + ok_arm].set(length, **drop),
    )
    arm = state.arm
    state = state.replace(
        arm=arm.replace(
            path=arm.path.at[ok_idx, ok_arm].set(n_leg + ok_arm, **drop),
            path_len=arm.path_len.at[ok_idx, ok_arm].set(length, **drop),
            s=arm.s.at[ok_idx, ok_arm].set(0, **drop),
            anchor_s=arm.anchor_s.at[ok_idx, ok_arm].set(0, **drop),
            x=arm.x.at[ok_idx, ok_arm].set(0, **drop),
            mode=arm.mode.at[ok_idx, ok_arm].set(FREE, **drop),
            mu=arm.mu.at[ok_idx, ok_arm].set(0, **drop),
            pos=arm.pos.at[ok_idx, ok_arm].set(start, **drop),
        ),
        trial=state.trial.replace(status=state.trial.status.at[ok_idx].set(st.RUNNING, **drop)),
        sched=state.sched.replace(
            seg_lo=state.sched.seg_lo.at[ok_idx, ok_arm].set(jnp.inf, **drop),  # a new path: its segments are looked up
            seg_hi=state.sched.seg_hi.at[ok_idx, ok_arm].set(-jnp.inf, **drop),
            pending=state.sched.pending.at[ok_idx].set(True, **drop)),
        counters=state.counters.replace(
            path_recalculations=state.counters.path_recalculations.at[ok_idx].add(1, **drop)),
    )
    return state.replace(
        trial=state.trial.replace(status=state.trial.status.at[fail_idx].set(fail_status, **drop),
                                  end_tick=state.trial.end_tick.at[fail_idx].set(fail_tick, **drop)),
        counters=state.counters.replace(
            unresolved_deadlocks=state.counters.unresolved_deadlocks.at[fail_idx].set(fail_unres, **drop)),
    ), tasks


def simulate(
    arrs: TaskArrays,
    params: Params,
    *,
    obstacles: Sequence = (),
    replanner: Optional[Replanner] = None,
    trial_ids: Optional[np.ndarray] = None,
    cfg: Optional[batch.SimConfig] = None,
    chunk: Optional[int] = None,
    precision="auto",
    progress=False,
    desc: str = "simulating",
    max_waypoints: int = 16,
    devices: Optional[int] = None,
    rows: Optional[int] = None,
    arms: Optional[ArmModel] = None,
    log: Optional[CallLog] = None,
) -> dict[str, np.ndarray]:
    """Run every trial of a batch to its end; return the final per-trial metrics.

    precision: "auto" (float64 on CPU, float32 on GPU), "float32" or "float64".
    progress: True for a bar of its own (labelled `desc`), or a `bivo_jax.progress.Progress`
      to count finished trials on and show the phase (compiling, simulating) in.
    chunk: the most loop iterations of one device call (None: the backend's, `batch.AUTO_SCHEDULE`).
      A trial that suspends itself for a replan waits for the end of its call, so on the CPU,
      where a call's end costs little, calls are short. No row depends on it.
    devices: the most devices of JAX's default backend to split the batch over (None: all
    of them; `devices_for` says how many a batch gets). No row depends on it.
    rows: the batch's rows, at least the trials (None: as many as the trials); the rest are
      inert. Batches of different sizes given one `rows` run one compiled program (a
      compile takes seconds on the CPU). No row of the results depends on it.
    arms: the arm model (`core.arms`; None: point arms, docs/model.md). A model's own metrics
      (e.g. `core.mjx_arms.MjxArms`' volumetric columns) are more keys of the result.
    log: a `CallLog` to record every device call and the host's prepare and collect times
      in (None: nothing recorded, and no waits added). No row depends on it.
    """
    precision = resolve_precision(precision)
    with _x64(precision):
        return _simulate(arrs, params, obstacles, replanner, trial_ids, cfg, chunk, precision, progress, desc,
                         max_waypoints, devices, rows, arms, log)


def _simulate(arrs, params, obstacles, replanner, trial_ids, cfg, chunk, precision, progress, desc, max_waypoints,
              devices=None, rows=None, arms=None, log=None):
    dtype = jnp.dtype(precision)
    params.validate()
    chunk = batch.auto_schedule()["chunk"] if chunk is None else chunk
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk = {chunk!r}: must be a positive number of iterations")
    check_devices(devices)
    if rows is not None and (isinstance(rows, bool) or not isinstance(rows, (int, np.integer))
                             or rows < arrs.n_trials):
        raise ValueError(f"rows = {rows!r}: must be a whole number of batch rows, at least the "
                         f"{arrs.n_trials} trials")
    rows = arrs.n_trials if rows is None else int(rows)
    trial_ids = np.arange(arrs.n_trials) if trial_ids is None else np.asarray(trial_ids)
    t0 = time.perf_counter()
    sp, tasks, cfg, state = _prepare(arrs, params, obstacles, dtype, cfg, max_waypoints, arms)
    if log is not None:
        jax.block_until_ready((sp, tasks, state))
        log.prepare_s += time.perf_counter() - t0
    run_chunk = batch.run_chunk if log is None else log.run_chunk
    where = np.arange(arrs.n_trials)  # batch row -> trial position (-1: padding)
    cfg, state, tasks, where = _split(cfg, state, tasks, where, devices_for(rows, devices), rows)
    bar = shared(progress) or (Progress.start(arrs.n_trials, desc) if progress else None)
    results: dict[str, np.ndarray] = {}
    finished = 0
    live = where >= 0
    share = SUSPEND_SHARE or batch.auto_schedule()["suspend_share"]
    overlap = _overlaps(replanner)
    inflight: dict[int, tuple] = {}  # trial position -> (request, its clock, future): planning meanwhile
    ahead = _precompile_stragglers(cfg, sp, tasks, state, chunk, devices, counted=log is not None)
    if bar is not None:
        bar.phase("compiling")  # the first call compiles (unless this program was compiled before)
    while True:
        state = run_chunk(cfg, sp, tasks, state, chunk, _quotas(cfg.devices, live, where, inflight, share))
        if overlap:
            state, tasks = _serve_overlapped(state, tasks, params, replanner, trial_ids, where, inflight)
        else:
            state, tasks = _serve_replans(state, tasks, params, replanner, trial_ids[np.maximum(where, 0)])
        state, tasks = batch.place(state, cfg.devices), batch.place(tasks, cfg.devices)
        status = np.asarray(state.trial.status)
        live = (status == st.RUNNING) | (status == st.SUSPENDED)
        now = arrs.n_trials - int(np.sum(live & (where >= 0)))
        if bar is not None:
            bar.phase("simulating")
            bar.advance(now - finished)
            bar.postfix(tick=int(np.max(np.asarray(state.trial.t))))
        finished = now
        if now == arrs.n_trials:
            break
        n_live = int(live.sum())
        # stragglers: carry on with the live trials only (a smaller batch). Where its call was
        # compiled ahead, the batch has the size compiled, and stays as it is until that compile is done
        # (on an accelerator a compile takes seconds, the rest of the stragglers' iterations often less)
        if (len(where) >= COMPACT_MIN and n_live * COMPACT_FACTOR <= len(where)
                and (ahead is None or not ahead[1].is_alive())):
            _collect(results, state, where, ~live, arrs.n_trials, log)
            keep = np.nonzero(live)[0]
            size, n_dev = _straggler_layout(n_live, devices)
            if ahead is not None and ahead[0] > size:
                size, n_dev = ahead[0], ahead[2]
            pad = np.full(size - len(keep), np.nonzero(~live)[0][0])  # finished rows: inert
            state, tasks = _take_rows(state, tasks, np.concatenate([keep, pad]).astype(np.int32))
            where = np.concatenate([where[keep], np.full(len(pad), -1)])
            live = live[keep]
            live = np.concatenate([live, np.zeros(len(pad), bool)])
            cfg = dataclasses.replace(_straggler_cfg(cfg), devices=n_dev)
            state, tasks = batch.place(state, n_dev), batch.place(tasks, n_dev)
            ahead = _precompile_stragglers(cfg, sp, tasks, state, chunk, devices, counted=log is not None)
    if bar is not None and shared(progress) is None:
        bar.close()
    _collect(results, state, where, np.ones(len(where), bool), arrs.n_trials, log)
    return results


def batch_ranges(n_trials: int, most: int) -> tuple[list[tuple[int, int]], int]:
    """Trials [0, n_trials) in the fewest batches of at most `most` trials, of sizes as equal
    as can be: ([lo, hi) of each batch, the rows of the largest). Given to `simulate` as
    `rows`, that size lets every batch run the same compiled program."""
    for name, v in (("n_trials", n_trials), ("batch_size", most)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (0 if name == "n_trials" else 1):
            raise ValueError(f"{name} = {v!r}: must be a whole number" + (" >= 0" if name == "n_trials" else " >= 1"))
    if n_trials == 0:
        return [], 0
    k = -(-int(n_trials) // int(most))
    bounds = [i * int(n_trials) // k for i in range(k + 1)]  # sizes differ by at most one
    return list(zip(bounds[:-1], bounds[1:])), -(-int(n_trials) // k)


MIN_ROWS_PER_DEVICE = 64  # a batch is split over no more devices than gives each this many rows


def check_devices(devices) -> None:
    """A clear error for a `devices` that is neither None nor a positive whole number."""
    if devices is None:
        return
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"devices = {devices!r}: must be a positive whole number of devices, or None for all")


def devices_for(rows: int, devices: Optional[int] = None) -> int:
    """How many devices a batch of `rows` is split over: at most `devices` (None: every
    device of JAX's default backend; more than it has is an error), and at most one per
    `MIN_ROWS_PER_DEVICE` rows."""
    check_devices(devices)
    available = jax.device_count()
    if devices is not None and devices > available:
        raise ValueError(f"devices = {devices}: JAX's default backend ({jax.default_backend()}) has {available}")
    most = available if devices is None else int(devices)
    return max(1, min(most, int(rows) // MIN_ROWS_PER_DEVICE))


def _split(cfg: batch.SimConfig, state: State, tasks: Task, where: np.ndarray, n_dev: int,
           rows: int = 0):
    """The batch padded to at least `rows` rows and to a multiple of `n_dev` (padding: copies
    of row 0 marked finished, which do nothing) and placed on `n_dev` devices."""
    cfg = dataclasses.replace(cfg, devices=n_dev)
    target = max(len(where), int(rows))
    extra = target - len(where) + (-target % n_dev)
    if extra:
        idx = np.concatenate([np.arange(len(where)), np.zeros(extra, np.int64)]).astype(np.int32)
        state, tasks = _take_rows(state, tasks, idx)
        status = state.trial.status
        state = state.replace(trial=state.trial.replace(
            status=jnp.where(jnp.arange(len(idx)) >= len(where), st.OK, status).astype(status.dtype)))
        where = np.concatenate([where, np.full(extra, -1)])
    return cfg, batch.place(state, n_dev), batch.place(tasks, n_dev), where


def _quotas(n_dev: int, live: np.ndarray, where: np.ndarray, inflight: dict, share: int):
    """The device call's `max_suspended`: it ends early once a share of the trials live at
    its start newly waits for a replan (the trials planned for in the background already
    wait); split over devices, each device's own count of each."""
    if n_dev <= 1:
        return np.int32(len(inflight) + max(1, -(-int(np.sum(live)) // share)))
    per = len(where) // n_dev
    on = np.arange(len(where)) // per
    waiting = np.zeros(n_dev, np.int64)
    if inflight:
        n_valid = int(np.sum(where >= 0))
        rows = np.searchsorted(where[:n_valid], np.fromiter(inflight, np.int64, len(inflight)))
        waiting = np.bincount(on[rows], minlength=n_dev)
    local = np.bincount(on[live], minlength=n_dev)
    return (waiting + np.maximum(1, -(-local // share))).astype(np.int32)


# A compacted batch of fewer rows than this runs on one device: split, each device would
# compile an executable of its own (`batch.run_chunk`), about 7 s more on the 2-core CPU, for
# a batch whose remaining iterations take a fraction of a second there.
STRAGGLER_SPLIT_MIN = 16384


def _straggler_layout(n_live: int, devices: Optional[int]) -> tuple[int, int]:
    """(rows, devices) of the compacted batch for `n_live` live trials."""
    size = _batch_size(n_live)
    n_dev = devices_for(size, devices) if size >= STRAGGLER_SPLIT_MIN else 1
    return -(-size // n_dev) * n_dev, n_dev


@jax.jit
def _take_rows(state: State, tasks: Task, rows) -> tuple[State, Task]:
    """Batch rows `rows` of the state and the task table (one compile per pair of sizes,
    not one per field)."""
    return jax.tree.map(lambda x: x[rows], (state, tasks))


def _overlaps(replanner) -> bool:
    """Does `replanner` plan in the background (`submit`, `wait`, `answer`, `overlaps`)?"""
    return bool(getattr(replanner, "overlaps", False)) and all(
        callable(getattr(replanner, m, None)) for m in ("submit", "wait", "answer"))


@_reports_serving
def _serve_overlapped(state: State, tasks: Task, params: Params, replanner, trial_ids: np.ndarray,
                      where: np.ndarray, inflight: dict) -> tuple[State, Task]:
    """Hand new requests to a background replanner and resume the trials whose answers are in.

    The next device call runs while the requests are planned: a suspended trial
    stands still, so when its answer is applied changes no row (docs/model.md §11), only
    the wall time. Blocks for every outstanding answer once no more trials run
    than wait (a device call for a handful of trials costs as much as one for
    the whole batch).
    """
    status = np.asarray(state.trial.status)
    suspended = np.nonzero(status == st.SUSPENDED)[0]
    new = suspended[~np.isin(where[suspended], np.fromiter(inflight, np.int64, len(inflight)))]
    if len(new):
        reqs, ticks = _read_requests(state, new, params, trial_ids[where[new]])
        for pos, req, tick, future in zip(where[new].tolist(), reqs, ticks, replanner.submit(reqs)):
            inflight[pos] = (req, tick, future)
    if not inflight:
        return state, tasks
    block = int(np.sum(status == st.RUNNING)) <= len(inflight)
    done = replanner.wait([f for _, _, f in inflight.values()], block=block)
    positions = [pos for pos, (_, _, f) in inflight.items() if f in done]
    if not positions:
        return state, tasks
    answered = [inflight.pop(pos) for pos in positions]
    n_valid = int(np.sum(where >= 0))  # `where` is increasing on its valid prefix
    rows = np.searchsorted(where[:n_valid], positions).astype(np.int64)
    if not np.array_equal(where[np.minimum(rows, n_valid - 1)], positions):
        raise RuntimeError("background replans: answered trials are no longer in the batch")
    reqs = [a[0] for a in answered]
    paths = [replanner.answer(req, f) for req, _, f in answered]
    return _apply_answers(state, tasks, rows, reqs, np.array([a[1] for a in answered]), paths)


# Once at most 1/COMPACT_FACTOR of a batch of at least COMPACT_MIN rows still
# runs, the live trials move to a batch of the next power of two. A trial's
# result never depends on its batch (docs/model.md §11), so this only saves time.
COMPACT_FACTOR = 8
COMPACT_MIN = 256
# A device call stops once 1/SUSPEND_SHARE of the trials that were live at its start
# are suspended: they idle until the host serves them, and every iteration costs the
# same whether they advance or not. None: the backend's (`batch.AUTO_SCHEDULE`).
SUSPEND_SHARE: Optional[int] = None
# Quiet ticks fast-forwarded at once (`SimConfig.max_skip`) in the batches of stragglers,
# where a configuration left at tick by tick (max_skip 1) has point arms; None: the
# backend's (`batch.AUTO_SCHEDULE`: on accelerators a compacted batch is latency-bound,
# and fast-forward cut its iterations 3-9 fold in CPU runs of that schedule; on the CPU
# its compile costs more than it saves). 1: tick by tick throughout. No row depends on
# it (tests/test_sim.py).
STRAGGLER_MAX_SKIP: Optional[int] = None


# Compile the device call of the next compacted batch in a background thread while the
# batch runs, at 1/COMPACT_FACTOR of its size (the most its live trials can be when it
# shrinks, so every compaction then takes that size, once the compile is done);
# None: the backend's (`batch.AUTO_SCHEDULE`: on accelerators the host's cores are idle
# meanwhile, on the CPU they run the batch).
PRECOMPILE_STRAGGLERS: Optional[bool] = None


def _batch_size(n_live: int) -> int:
    """Rows of the compacted batch for `n_live` live trials: a power of two, at least 8."""
    return max(8, 1 << (int(n_live) - 1).bit_length())


def _precompile_stragglers(cfg: batch.SimConfig, sp: SimParams, tasks: Task, state: State,
                           chunk: int, devices: Optional[int] = None,
                           counted: bool = False) -> Optional[tuple[int, threading.Thread, int]]:
    """Start compiling `batch.run_chunk` (`run_chunk_counted` where `counted`: a `CallLog`'s)
    for the next compacted batch of this one (see PRECOMPILE_STRAGGLERS): (its size, the
    compiling thread, its devices), or None. The loop compacts to that size once the thread
    is done; if its compile failed, the call compiles then."""
    on = PRECOMPILE_STRAGGLERS if PRECOMPILE_STRAGGLERS is not None else batch.auto_schedule()["precompile_stragglers"]
    b = state.trial.t.shape[0]
    lower = getattr(batch.run_chunk_counted if counted else batch.run_chunk, "lower", None)
    if not on or lower is None or b < COMPACT_MIN:
        return None
    size, n_dev = _straggler_layout(b // COMPACT_FACTOR, devices)
    sharding = batch.batch_sharding(n_dev)
    rows = lambda x: jax.ShapeDtypeStruct((size,) + x.shape[1:], x.dtype, weak_type=getattr(x, "weak_type", False),
                                          sharding=sharding)
    limit = np.int32(0) if n_dev == 1 else np.zeros(n_dev, np.int32)
    args = (dataclasses.replace(_straggler_cfg(cfg), devices=n_dev), sp, jax.tree.map(rows, tasks),
            jax.tree.map(rows, state), chunk, limit)

    x64 = jax.config.jax_enable_x64  # a thread starts with the global value, not this context's

    def compile_():
        try:
            with jax.enable_x64(x64):
                lower(*args).compile()
        except Exception:  # noqa: BLE001 - the call itself then compiles what it needs
            pass

    # not a daemon: the interpreter waits for it at exit, where a daemon thread still inside
    # XLA's compiler would abort the process (rc 134) after its results were written
    thread = threading.Thread(target=compile_, name="bivo-precompile", daemon=False)
    thread.start()
    return size, thread, n_dev


def _straggler_cfg(cfg: batch.SimConfig) -> batch.SimConfig:
    """The configuration of a compacted batch (see STRAGGLER_MAX_SKIP)."""
    skip = STRAGGLER_MAX_SKIP or batch.auto_schedule()["straggler_max_skip"]
    if cfg.max_skip == 1 and skip > 1:
        return dataclasses.replace(cfg, max_skip=skip)
    return cfg


def _collect(results: dict, state: State, where: np.ndarray, rows: np.ndarray, n: int,
             log: Optional[CallLog] = None) -> None:
    """Copy the final metrics of batch rows `rows` into `results` (indexed by trial position);
    the time it took goes into `log.collect_s`."""
    t0 = time.perf_counter()
    sel = rows & (where >= 0)
    if not sel.any():
        return
    metrics = final_metrics(state)
    for k, v in metrics.items():
        if k not in results:
            results[k] = np.zeros(n, v.dtype)
        results[k][where[sel]] = v[sel]
    if log is not None:
        log.collect_s += time.perf_counter() - t0


def final_metrics(state: State) -> dict[str, np.ndarray]:
    host = jax.device_get(state)
    out = {"status": np.asarray(host.trial.status, np.int64), "end_tick": np.asarray(host.trial.end_tick, np.int64)}
    for c in COUNTERS:
        out[c] = np.asarray(getattr(host.counters, c), np.int64)
    out["min_separation_m"] = np.asarray(host.pair.min_separation, np.float64)
    out["marks_hit"] = np.asarray(host.trial.marks_hit, np.int64)
    for k, v in host.samples.items():  # the arm model's own metrics (`core.arms`): none for point arms
        if not k.startswith("_"):
            out[k] = np.asarray(v, np.float64 if np.asarray(v).dtype.kind == "f" else np.int64)
    return out


def trace(
    arrs: TaskArrays,
    params: Params,
    *,
    obstacles: Sequence = (),
    replanner: Optional[Replanner] = None,
    trial_ids: Optional[np.ndarray] = None,
    cfg: Optional[batch.SimConfig] = None,
    chunk: int = 2048,
    precision="auto",
    max_ticks: Optional[int] = None,
    max_waypoints: int = 16,
    arms: Optional[ArmModel] = None,
) -> tuple[dict[str, np.ndarray], list[dict[str, np.ndarray]]]:
    """Simulate a few trials recording every tick: (final metrics, one trajectory dict per trial).

    Each trajectory has t (T,), pos (T, 2, 3) at the start of each tick after
    bookkeeping, phase (T, 2); and after the tick's motion: slow (T,), estop
    (T, 2), held (T, 2) and the running counters.
    Memory grows with trials × ticks: meant for a handful of trials.
    """
    precision = resolve_precision(precision)
    with _x64(precision):
        return _trace(arrs, params, obstacles, replanner, trial_ids, cfg, chunk, jnp.dtype(precision), max_ticks,
                      max_waypoints, arms)


def _trace(arrs, params, obstacles, replanner, trial_ids, cfg, chunk, dtype, max_ticks, max_waypoints, arms=None):
    trial_ids = np.arange(arrs.n_trials) if trial_ids is None else np.asarray(trial_ids)
    sp, tasks, cfg, state = _prepare(arrs, params, obstacles, dtype, cfg, max_waypoints, arms)
    records = []
    limit = max_ticks if max_ticks is not None else params.max_ticks + 1
    while True:
        state, rec = batch.trace_chunk(cfg, sp, tasks, state, chunk)
        records.append(jax.device_get(rec))
        state, tasks = _serve_replans(state, tasks, params, replanner, trial_ids)
        status = np.asarray(state.trial.status)
        if np.all((status != st.RUNNING) & (status != st.SUSPENDED)) or np.min(np.asarray(state.trial.t)) > limit:
            break
    cat = {k: np.concatenate([r[k] for r in records], axis=0) for k in records[0]}
    trajs = []
    for i in range(arrs.n_trials):
        v = cat["valid"][:, i]
        trajs.append({k: cat[k][v, i] for k in cat if k != "valid"})
    return final_metrics(state), trajs
