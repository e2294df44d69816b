"""`bivo bench`: the measurements of issue 4, taken side by side in one run.

| part        | what is measured                                                           |
|-------------|----------------------------------------------------------------------------|
| `simulator` | per batch size B: compile time, steady-state trial-ticks/s, trials/s,      |
|             | tick efficiency, bytes of state and of task table per trial, peak memory   |
| `oracle`    | the NumPy oracle's trial-ticks/s on the first K trials of the same batch,  |
|             | run before and again after the simulator rows; the simulator/oracle ratio  |
|             | at every B, against the two runs together                                  |
| `planning`  | plans/s per planner x scene x workers x shortcut x cache (cold, warm)      |
| `e2e`       | one pick-and-place cell, split into planning (legs, then deadlock          |
|             | replans), simulation and reporting                                         |
| `profile`   | where one loop iteration's time goes (JAX profiler, one device, the        |
|             | largest B up to 10^4): by part of the iteration and by function            |

Methodology (docs/benchmarks.md repeats it for readers of the numbers):

* Trials are the default pick-and-place trials of seed `seed`, built with
  `api.build_pick_and_place` (every leg of the default scene is a free
  straight segment, so no OMPL) and padded with `stack_tasks` to the
  production waypoint capacity. At most `unique_trials` distinct trials are
  built; a larger B repeats them (tiled on the device), because sampling and
  stacking 10^6 trials on the host takes longer than simulating them.
* Simulator timings drive the jitted core directly: `runner._prepare`, then
  `batch.run_chunk` compiled ahead of time (`.lower().compile()`, which is the
  compile time), a warm-up of `warmup` iterations that drains the tick-0
  prediction burst, then `iterations` iterations in chunks of `chunk`, each
  call closed by `block_until_ready`. trial-ticks = the sum over trials of
  the advance of their clocks `state.trial.t` (a trial waiting for a prediction slot,
  suspended or finished does not advance). Between chunks suspended trials are
  served by `runner._serve_replans` with `stand_in_replanner` (deterministic,
  no OMPL), whose host time is reported apart (`serve_s`).
* trials/s: for B <= `full_run_max` the same batch is run again from tick 0 to
  its last trial by the production loop, `runner.simulate` (same stand-in
  replanner; the executable compiled above is reused from JAX's cache), and
  trials/s = B / its wall time; otherwise trial-ticks/s / (mean ticks of a
  finished trial, from the largest full run, else from the oracle trials),
  marked `estimated`. The full run is then repeated with everything compiled:
  its wall time, trial-ticks/s and ratio to the oracle (`warm_*`) are what a
  sweep's later cells see, where trials wait for prediction slots at the bowl
  (the steady state is measured before the arms meet there), and whether its
  rows equal the first run's.
* Peak memory is the process-wide maximum so far (host RSS from `getrusage`,
  device `peak_bytes_in_use`); sizes run in increasing order.

Public API: `BenchSettings`, `run_benchmark(settings) -> dict` (the report),
the parts `bench_simulator`, `bench_oracle`, `bench_planning`, `bench_e2e`, `bench_profile`,
`evaluate_targets`, `format_report`, `write_markdown`, and `main(argv)` /
`add_arguments` + `run_from_args` for the CLI. Nothing here is jitted; JAX and
OMPL are imported inside the functions so that `bivo --help` stays light.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import gc
import hashlib
import json
import math
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional, Sequence

DEFAULT_SIZES = (100, 1000, 10_000)
QUICK_SIZES = (4, 16)
MAX_SIZE = 10_000_000
DEFAULT_OUT = Path("runs/bench/bench.json")
DEFAULT_DOC = Path("docs/benchmarks.md")
SCHEMA = 1

# Issue 4's targets (measured here, never asserted in a test).
TARGET_CPU_TICKS = 5e6  # trial-ticks/s at 10^4 trials, 2 CPU cores
TARGET_CPU_ORACLE_RATIO = 300.0
TARGET_GPU_TICKS = 5e8  # trial-ticks/s at >= 10^5 trials
TARGET_GPU_MILLION_S = 60.0  # 10^6 trials simulated within
TARGET_PLANNING_FRACTION = 0.5  # of the end-to-end time of the 10^4-trial cell
TARGET_STATE_BYTES = 4096

MARK_MACHINES_BEGIN = "<!-- bench:machines:begin -->"
MARK_MACHINES_END = "<!-- bench:machines:end -->"


@dataclasses.dataclass(frozen=True)
class BenchSettings:
    """What one `bivo bench` run measures.

    Attributes:
      sizes: batch sizes B of the simulator part, run in increasing order.
      precision: "auto" (float64 on CPU, float32 on GPU), "float32" or "float64".
      iterations: steady-state loop iterations measured per B.
      warmup: iterations run (and timed apart) before them.
      chunk: iterations per device call in the steady state.
      full_run_max: batches up to this size are also run to their end.
      unique_trials: distinct trials built; larger batches repeat them.
      oracle_trials: trials (the first ones) the NumPy oracle runs.
      seed: sweep seed of the trials.
      waypoints: waypoint capacity of the padded legs (None: PlannerSettings().max_waypoints).
      planning: run the planning part; plan_requests: start/goal pairs per case;
      plan_workers: worker counts tried.
      e2e: run the end-to-end part; e2e_trials, e2e_batch: its trials and batch size;
      e2e_workers: planning processes (None: automatic).
      e2e_max_iterations: the RRT* iteration budget of the cell's plans, legs and escapes
      (`PlannerSettings.max_iterations`; None: its default). An escape around the deadlock
      box never meets the cost threshold and spends the whole budget, so this sets the
      escapes' cost, on which the planning share turns; it changes the cell's paths and rows.
      e2e_rewiring: RRT*'s neighbourhood in the cell's plans (`PlannerSettings.rewiring`,
      "k_nearest" or "radius"; None: its default); it changes the cell's paths and rows.
      max_skip: `SimConfig.max_skip` of the simulator part.
      devices: the most devices a simulator batch is split over (`runner.devices_for`;
      None: all of the default backend's, as `runner.simulate` does).
      profile: run the profile part (where an iteration's time goes, `bench_profile`);
      profile_iterations, profile_warmup: its traced iterations and those before them.
    """

    sizes: tuple[int, ...] = DEFAULT_SIZES
    precision: str = "auto"
    iterations: int = 2000
    warmup: int = 256
    chunk: int = 500
    full_run_max: int = 1000
    unique_trials: int = 10_000
    oracle_trials: int = 20
    seed: int = 0
    waypoints: Optional[int] = None
    planning: bool = True
    plan_requests: int = 20
    plan_workers: tuple[int, ...] = (1, 2)
    e2e: bool = True
    e2e_trials: int = 10_000
    e2e_batch: int = 4096
    e2e_workers: Optional[int] = None
    e2e_max_iterations: Optional[int] = None
    e2e_rewiring: Optional[str] = None
    max_skip: int = 1  # SimConfig.max_skip (1: tick by tick, the default)
    devices: Optional[int] = None
    profile: bool = True
    profile_iterations: int = 50
    profile_warmup: int = 300

    def __post_init__(self):
        sizes = tuple(sorted({int(b) for b in self.sizes}))
        if not sizes or sizes[0] < 1 or sizes[-1] > MAX_SIZE:
            raise ValueError(f"sizes = {self.sizes!r}: must be batch sizes in [1, {MAX_SIZE}]")
        object.__setattr__(self, "sizes", sizes)
        for name, lo in [("iterations", 1), ("warmup", 0), ("chunk", 1), ("full_run_max", 0), ("unique_trials", 1),
                         ("oracle_trials", 0), ("plan_requests", 1), ("e2e_trials", 1), ("e2e_batch", 1),
                         ("max_skip", 0), ("profile_iterations", 1), ("profile_warmup", 0)]:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} = {v!r}: must be an integer >= {lo}")
        if self.e2e_max_iterations is not None or self.e2e_rewiring is not None:
            self.e2e_planner()  # PlannerSettings' own check, under this field's name
        if self.devices is not None and (isinstance(self.devices, bool) or not isinstance(self.devices, int)
                                         or self.devices < 1):
            raise ValueError(f"devices = {self.devices!r}: must be an integer >= 1, or None for all")
        if self.precision not in ("auto", "float32", "float64"):
            raise ValueError(f"precision = {self.precision!r}: must be auto, float32 or float64")
        if not self.plan_workers or any(int(w) < 1 for w in self.plan_workers):
            raise ValueError(f"plan_workers = {self.plan_workers!r}: must be integers >= 1")

    def e2e_planner(self):
        """The `PlannerSettings` of the end-to-end cell: the defaults, with `e2e_max_iterations`
        and `e2e_rewiring` where given."""
        from planners import PlannerSettings

        planner = PlannerSettings()
        for name, field, what in [("e2e_max_iterations", "max_iterations", "a planner budget"),
                                  ("e2e_rewiring", "rewiring", "a rewiring neighbourhood")]:
            value = getattr(self, name)
            if value is None:
                continue
            try:
                planner = planner.replace(**{field: value})
            except ValueError as exc:
                raise ValueError(f"{name} = {value!r}: not {what} ({exc}); "
                                 f"None keeps the planner's default") from None
        return planner

    @classmethod
    def quick(cls, **changes) -> "BenchSettings":
        """Tiny sizes for tests and smoke runs: seconds, not minutes (plus compiles)."""
        base = dict(sizes=QUICK_SIZES, iterations=200, warmup=64, chunk=100, full_run_max=16, unique_trials=16,
                    oracle_trials=2, plan_requests=2, plan_workers=(1,), e2e_trials=50, e2e_batch=50,
                    profile_iterations=10, profile_warmup=20)
        base.update(changes)
        return cls(**base)


# ---- small helpers --------------------------------------------------------------------


def _log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def _host_peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)  # bytes on macOS, KiB on Linux


def _device_memory() -> dict[str, Optional[int]]:
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # some backends do not implement it
        stats = {}
    return {"device_peak_bytes": stats.get("peak_bytes_in_use"), "device_bytes_in_use": stats.get("bytes_in_use")}


def _tree_bytes(tree) -> int:
    import jax

    return int(sum(leaf.nbytes for leaf in jax.tree.leaves(tree)))


def _file_digest(path: Path) -> Optional[str]:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    except OSError:
        return None


def _code_digest(*packages: Path) -> Optional[str]:
    """One digest of the Python files of `packages` (their names and contents, in order)."""
    files = sorted(f for p in packages for f in p.glob("*.py"))
    if not files:
        return None
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.parent.name}/{f.name}".encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def _git(*args: str) -> Optional[str]:
    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.rstrip("\n") if out.returncode == 0 else None


def command_line(argv: Optional[Sequence[str]] = None) -> str:
    """This process's command line, as the user would retype it."""
    argv = list(sys.argv if argv is None else argv)
    prog = Path(argv[0]).name if argv else "bivo"
    prog = {"cli.py": "python -m bivo_jax.cli", "bench.py": "python -m bivo_jax.bench"}.get(prog, prog)
    return shlex.join([prog, *argv[1:]]).replace(shlex.quote(prog), prog, 1)


def environment() -> dict[str, Any]:
    """Machine, software and code identity of this run."""
    import jax
    import numpy as np

    from .machine import machine_label

    dev = jax.devices()[0]
    backend = jax.default_backend()
    cpu = os.cpu_count() or 1
    pkg = Path(__file__).resolve().parent
    try:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    except Exception:
        jaxlib_version = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": command_line(),
        "argv": list(sys.argv),
        "machine": {
            "label": machine_label(dev.device_kind, backend, cpu),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": cpu,
            "backend": backend,
            "device_kind": dev.device_kind,
            "device_count": jax.device_count(),
            "load_average_start": load,
        },
        "software": {
            "python": platform.python_version(),
            "jax": jax.__version__,
            "jaxlib": jaxlib_version,
            "numpy": np.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),  # incl. what bivo_jax.cpu_devices added
        },
        "code": {
            "git_commit": (_git("rev-parse", "--short", "HEAD") or "").strip() or None,
            # the simulator's and the planners' code (planning and the end-to-end cell run planners/)
            "git_dirty": sorted(line[3:] for line in (_git("status", "--porcelain", "--", str(pkg),
                                                           str(pkg.parent / "planners")) or "").splitlines()),
            "simulator_sha256": _code_digest(pkg / "core", pkg / "batch"),
            "runner_py_sha256": _file_digest(pkg / "runner.py"),
        },
    }


def stand_in_replanner(req):
    """A deterministic, OMPL-free escape for timing: back off 8 cm horizontally from
    the avoided point, rise 8 cm, cross above the goal, descend onto it.

    Used by the simulator and the oracle parts alike, so both serve the same
    requests with the same paths and the host planner's cost stays out of the
    simulator's numbers (the e2e part uses the real `HostReplanner`).
    """
    import numpy as np

    start, goal = np.asarray(req.start, float), np.asarray(req.goal, float)
    away = start - np.asarray(req.center, float)
    away[2] = 0.0
    norm = float(np.linalg.norm(away))
    away = away / norm if norm > 0 else np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 0.08])
    back = start + 0.08 * away
    return np.stack([start, back, back + up, goal + up, goal])


# ---- 1. the simulator -----------------------------------------------------------------


def build_trials(n: int, seed: int = 0, waypoints: Optional[int] = None, params=None, scene=None):
    """The first n default pick-and-place trials of `seed`: (list of TrialTask, TaskArrays, build s)."""
    from planners import PlannerSettings

    from .api import build_pick_and_place
    from .params import Params
    from .scene import DEFAULT_SCENE
    from .tasks import stack_tasks

    params = params or Params()
    scene = scene or DEFAULT_SCENE
    planner = PlannerSettings()
    t0 = time.perf_counter()
    tasks = build_pick_and_place(scene, params, seed=seed, trials=range(n), planner=planner, workers=1, cache=None,
                                 progress=False)
    arrs = stack_tasks(tasks, waypoints or planner.max_waypoints)
    return tasks, arrs, time.perf_counter() - t0


def _finished(state) -> "Any":
    import numpy as np

    from . import status as st

    s = np.asarray(state.trial.status)
    return (s != st.RUNNING) & (s != st.SUSPENDED)


def _prepare_like_simulate(runner, arrs, params, obstacles, dtype, cfg=None):
    """`runner._prepare` with the replan-slot capacity `runner.simulate` uses, so that the
    executable compiled here is the one `simulate` then finds in JAX's cache."""
    import inspect

    sim_default = inspect.signature(runner.simulate).parameters.get("max_waypoints")
    n_params = len(inspect.signature(runner._prepare).parameters)
    if sim_default is not None and n_params >= 6:
        return runner._prepare(arrs, params, obstacles, dtype, cfg, sim_default.default)
    return runner._prepare(arrs, params, obstacles, dtype, cfg)


class _CountingReplanner:
    """Wraps a replanner to count the requests it serves."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def __call__(self, req):
        self.calls += 1
        return self.inner(req)


def compile_timer():
    """Context manager: the seconds JAX spends tracing, lowering and compiling inside
    the block (from its monitoring events), in the yielded dict's "s"; per jitted
    function, [compiles, seconds] in its "by_fun" (the XLA backend compiles only)."""
    import contextlib

    import jax

    @contextlib.contextmanager
    def timer():
        box = {"s": 0.0, "by_fun": {}}

        def on_event(name, secs, **kwargs):
            if name.startswith("/jax/core/compile/"):
                box["s"] += secs
            if name == "/jax/core/compile/backend_compile_duration":
                entry = box["by_fun"].setdefault(str(kwargs.get("fun_name", "?")), [0, 0.0])
                entry[0] += 1
                entry[1] += secs

        jax.monitoring.register_event_duration_secs_listener(on_event)
        try:
            yield box
        finally:
            jax.monitoring.unregister_event_duration_listener(on_event)

    return timer()


def serving_timer():
    """Context manager: the seconds the host spends serving suspended trials inside
    `runner.simulate` (its `runner.SERVING_EVENT` monitoring events), in the yielded dict's
    "s", and the device calls served, in its "calls"."""
    import contextlib

    import jax

    from .runner import SERVING_EVENT

    @contextlib.contextmanager
    def timer():
        box = {"s": 0.0, "calls": 0}

        def on_event(name, secs, **kwargs):
            if name == SERVING_EVENT:
                box["s"] += secs
                box["calls"] += 1

        jax.monitoring.register_event_duration_secs_listener(on_event)
        try:
            yield box
        finally:
            jax.monitoring.unregister_event_duration_listener(on_event)

    return timer()


def bench_simulator(arrs, batch: int, settings: BenchSettings, params=None, obstacles=None, replanner=None) -> dict:
    """Throughput, compile time and memory of the jitted simulator at batch size `batch`.

    arrs: TaskArrays of the distinct trials; the batch is their first `batch`
    rows, or them repeated when `batch` exceeds their count (on the device for
    the steady state, on the host for the full run).

    Steady state: the core driven directly (`runner._prepare`, `batch.run_chunk`
    compiled ahead of time). Full run (batch <= settings.full_run_max): the
    production loop, `runner.simulate`, from tick 0 to the last trial, its
    straggler handling included; the executable compiled here is reused from
    JAX's cache, recompiles for smaller straggler batches are not.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from . import runner
    from .batch import SimConfig, place, run_chunk
    from . import status as st
    from .params import Params
    from .scene import DEFAULT_SCENE

    params = params or Params()
    obstacles = DEFAULT_SCENE.obstacles if obstacles is None else obstacles
    replanner = replanner or stand_in_replanner
    precision = runner.resolve_precision(settings.precision)
    dtype = jnp.dtype(precision)
    n_unique = arrs.n_trials
    row: dict[str, Any] = {"batch": batch, "precision": precision, "distinct_trials": min(batch, n_unique)}
    with jax.enable_x64(precision == "float64"):
        base = arrs.take(np.arange(batch)) if batch <= n_unique else arrs
        t0 = time.perf_counter()
        cfg = SimConfig(mode=base.mode, max_skip=settings.max_skip)
        sp, tasks, cfg, state = _prepare_like_simulate(runner, base, params, obstacles, dtype, cfg)
        row["max_skip"] = cfg.max_skip
        if batch > n_unique:
            idx = jnp.arange(batch) % n_unique
            tasks = jax.tree.map(lambda x: x[idx], tasks)
            state = jax.tree.map(lambda x: x[idx], state)
        row["state_bytes_per_trial"] = _tree_bytes(state) / batch
        row["task_bytes_per_trial"] = _tree_bytes(tasks) / batch
        # split over devices as `runner.simulate` splits it (padding rows are finished trials)
        n_dev = runner.devices_for(batch, settings.devices)
        cfg, state, tasks, _ = runner._split(cfg, state, tasks, np.arange(batch), n_dev)
        row["devices"] = n_dev
        jax.block_until_ready((tasks, state))
        row["prepare_s"] = time.perf_counter() - t0
        row["predict_slots"] = cfg.slots(batch) if hasattr(cfg, "slots") else None
        row["motion_ticks_per_iteration"] = cfg.motion_ticks() if hasattr(cfg, "motion_ticks") else None
        trial_ids = np.arange(batch)

        t0 = time.perf_counter()
        compiled = run_chunk.lower(cfg, sp, tasks, state, settings.chunk).compile()
        row["compile_s"] = time.perf_counter() - t0
        try:
            cost = compiled.cost_analysis()
            cost = cost[0] if isinstance(cost, (list, tuple)) else cost
            row["cost_flops_per_iteration_body"] = float(cost.get("flops")) if cost and "flops" in cost else None
        except Exception:
            row["cost_flops_per_iteration_body"] = None

        def advance(state, tasks, n):
            """n loop iterations on the device, then host serving: (state, tasks, device s, serve s, ticks, slots)."""
            t_before = np.asarray(state.trial.t).astype(np.int64)
            running = int(np.sum(np.asarray(state.trial.status) == st.RUNNING))
            t0 = time.perf_counter()
            state = compiled(sp, tasks, state, n)
            jax.block_until_ready(state)
            dt = time.perf_counter() - t0
            ticks = int(np.sum(np.asarray(state.trial.t).astype(np.int64) - t_before))
            t0 = time.perf_counter()
            state, tasks = runner._serve_replans(state, tasks, params, replanner, trial_ids)
            state, tasks = place(state, n_dev), place(tasks, n_dev)
            return state, tasks, dt, time.perf_counter() - t0, ticks, running * n

        # Warm-up: the executable's first run and the tick-0 burst, when every
        # trial wants a prediction and there are only slots(B) prediction slots.
        state, tasks, dt, _, ticks, _ = advance(state, tasks, max(1, settings.warmup))
        row["warmup_iterations"] = max(1, settings.warmup)
        row["warmup_s"] = dt
        row["warmup_trial_ticks_per_s"] = ticks / dt if dt > 0 else None

        steady = {"device_s": 0.0, "serve_s": 0.0, "ticks": 0, "slots": 0, "iterations": 0}
        while steady["iterations"] < settings.iterations and not np.all(_finished(state)):
            n = min(settings.chunk, settings.iterations - steady["iterations"])
            state, tasks, dt, serve, ticks, slots = advance(state, tasks, n)
            for k, v in (("device_s", dt), ("serve_s", serve), ("ticks", ticks), ("slots", slots), ("iterations", n)):
                steady[k] += v
        row["steady_iterations"] = steady["iterations"]
        row["steady_device_s"] = steady["device_s"]
        row["steady_serve_s"] = steady["serve_s"]
        row["trial_ticks"] = steady["ticks"]
        dev_s, all_s = steady["device_s"], steady["device_s"] + steady["serve_s"]
        row["trial_ticks_per_s"] = steady["ticks"] / dev_s if dev_s > 0 and steady["ticks"] else None
        row["trial_ticks_per_s_with_host"] = steady["ticks"] / all_s if all_s > 0 and steady["ticks"] else None
        row["iterations_per_s"] = steady["iterations"] / dev_s if dev_s > 0 else None
        # Ticks per (running trial x iteration): below 1 where trials waited for a
        # prediction slot (or were suspended mid-chunk), above 1 with quiet ticks fast-forwarded.
        row["tick_efficiency"] = steady["ticks"] / steady["slots"] if steady["slots"] else None
        del state, tasks
        gc.collect()

        row["full_run"] = None
        if batch <= settings.full_run_max:
            full_arrs = base if batch <= n_unique else arrs.take(np.arange(batch) % n_unique)
            def full_run():
                counting = _CountingReplanner(replanner)
                with serving_timer() as serving:
                    t0 = time.perf_counter()
                    final = runner.simulate(full_arrs, params, obstacles=obstacles, replanner=counting,
                                            trial_ids=np.arange(batch), precision=precision, cfg=cfg,
                                            devices=settings.devices)  # it splits the batch itself
                    wall = time.perf_counter() - t0
                return final, wall, serving, counting

            final, wall, serving, counting = full_run()
            end = np.asarray(final["end_tick"]).astype(np.int64)
            status = np.asarray(final["status"])
            # again, every executable compiled: what a sweep's later cells cost
            again, warm_wall, _, _ = full_run()
            same = (np.array_equal(np.asarray(again["end_tick"]), end)
                    and np.array_equal(np.asarray(again["status"]), status))
            k = max(settings.oracle_trials, 0)
            row["full_run"] = {
                "wall_s": wall,
                "serve_s": serving["s"],
                "device_calls": serving["calls"],
                "replans_served": counting.calls,
                "trial_ticks": int(end.sum()),
                "trials_per_s": batch / wall if wall > 0 else None,
                "trial_ticks_per_s": float(end.sum()) / wall if wall > 0 else None,
                "warm_wall_s": warm_wall,
                "warm_trial_ticks_per_s": float(end.sum()) / warm_wall if warm_wall > 0 else None,
                "warm_same_rows": bool(same),
                "mean_ticks_per_trial": float(end.mean()),
                "max_ticks_per_trial": int(end.max()),
                "ok": int(np.sum(status == st.OK)),
                "end_tick": end.tolist()[:k],
                "status": status.astype(int).tolist()[:k],
            }
        del compiled
    gc.collect()
    row["host_peak_rss_bytes"] = _host_peak_rss_bytes()
    row.update(_device_memory())
    return row


# ---- 2. the oracle ----------------------------------------------------------------------


def bench_oracle(tasks: Sequence, params=None, replanner=None) -> dict:
    """The NumPy oracle's throughput on `tasks` (trial i of the sweep is tasks[i])."""
    from .oracle import simulate_trial
    from .params import Params

    params = params or Params()
    replanner = replanner or stand_in_replanner
    ends, statuses = [], []
    t0 = time.perf_counter()
    for i, task in enumerate(tasks):
        res = simulate_trial(task, params, replanner, trial=i)
        ends.append(int(res.end_tick))
        statuses.append(int(res.status))
    wall = time.perf_counter() - t0
    ticks = sum(ends)
    return {
        "trials": len(tasks),
        "wall_s": wall,
        "trial_ticks": ticks,
        "trial_ticks_per_s": ticks / wall if wall > 0 and ticks else None,
        "trials_per_s": len(tasks) / wall if wall > 0 and tasks else None,
        "mean_ticks_per_trial": ticks / len(tasks) if tasks else None,
        "end_tick": ends,
        "status": statuses,
    }


def combine_oracle_runs(runs: Sequence[dict]) -> dict:
    """Runs of `bench_oracle` on the same trials as one measurement: the trials' ticks over
    the runs' mean wall time (the ticks of all runs over their summed wall), each run's own
    speed under "runs", and whether every run ended every trial alike (it must: the oracle
    is deterministic)."""
    first = runs[0]
    wall = sum(r["wall_s"] for r in runs) / len(runs)
    ticks, n = first["trial_ticks"], first["trials"]
    return {
        **first,
        "wall_s": wall,
        "trial_ticks_per_s": ticks / wall if wall > 0 and ticks else None,
        "trials_per_s": n / wall if wall > 0 and n else None,
        "runs": [{"when": "before the simulator" if i == 0 else "after the simulator",
                  "wall_s": r["wall_s"], "trial_ticks_per_s": r["trial_ticks_per_s"]} for i, r in enumerate(runs)],
        "runs_same_rows": all(r["end_tick"] == first["end_tick"] and r["status"] == first["status"] for r in runs),
    }


# ---- 3. planning ------------------------------------------------------------------------


def planning_scenes():
    """The default scene, and one with a wall across the table that forces detours."""
    from .scene import DEFAULT_SCENE, Box

    wall = Box(center=(0.03, 0.0, 0.10), half_extents=(0.015, 0.25, 0.085))
    return {"default": DEFAULT_SCENE, "wall": dataclasses.replace(DEFAULT_SCENE, name="wall",
                                                                  obstacles=DEFAULT_SCENE.obstacles + (wall,))}


def planning_requests(scene_name: str, scene, n: int, seed: int = 0) -> list:
    """n seeded random start/goal pairs. In the wall scene every pair straddles the
    wall below its top, so its straight segment is blocked and OMPL must detour."""
    import numpy as np

    rng = np.random.default_rng([seed, 4, 0 if scene_name == "default" else 1])

    def draw(lo, hi):
        while True:
            p = rng.uniform(lo, hi)
            if not scene.inside_obstacle(p):
                return p

    reqs = []
    for i in range(n):
        if scene_name == "wall":
            a = draw([-0.15, -0.20, 0.04], [-0.01, 0.20, 0.15])
            b = draw([0.07, -0.20, 0.04], [0.15, 0.20, 0.15])
        else:
            a, b = draw([-0.15, -0.25, 0.04], [0.15, 0.25, 0.30]), draw([-0.15, -0.25, 0.04], [0.15, 0.25, 0.30])
        reqs.append((a, b, scene.obstacles, (scene.bounds_low, scene.bounds_high), i))
    return reqs


# the planning part's planners: OMPL's name, then "/<rewiring>" where not the default (`PlannerSettings.rewiring`)
PLANNING_CASES = ("RRTstar", "RRTstar/k_nearest", "RRTConnect")


def bench_planning(settings: BenchSettings, planners_: Sequence[str] = PLANNING_CASES) -> list[dict]:
    """plans/s for each planner x scene x shortcut x workers, cold then warm cache. A planner
    "name/rewiring" is `name` with `PlannerSettings.rewiring` = rewiring (RRT*'s neighbourhood)."""
    from planners import PlanCache, PlannerSettings, plan_batch

    rows = []
    for scene_name, scene in planning_scenes().items():
        for name in planners_:
            planner, _, rewiring = name.partition("/")
            for shortcut in (True, False):
                reqs = planning_requests(scene_name, scene, settings.plan_requests, settings.seed)
                ps = PlannerSettings(planner=planner, force_planner=not shortcut)
                ps = ps.replace(rewiring=rewiring) if rewiring else ps
                for workers in settings.plan_workers:
                    with tempfile.TemporaryDirectory(prefix="bivo-bench-cache-") as tmp:
                        cache = PlanCache(tmp)
                        for state in ("cold", "warm"):
                            t0 = time.perf_counter()
                            res = plan_batch(reqs, ps, workers=int(workers), cache=cache, progress=False)
                            wall = time.perf_counter() - t0
                            rows.append({
                                "scene": scene_name,
                                "planner": name,
                                "shortcut": shortcut,
                                "workers": int(workers),
                                "cache": state,
                                "requests": len(reqs),
                                "ompl_plans": sum(1 for r in res if r.planner not in ("straight", "") and not r.cache_hit),
                                "cache_hits": sum(1 for r in res if r.cache_hit),
                                "ok": sum(1 for r in res if r.ok),
                                "wall_s": wall,
                                "plans_per_s": len(reqs) / wall if wall > 0 else None,
                                "mean_iterations": sum(r.iterations for r in res) / max(1, len(res)),
                            })
                            _log(f"planning {scene_name}/{name} shortcut={shortcut} workers={workers} {state}: "
                                 f"{rows[-1]['plans_per_s']:.3g} plans/s")
    return rows


# ---- 4. end to end ------------------------------------------------------------------------


def bench_e2e(n_trials: int, settings: BenchSettings) -> dict:
    """One pick-and-place cell, the pieces of `bivo run` timed one by one.

    planning = legs planned up front (`build_pick_and_place`, cold temporary
    cache); replanning = the time the simulation waited for deadlock escapes
    (`HostReplanner.elapsed_s`; its planners' summed times are `replan_plan_s`),
    planned as `bivo run` plans them, across `e2e_workers` processes (None: one per
    core; with two or more, in the background while the next device call runs, so
    `replan_plan_s` can exceed the wait); simulation = `simulate` wall minus replanning
    (compiles included: `simulation_compile_s`, one set per new batch shape);
    reporting = DataFrame, summary, status counts and files.
    """
    import numpy as np
    import pandas as pd
    from planners import PlanCache

    from . import results
    from .api import HostReplanner, build_pick_and_place
    from .params import Params
    from .runner import batch_ranges, simulate
    from .scene import DEFAULT_SCENE
    from .tasks import stack_tasks

    params, scene, planner = Params(), DEFAULT_SCENE, settings.e2e_planner()
    t = {"planning_s": 0.0, "simulate_s": 0.0, "replanning_s": 0.0, "replan_plan_s": 0.0, "reporting_s": 0.0,
         "compile_s": 0.0}
    replans = 0
    frames = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bivo-bench-e2e-") as tmp:
        cache = PlanCache(Path(tmp) / "cache")
        ranges, rows = batch_ranges(n_trials, settings.e2e_batch)  # as `bivo run` batches them on the CPU
        for lo, hi in ranges:
            ids = np.arange(lo, hi)
            t0 = time.perf_counter()
            tasks = build_pick_and_place(scene, params, seed=settings.seed, trials=ids, planner=planner,
                                         workers=settings.e2e_workers, cache=cache, progress=False)
            t["planning_s"] += time.perf_counter() - t0
            replanner = HostReplanner(scene, params, settings.seed, planner, cache,
                                      workers=settings.e2e_workers or os.cpu_count() or 1)
            t0 = time.perf_counter()
            try:
                with compile_timer() as compiling:
                    final = simulate(stack_tasks(tasks, planner.max_waypoints), params, obstacles=scene.obstacles,
                                     replanner=replanner, trial_ids=ids, precision=settings.precision,
                                     devices=settings.devices, rows=rows)
            finally:
                if hasattr(replanner, "close"):
                    replanner.close()
            t["simulate_s"] += time.perf_counter() - t0
            t["compile_s"] += compiling["s"]
            t["replanning_s"] += replanner.elapsed_s
            t["replan_plan_s"] += replanner.wall_s
            replans += replanner.calls
            t0 = time.perf_counter()
            final["planning_time_s"] = np.array([task.planning_time_s for task in tasks])
            frames.append(results.to_dataframe(final, params, seed=settings.seed, trial_index=ids, scene=scene.name,
                                               model="vo"))
            t["reporting_s"] += time.perf_counter() - t0
            _log(f"e2e: {ids[-1] + 1}/{n_trials} trials, {time.perf_counter() - start:.0f} s")
        t0 = time.perf_counter()
        df = pd.concat(frames, ignore_index=True)
        summary = results.summarize(df)
        counts = results.status_counts(df)
        results.format_summary(summary, counts)
        out = Path(tmp) / "out"
        results.write_results(df, out, stem="trials")
        results.write_csv(summary, out / "summary.csv")
        results.write_csv(counts, out / "status_counts.csv")
        t["reporting_s"] += time.perf_counter() - t0
    total = time.perf_counter() - start
    simulation = t["simulate_s"] - t["replanning_s"]
    planning_all = t["planning_s"] + t["replanning_s"]
    return {
        "trials": n_trials,
        "batch": settings.e2e_batch,
        "planner_max_iterations": planner.max_iterations,
        "planner_rewiring": planner.rewiring,
        "total_s": total,
        "planning_s": t["planning_s"],
        "replanning_s": t["replanning_s"],
        "replans": replans,
        "replan_plan_s": t["replan_plan_s"],
        "replan_workers": settings.e2e_workers or os.cpu_count() or 1,
        "simulation_s": simulation,
        "simulation_compile_s": t["compile_s"],
        "reporting_s": t["reporting_s"],
        "planning_fraction": planning_all / total if total > 0 else None,
        "status_counts": {str(k): int(v) for k, v in counts.iloc[0].items()},
        "mean_completion_time_s": float(df["completion_time_s"].mean()),
    }


# ---- 5. where an iteration's time goes ------------------------------------------------------

PROFILE_MAX_BATCH = 10_000  # the profile runs at the largest size up to this (the CPU target's size)
PROFILE_TOP = 12  # functions listed


def bench_profile(arrs, settings: BenchSettings) -> dict:
    """Where one loop iteration's time goes: the JAX profiler's trace of
    `settings.profile_iterations` iterations of `batch.run_chunk` on one device (after
    `profile_warmup`), at the largest size up to `PROFILE_MAX_BATCH`, every XLA op's time
    given to the `bivo_jax` function it was traced from (`profiling.attribute`) and to the
    part of the iteration it belongs to (`profiling.STAGES`). ms are per iteration,
    summed over the attributed ops; the sum is below the iteration's wall time (the gaps
    between ops are nobody's)."""
    from . import profiling
    from .runner import resolve_precision

    batch = max([b for b in settings.sizes if b <= PROFILE_MAX_BATCH] or [min(settings.sizes)])
    precision = resolve_precision(settings.precision)
    total, by_fn, by_line, by_op = profiling.profile(arrs, batch, precision, settings.profile_iterations,
                                                     settings.profile_warmup, settings.max_skip)
    stages = profiling.by_stage(by_op, batch)
    return {
        "batch": batch,
        "precision": precision,
        "devices": 1,
        "iterations": settings.profile_iterations,
        "warmup": settings.profile_warmup,
        "ms_per_iteration": total,
        "stages": [{"stage": k, "ms": v, "share": v / total if total > 0 else None,
                    "what": profiling.STAGES[k]} for k, v in stages.items()],
        "functions": [{"function": fn, "ms": ms, "share": ms / total if total > 0 else None}
                      for fn, ms in by_fn.most_common(PROFILE_TOP)],
        "lines": [{"line": line, "function": fn, "ms": ms} for (fn, line), ms in by_line.most_common(PROFILE_TOP)],
    }


# ---- the whole run ------------------------------------------------------------------------


def run_benchmark(settings: BenchSettings) -> dict:
    """Every part of the benchmark; returns the report (JSON-serialisable)."""
    from .runner import resolve_precision

    report: dict[str, Any] = {"schema": SCHEMA, **environment()}
    report["settings"] = dataclasses.asdict(settings)
    report["precision"] = resolve_precision(settings.precision)
    start = time.perf_counter()

    n_unique = min(max(settings.sizes), settings.unique_trials)
    n_unique = max(n_unique, settings.oracle_trials)
    _log(f"building {n_unique} distinct trials (seed {settings.seed})")
    tasks, arrs, build_s = build_trials(n_unique, settings.seed, settings.waypoints)
    report["trials"] = {"distinct": n_unique, "build_s": build_s, "build_trials_per_s": n_unique / build_s,
                        "waypoints": int(arrs.waypoints), "legs": int(arrs.legs_pts.shape[1])}

    oracle_runs = []
    if settings.oracle_trials:
        _log(f"oracle: {settings.oracle_trials} trials")
        oracle_runs.append(bench_oracle(tasks[: settings.oracle_trials]))
        _log(f"oracle: {oracle_runs[0]['trial_ticks_per_s']:.3g} trial-ticks/s")

    rows = []
    for batch in settings.sizes:
        _log(f"simulator: B = {batch}")
        try:
            row = bench_simulator(arrs, batch, settings)
        except Exception as exc:  # e.g. out of memory at the largest size: keep the rest
            _log(f"simulator: B = {batch} failed: {type(exc).__name__}: {exc}")
            rows.append({"batch": batch, "precision": report["precision"], "error": f"{type(exc).__name__}: {exc}"})
            gc.collect()
            continue
        rows.append(row)
        _log(f"simulator: B = {batch}: {row['trial_ticks_per_s'] or 0:.3g} trial-ticks/s, compile {row['compile_s']:.1f} s")
    if oracle_runs and rows:
        # the same trials again after the simulator rows: the ratio's oracle speed brackets them
        # in time, so a machine that slows down or speeds up during the run biases it less
        _log("oracle: the same trials again")
        oracle_runs.append(bench_oracle(tasks[: settings.oracle_trials]))
        _log(f"oracle: {oracle_runs[1]['trial_ticks_per_s']:.3g} trial-ticks/s")
    oracle = combine_oracle_runs(oracle_runs) if oracle_runs else None
    report["oracle"] = oracle
    _fill_trials_per_s(rows, oracle)
    report["simulator"] = rows
    report["agreement"] = _agreement(rows, oracle)

    report["profile"] = None
    if settings.profile:
        _log("profile: where an iteration's time goes")
        try:
            report["profile"] = bench_profile(arrs, settings)
        except Exception as exc:  # a backend whose profiler writes no trace: keep the rest
            _log(f"profile failed: {type(exc).__name__}: {exc}")
            report["profile"] = {"error": f"{type(exc).__name__}: {exc}"}
    if settings.planning:
        _log("planning")
        report["planning"] = bench_planning(settings)
    else:
        report["planning"] = None
    if settings.e2e:
        _log(f"e2e: {settings.e2e_trials} trials")
        report["e2e"] = bench_e2e(settings.e2e_trials, settings)
    else:
        report["e2e"] = None
    report["wall_s"] = time.perf_counter() - start
    try:
        report["machine"]["load_average_end"] = list(os.getloadavg())
    except OSError:
        pass
    report["targets"] = evaluate_targets(report)
    return json.loads(json.dumps(report, default=_json_default))


def _json_default(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def _fill_trials_per_s(rows: list[dict], oracle: Optional[dict]) -> None:
    """trials/s and the oracle ratio for every row (estimated where no full run was made)."""
    full = [r for r in rows if r.get("full_run")]
    ref_ticks, ref_src = None, None
    if full:
        ref = max(full, key=lambda r: r["batch"])
        ref_ticks, ref_src = ref["full_run"]["mean_ticks_per_trial"], f"full run at B = {ref['batch']}"
    elif oracle and oracle.get("mean_ticks_per_trial"):
        ref_ticks, ref_src = oracle["mean_ticks_per_trial"], f"oracle's {oracle['trials']} trials"
    for r in rows:
        if "error" in r:
            continue
        if r.get("full_run"):
            r["trials_per_s"] = r["full_run"]["trials_per_s"]
            r["trials_per_s_source"] = "measured (full run)"
        elif ref_ticks and r.get("trial_ticks_per_s"):
            r["trials_per_s"] = r["trial_ticks_per_s"] / ref_ticks
            r["trials_per_s_source"] = f"estimated (mean ticks/trial {ref_ticks:.0f}, {ref_src})"
        else:
            r["trials_per_s"], r["trials_per_s_source"] = None, "unknown"
        ot = oracle.get("trial_ticks_per_s") if oracle else None
        r["oracle_ratio"] = r["trial_ticks_per_s"] / ot if ot and r.get("trial_ticks_per_s") else None
        fr = r.get("full_run")
        if fr and fr.get("warm_trial_ticks_per_s"):
            fr["warm_oracle_ratio"] = fr["warm_trial_ticks_per_s"] / ot if ot else None


def _agreement(rows: list[dict], oracle: Optional[dict]) -> Optional[dict]:
    """Do simulator and oracle end the oracle's trials alike? (informational; the test
    suite is the place for agreement claims)."""
    if not oracle:
        return None
    for r in rows:
        fr = r.get("full_run")
        if fr and len(fr["end_tick"]) >= 1:
            k = min(len(fr["end_tick"]), oracle["trials"])
            same = sum(1 for i in range(k) if fr["end_tick"][i] == oracle["end_tick"][i]
                       and fr["status"][i] == oracle["status"][i])
            return {"batch": r["batch"], "precision": r["precision"], "trials": k, "same_status_and_end_tick": same}
    return None


# ---- targets ------------------------------------------------------------------------------


def evaluate_targets(report: dict) -> list[dict]:
    """Issue 4's targets against this report: met (True/False) or None where not measured here."""
    backend = report["machine"]["backend"]
    rows = [r for r in report.get("simulator") or [] if "error" not in r]
    out = []

    def add(name, value, threshold, met, note=""):
        out.append({"target": name, "value": value, "threshold": threshold, "met": met, "note": note})

    if backend == "cpu":
        at = [r for r in rows if r["batch"] == 10_000]
        v = at[0]["trial_ticks_per_s"] if at else None
        add("CPU: trial-ticks/s at 10^4 trials", v, f">= {TARGET_CPU_TICKS:.0e}",
            None if v is None else v >= TARGET_CPU_TICKS,
            f"{report['machine']['cpu_count']} cores" + ("" if at else "; B = 10^4 not run"))
        v = at[0].get("oracle_ratio") if at else None
        add("CPU: simulator / oracle at 10^4 trials", v, f">= {TARGET_CPU_ORACLE_RATIO:.0f}x",
            None if v is None else v >= TARGET_CPU_ORACLE_RATIO, _profile_note(report.get("profile")))
    else:
        big = [r for r in rows if r["batch"] >= 100_000 and r.get("trial_ticks_per_s")]
        v = max((r["trial_ticks_per_s"] for r in big), default=None)
        add("GPU: trial-ticks/s at >= 10^5 trials", v, f">= {TARGET_GPU_TICKS:.0e}",
            None if v is None else v >= TARGET_GPU_TICKS)
        million = [r for r in rows if r["batch"] >= 1_000_000 and r.get("trials_per_s")]
        v = 1_000_000 / million[0]["trials_per_s"] if million else None
        add("GPU: 10^6 trials simulated, s", v, f"<= {TARGET_GPU_MILLION_S:.0f}",
            None if v is None else v <= TARGET_GPU_MILLION_S,
            million[0]["trials_per_s_source"] if million else "B = 10^6 not run")
    e2e = report.get("e2e")
    v = e2e["planning_fraction"] if e2e else None
    add("planning share of the end-to-end cell", v, f"<= {TARGET_PLANNING_FRACTION}",
        None if v is None else v <= TARGET_PLANNING_FRACTION,
        "; ".join(filter(None, [
            f"{e2e['trials']} trials (target is stated for 10^4)" if e2e["trials"] != 10_000 else "",
            _budget_note(e2e),
            f"legs + replans waited for; the replans' planners ran {e2e['replan_plan_s']:.0f} s "
            f"alongside the simulation" if e2e.get("replan_plan_s", 0) > e2e["replanning_s"] else ""]))
        if e2e else "e2e not run")
    v = max((r["state_bytes_per_trial"] for r in rows), default=None)
    add("state per trial, bytes", v, f"< {TARGET_STATE_BYTES}", None if v is None else v < TARGET_STATE_BYTES,
        "state bytes per trial is the same at every B: memory grows with trials, not trials x ticks")
    return out


def _profile_note(prof: Optional[dict]) -> str:
    """Where the time goes, in one line, for a target's note ('' without a profile)."""
    if not prof or "error" in prof:
        return ""
    parts = ", ".join(f"{p['stage']} {_pct(p['share'])}" for p in prof["stages"])
    dearest = ", ".join(f["function"] for f in prof["functions"][:3])
    return f"profile at B = {prof['batch']}: {parts}; dearest functions {dearest}"


# ---- output ---------------------------------------------------------------------------------


def _g(x, digits: int = 3) -> str:
    """A number for a table: 3 significant digits (1.23e5 style), '–' for missing."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int) and abs(x) < 100_000:
        return str(x)
    text = f"{x:.{digits}g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        return f"{mantissa}e{int(exponent)}"
    return text


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _mib(x) -> str:
    return "–" if x is None else f"{x / 2**20:.0f} MiB"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    fmt = lambda r: "  ".join(c.rjust(w) for c, w in zip(r, widths))
    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *(fmt(r) for r in rows)])


def report_tables(report: dict, markdown: bool = False) -> list[tuple[str, str]]:
    """(title, table) pairs: simulator, oracle, planning, e2e, targets."""
    out = []
    sim_rows = []
    for r in report.get("simulator") or []:
        if "error" in r:
            sim_rows.append([_g(r["batch"]), r["precision"], "error: " + r["error"][:60]] + [""] * 9)
            continue
        sim_rows.append([
            _g(r["batch"]), r["precision"], _g(r["compile_s"]), _g(r["trial_ticks_per_s"]),
            _g(r["tick_efficiency"]), _g(r["trials_per_s"]) + ("" if r.get("full_run") else " (est.)"),
            _g(r.get("oracle_ratio")), _g(r["state_bytes_per_trial"]), _g(r["task_bytes_per_trial"]),
            _mib(r["host_peak_rss_bytes"]), _mib(r.get("device_peak_bytes")),
            _g(r["full_run"]["wall_s"]) if r.get("full_run") else "–",
        ])
    out.append(("Simulator", _table(
        ["B", "precision", "compile s", "trial-ticks/s", "ticks/iter", "trials/s", "× oracle", "state B/trial",
         "task B/trial", "host peak RSS", "device peak", "full run s"], sim_rows, markdown)))
    prof = report.get("profile")
    if prof and "error" not in prof:
        title = (f"Where an iteration's time goes (B = {prof['batch']}, {prof['precision']}, one device, "
                 f"{prof['iterations']} iterations traced by the JAX profiler: {_g(prof['ms_per_iteration'])} ms "
                 f"per iteration in ops)")
        rows_ = [[f"part: {p['stage']}", _g(p["ms"]), _pct(p["share"])] for p in prof["stages"]]
        rows_ += [[f"`{f['function']}`" if markdown else f["function"], _g(f["ms"]), _pct(f["share"])]
                  for f in prof["functions"]]
        out.append((title, _table(["part / function (innermost bivo_jax frame)", "ms per iteration", "share"],
                                  rows_, markdown)))
    o = report.get("oracle")
    if o:
        def line(label, wall, speed):
            return [label, _g(o["trials"]), _g(o["trial_ticks"]), _g(wall), _g(speed),
                    _g(o["trials"] / wall if wall else None), _g(o["mean_ticks_per_trial"])]

        runs = o.get("runs") or []  # reports from before the second run have one, unnamed
        rows_ = [line(r["when"], r["wall_s"], r["trial_ticks_per_s"]) for r in runs] if len(runs) > 1 else []
        rows_.append(line("both runs (the ratio's)" if rows_ else "one run", o["wall_s"], o["trial_ticks_per_s"]))
        out.append(("NumPy oracle", _table(
            ["run", "trials", "trial-ticks", "wall s", "trial-ticks/s", "trials/s", "mean ticks/trial"],
            rows_, markdown)))
    if report.get("planning"):
        out.append(("Planning", _table(
            ["scene", "planner", "shortcut", "workers", "cache", "requests", "OMPL plans", "wall s", "plans/s"],
            [[p["scene"], p["planner"], _g(p["shortcut"]), _g(p["workers"]), p["cache"], _g(p["requests"]),
              _g(p["ompl_plans"]), _g(p["wall_s"]), _g(p["plans_per_s"])] for p in report["planning"]], markdown)))
    e = report.get("e2e")
    if e:
        out.append(("End to end", _table(
            ["trials", "total s", "planning s", "replans waited s (replans; their planner s)", "simulation s",
             "reporting s", "planning share", "final statuses"],
            [[_g(e["trials"]) + (f" ({_budget_note(e)})" if _budget_note(e) else ""), _g(e["total_s"]),
              _g(e["planning_s"]),
              f"{_g(e['replanning_s'])} ({e['replans']}; {_g(e.get('replan_plan_s'))})",
              _g(e["simulation_s"]) + (f" (compiles {_g(e['simulation_compile_s'])})"
                                       if e.get("simulation_compile_s") is not None else ""),
              _g(e["reporting_s"]), _g(e["planning_fraction"]),
              ", ".join(f"{k} {v}" for k, v in e.get("status_counts", {}).items() if v and k != "total")]],
            markdown)))
    if report.get("targets"):
        out.append(("Targets (issue 4)", _table(
            ["target", "value", "threshold", "met", "note"],
            [[t["target"], _g(t["value"]), t["threshold"], "–" if t["met"] is None else ("yes" if t["met"] else "no"),
              t["note"]] for t in report["targets"]], markdown)))
    return out


REWIRING_BEFORE_THE_FIELD = "k_nearest"


def _budget_note(e2e: dict) -> str:
    """'RRT* budget N iterations, not the default M' and 'RRT* rewiring k_nearest, not the
    default radius' for what the cell's plans ran with otherwise than the planner's defaults."""
    from planners import PlannerSettings

    default = PlannerSettings()
    n = e2e.get("planner_max_iterations")
    # Reports from before the field ran k_nearest, the default until radius replaced it.
    rewiring = e2e.get("planner_rewiring", REWIRING_BEFORE_THE_FIELD)
    notes = [f"RRT* budget {n} iterations, not the default {default.max_iterations}"
             if n not in (None, default.max_iterations) else "",
             f"RRT* rewiring {rewiring}, not the default {default.rewiring}"
             if rewiring not in (None, default.rewiring) else ""]
    return "; ".join(n for n in notes if n)


def format_report(report: dict) -> str:
    m = report["machine"]
    head = (f"bivo bench · {m['label']} · {m['device_kind']} · jax {report['software']['jax']} · "
            f"{report['precision']} · {report['date_utc']}")
    parts = [head]
    for title, table in report_tables(report):
        parts += ["", title, table]
        if title == "Simulator":
            parts += [f"full run at B = {r['batch']}: {_full_run_note(r['full_run'])}"
                      for r in report.get("simulator") or [] if r.get("full_run")]
    a = report.get("agreement")
    if a:
        parts += ["", f"oracle vs simulator (B = {a['batch']}, {a['precision']}): {a['same_status_and_end_tick']}"
                      f"/{a['trials']} trials with the same status and end tick"]
    return "\n".join(parts)


def markdown_run_block(report: dict) -> str:
    """The dated block of one run (one machine, one precision)."""
    m, s = report["machine"], report["software"]
    c = report["code"]
    lines = [
        f"### {report['precision']} · {report['date_utc'][:10]}",
        "",
        f"- command: `{report['command']}`",
        f"- date: {report['date_utc']} (UTC); wall time of the run {_g(report.get('wall_s'))} s",
        f"- machine: {m['platform']}, {m['cpu_count']} CPU cores, device {m['device_kind']} "
        f"({m['backend']}, {m['device_count']} device(s)); load average (1, 5, 15 min) at start {_load(m.get('load_average_start'))}, "
        f"at end {_load(m.get('load_average_end'))}",
        f"- software: Python {s['python']}, jax {s['jax']}, jaxlib {s['jaxlib']}, numpy {s['numpy']}"
        + (f"; XLA_FLAGS `{s['xla_flags']}`" if s.get("xla_flags") else ""),
        f"- code: commit {c['git_commit']}" + (f", uncommitted changes in {', '.join(c['git_dirty'])}" if c['git_dirty']
                                               else "") + f"; core+batch {c['simulator_sha256']}, runner.py {c['runner_py_sha256']}",
        f"- trials: {report['trials']['distinct']} distinct default pick-and-place trials (seed "
        f"{report['settings']['seed']}), {report['trials']['legs']} legs x {report['trials']['waypoints']} waypoints; "
        f"steady state {report['settings']['iterations']} iterations after {report['settings']['warmup']}",
    ]
    split = sorted({(r["batch"], r["devices"]) for r in report.get("simulator") or [] if r.get("devices")})
    if split:
        lines.append("- batch split over devices (`runner.devices_for`): " + ", ".join(
            f"B = {b}: {d}" for b, d in split))
    skips = sorted({r["max_skip"] for r in report.get("simulator") or [] if r.get("max_skip") is not None})
    if skips:
        lines.append(f"- quiet ticks fast-forwarded up to {', '.join(map(str, skips))} at once (`SimConfig.max_skip`; "
                     "1: tick by tick)")
    for title, table in report_tables(report, markdown=True):
        lines += ["", f"**{title}**", "", table]
        if title == "Simulator":
            for r in report.get("simulator") or []:
                if r.get("full_run"):
                    lines += ["", f"Full run at B = {r['batch']}: {_full_run_note(r['full_run'])}."]
    a = report.get("agreement")
    if a:
        lines += ["", f"Oracle vs simulator on the oracle's trials (B = {a['batch']}, {a['precision']}): "
                      f"{a['same_status_and_end_tick']}/{a['trials']} with the same status and end tick."]
    return "\n".join(lines)


def _full_run_note(f: dict) -> str:
    calls = f.get("device_calls")
    return (f"`runner.simulate` from tick 0 to the last trial in {_g(f['wall_s'])} s"
            + (f" ({calls} device calls, host serving {_g(f['serve_s'])} s" if calls else " (")
            + f", {f['replans_served']} replans served); longest trial {f['max_ticks_per_trial']} ticks, "
            f"mean {f['mean_ticks_per_trial']:.0f}; {f['ok']} of the trials ok"
            + (_warm_note(f) if f.get("warm_wall_s") is not None else ""))


def _warm_note(f: dict) -> str:
    ratio = f.get("warm_oracle_ratio")
    return (f". Run again, compiled: {_g(f['warm_wall_s'])} s, {_g(f['warm_trial_ticks_per_s'])} trial-ticks/s"
            + (f", {_g(ratio)}x the oracle" if ratio else "")
            + ("" if f.get("warm_same_rows") else "; ITS ROWS DIFFER from the first run's"))


def _load(values) -> str:
    return "–" if not values else " / ".join(f"{v:.2f}" for v in values)


def _block(kind: str, key: str) -> tuple[str, str]:
    return f"<!-- bench:{kind} {key} -->", f"<!-- bench:end-{kind} {key} -->"


def _partial_scope(report: dict) -> list[str]:
    """What a run that skipped a part measured ([] for a run of every part): a run of
    the end-to-end cell alone must not replace the block of a complete run."""
    if report.get("planning") is not None and report.get("e2e") is not None:
        return []
    sizes = ",".join(str(r["batch"]) for r in report.get("simulator") or [])
    parts = [f"sizes {sizes}"]
    if report.get("planning") is not None:
        parts.append("planning")
    if report.get("e2e") is not None:
        parts.append(f"e2e {report['settings']['e2e_trials']}")
    return parts


def upsert_markdown(text: str, report: dict) -> str:
    """Put this run's block into the document: one section per machine, one block per
    precision within it; a block for the same machine and precision is replaced,
    everything else (other machines, hand-written text) is kept. A run that skipped
    the planning or the end-to-end part has a block of its own, keyed by what it
    measured, so that it replaces neither a complete run's block nor a different part."""
    label = report["machine"]["label"]
    run_key = f"{label} | {report['precision']}" + "".join(f" | {part}" for part in _partial_scope(report))
    block = "\n".join([_block("run", run_key)[0], markdown_run_block(report), _block("run", run_key)[1]])
    m_begin, m_end = _block("machine", label)
    if MARK_MACHINES_BEGIN not in text:
        text = text.rstrip("\n") + ("\n\n" if text.strip() else "") + f"{MARK_MACHINES_BEGIN}\n{MARK_MACHINES_END}\n"
    if m_begin not in text:
        section = f"{m_begin}\n## {label}\n\n{m_end}\n"
        text = text.replace(MARK_MACHINES_END, section + MARK_MACHINES_END, 1)
    i, j = text.index(m_begin), text.index(m_end)
    section = text[i:j]
    r_begin, r_end = _block("run", run_key)
    if r_begin in section and r_end in section:
        a, b = section.index(r_begin), section.index(r_end) + len(r_end)
        section = section[:a] + block + section[b:]
    else:
        section = section.rstrip("\n") + "\n\n" + block + "\n"
    return text[:i] + section + text[j:]


def write_markdown(report: dict, path: str | os.PathLike = DEFAULT_DOC) -> Path:
    from .io import atomic_write_text

    path = Path(path)
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    atomic_write_text(path, upsert_markdown(text, report), make_parents=True)
    return path


def write_json(report: dict, path: str | os.PathLike) -> Path:
    from .io import atomic_write_text

    path = Path(path)
    atomic_write_text(path, json.dumps(report, indent=1, default=_json_default) + "\n", make_parents=True)
    return path


# ---- command line ---------------------------------------------------------------------------


def _sizes(text: str) -> tuple[int, ...]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes {text!r}: expected comma-separated batch sizes, e.g. 100,1000,1e4")
    if not values or any(v != int(v) or not 1 <= v <= MAX_SIZE for v in values):
        raise argparse.ArgumentTypeError(f"--sizes {text!r}: batch sizes must be integers in [1, {MAX_SIZE}]")
    return tuple(int(v) for v in values)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", type=_sizes, metavar="B,B,...",
                        help="simulator batch sizes (default 100,1000,10000; up to 10^6 and beyond as memory allows)")
    parser.add_argument("--precision", choices=("auto", "float32", "float64"), default="auto",
                        help="simulator precision (default auto: float64 on CPU, float32 on GPU)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes and counts (tests, smoke runs)")
    parser.add_argument("--out", metavar="FILE.json", default=str(DEFAULT_OUT), help=f"JSON report (default {DEFAULT_OUT})")
    parser.add_argument("--markdown", nargs="?", const=str(DEFAULT_DOC), metavar="FILE.md",
                        help=f"write/replace this run's section in FILE.md (default {DEFAULT_DOC})")
    parser.add_argument("--skip-planning", action="store_true", help="no planning part")
    parser.add_argument("--skip-e2e", action="store_true", help="no end-to-end part")
    parser.add_argument("--skip-profile", action="store_true",
                        help="no profile part (where an iteration's time goes, by the JAX profiler)")
    parser.add_argument("--oracle-trials", type=int, metavar="K", help="trials the NumPy oracle runs (default 20)")
    parser.add_argument("--e2e-trials", type=int, metavar="N", help="trials of the end-to-end cell (default 10000)")
    parser.add_argument("--e2e-max-iterations", type=int, metavar="N",
                        help="RRT* iteration budget of the end-to-end cell's plans (default 1000, the planner's "
                             "default); escapes spend all of it, so it sets their cost, and changes the rows")
    parser.add_argument("--e2e-rewiring", choices=("k_nearest", "radius"),
                        help="RRT*'s neighbourhood in the end-to-end cell's plans (default radius, the "
                             "planner's default; radius: the thesis' Algorithm 1, faster); changes the rows")
    parser.add_argument("--iterations", type=int, metavar="N", help="steady-state iterations per size (default 2000)")
    parser.add_argument("--warmup", type=int, metavar="N", help="warm-up iterations per size (default 256)")
    parser.add_argument("--full-run-max", type=int, metavar="B",
                        help="also run batches up to this size to their end (default 1000)")
    parser.add_argument("--unique-trials", type=int, metavar="N",
                        help="distinct trials built; larger batches repeat them (default 10000)")
    parser.add_argument("--plan-requests", type=int, metavar="N", help="start/goal pairs per planning case (default 20)")
    parser.add_argument("--seed", type=int, metavar="S", help="seed of the trials (default 0)")
    parser.add_argument("--max-skip", type=int, metavar="K",
                        help="SimConfig.max_skip: quiet ticks fast-forwarded at once (default 1: tick by tick)")
    parser.add_argument("--devices", type=int, metavar="N",
                        help="split each simulator batch over at most N devices (default: all, as `bivo run`)")
    parser.add_argument("--from-json", metavar="FILE.json",
                        help="measure nothing: print (and with --markdown, write) an earlier report")


def settings_from_args(args: argparse.Namespace) -> BenchSettings:
    changes = {
        "sizes": args.sizes, "oracle_trials": args.oracle_trials, "e2e_trials": args.e2e_trials,
        "iterations": args.iterations, "warmup": args.warmup, "full_run_max": args.full_run_max,
        "unique_trials": args.unique_trials, "plan_requests": args.plan_requests, "seed": args.seed,
        "max_skip": getattr(args, "max_skip", None), "devices": getattr(args, "devices", None),
        "e2e_max_iterations": getattr(args, "e2e_max_iterations", None),
        "e2e_rewiring": getattr(args, "e2e_rewiring", None),
    }
    changes = {k: v for k, v in changes.items() if v is not None}
    changes.update(precision=args.precision, planning=not args.skip_planning, e2e=not args.skip_e2e,
                   profile=not getattr(args, "skip_profile", False))
    return BenchSettings.quick(**changes) if args.quick else BenchSettings(**changes)


def run_from_args(args: argparse.Namespace) -> int:
    """`bivo bench`: measure (or load), print, write the JSON and optionally the docs."""
    try:
        settings = None if args.from_json else settings_from_args(args)
    except ValueError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.from_json:
        report = json.loads(Path(args.from_json).read_text())
    else:
        report = run_benchmark(settings)
        if getattr(args, "invocation", None):  # called as `bivo bench ...` (cli.main), maybe in-process
            report["command"] = shlex.join(args.invocation)
        print(f"wrote {write_json(report, args.out)}", file=sys.stderr)
    print(format_report(report))
    if args.markdown:
        print(f"wrote {write_markdown(report, args.markdown)}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bivo bench", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
