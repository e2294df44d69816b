"""`bivo tune`: tune natlog's m and k_scale by gradient, then check the answer with the
exact simulator (docs/tune.md).

The config file is `bivo run`'s ([params], [scene], [planner]) plus a `[tune]` table
(`TuneConfig`, every key optional) with the optimizer's hyper-parameters in
`[tune.hyper]`. Everything is checked here, before anything compiles: a bad value raises a
ValueError naming its field.

Steps: (1) step i draws a fresh batch, trials i·B … (i+1)·B − 1 of `seed` (docs/model.md §11: so the
run is deterministic); (2) the surrogate's loss and gradient (`tuner.Surrogate`), one optax
update; (3) the trajectory as `trajectory.parquet` / `.csv`; (4) the tuned parameters and
the thesis' defaults on `eval_trials` held-out trials of `eval_seed`, by the exact
simulator (`api.run_cell`: real replans), each trial's objective, a paired comparison
(`stats.paired_table`) printed and written (`evaluation.*`, `comparison.csv`), and
`tuned.toml`, a config file for `bivo run`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from ..config import RunConfig, load_config, read_toml
from ..params import Params

SCENARIOS = ("pick_and_place", "double_intersection", "common_goal", "deadlock")
# surrogate.ESTIMATORS (without importing JAX), and tuner.Smoothing's Gaussian smoothing
ESTIMATOR_NAMES = ("straight_through", "relaxed", "smoothing")
THESIS = Params()  # the thesis' m = 0.02 and k_scale = 1.0 (docs/model.md §2)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """The `[tune]` table: every key optional.

    scenario: the trials tuned on (`SCENARIOS`). steps: optimizer steps; batch_trials: fresh
    trials per step. horizon_s: the surrogate's fixed horizon, s (a trial still running then
    counts the horizon as its time). optimizer: an optax optimizer's name; hyper: its keyword
    arguments ([tune.hyper]). safety_weight: λ of time + λ × penalty (≥ 0). temperature: the
    relaxation's length scale, m (> 0). estimator: `surrogate.ESTIMATORS`, or "smoothing"
    (`tuner.Smoothing`: Gaussian smoothing of the exact objective, `smoothing_pairs`
    antithetic pairs of width `smoothing_sigma` in z, on each step's trials). start_m,
    start_k_scale: the start (default: [params]' m and k_scale); k_scale · (1 + m) > 1.
    seed: the training trials' seed; eval_seed: the held-out trials' (≠ seed);
    eval_trials: held-out trials per setting. out: output directory.
    """

    scenario: str = "pick_and_place"
    steps: int = 40
    batch_trials: int = 32
    horizon_s: float = 15.0
    optimizer: str = "adam"
    hyper: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {"learning_rate": 0.2})
    safety_weight: float = 1.0
    temperature: float = 0.002
    estimator: str = "smoothing"  # measured in docs/tune.md: the straight-through gradient misleads here
    smoothing_sigma: float = 0.25
    smoothing_pairs: int = 2
    start_m: Optional[float] = None
    start_k_scale: Optional[float] = None
    seed: int = 0
    eval_seed: int = 1
    eval_trials: int = 1000
    checkpoint_every: int = 256
    out: Path = Path("runs/tune")


TUNE_KEYS = tuple(f.name for f in dataclasses.fields(TuneConfig))


def _number(where, name, value, lo, *, open_lo=False, integer=False):
    bad = isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int))
    bad = bad or not math.isfinite(value) or value < lo or (open_lo and value == lo)
    if bad:
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{where} {name} = {value!r}: must be {kind} {'>' if open_lo else '>='} {lo}")


def check_tune(values: Mapping[str, Any], params: Params, where: str) -> TuneConfig:
    """A validated TuneConfig from a [tune] mapping (`params`: the [params] table, for the start)."""
    unknown = sorted(set(values) - set(TUNE_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} in [tune]; known keys: {', '.join(TUNE_KEYS)}")
    v = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
         for f in dataclasses.fields(TuneConfig)}
    v.update(values)
    w = f"{where}: [tune]"
    if v["scenario"] not in SCENARIOS:
        raise ValueError(f"{w} scenario = {v['scenario']!r}: must be one of {', '.join(SCENARIOS)}")
    for name in ("steps", "batch_trials", "eval_trials", "checkpoint_every", "smoothing_pairs"):
        _number(w, name, v[name], 1, integer=True)
    for name in ("seed", "eval_seed"):
        _number(w, name, v[name], 0, integer=True)
    if v["seed"] == v["eval_seed"]:
        raise ValueError(f"{w} eval_seed = {v['eval_seed']!r}: must differ from seed (the held-out trials)")
    _number(w, "horizon_s", v["horizon_s"], 0, open_lo=True)
    _number(w, "safety_weight", v["safety_weight"], 0)
    _number(w, "temperature", v["temperature"], 0, open_lo=True)
    _number(w, "smoothing_sigma", v["smoothing_sigma"], 0, open_lo=True)
    if v["estimator"] not in ESTIMATOR_NAMES:
        raise ValueError(f"{w} estimator = {v['estimator']!r}: must be one of {', '.join(ESTIMATOR_NAMES)}")
    if not isinstance(v["hyper"], Mapping):
        raise ValueError(f"{w} hyper = {v['hyper']!r}: must be a table [tune.hyper]")
    if not isinstance(v["optimizer"], str):
        raise ValueError(f"{w} optimizer = {v['optimizer']!r}: must be an optax optimizer's name")
    v["start_m"] = params.m if v["start_m"] is None else v["start_m"]
    v["start_k_scale"] = params.k_scale if v["start_k_scale"] is None else v["start_k_scale"]
    _number(w, "start_m", v["start_m"], 0, open_lo=True)
    _number(w, "start_k_scale", v["start_k_scale"], 0, open_lo=True)
    gain = v["start_k_scale"] * (1 + v["start_m"])
    if gain <= 1:
        raise ValueError(f"{w} start_k_scale = {v['start_k_scale']!r}, start_m = {v['start_m']!r}: "
                         f"start_k_scale * (1 + start_m) = {gain!r} must exceed 1 (an infeasible start)")
    if params.velocity_function != "natlog":
        raise ValueError(f"{where}: [params] velocity_function = {params.velocity_function!r}: "
                         "bivo tune tunes natlog's m and k_scale")
    if not isinstance(v["out"], (str, Path)) or str(v["out"]) == "":
        raise ValueError(f"{w} out = {v['out']!r}: must be a directory path")
    v["out"], v["hyper"] = Path(v["out"]), dict(v["hyper"])
    return TuneConfig(**v)


def load_tune_config(path=None, *, tune: Optional[Mapping[str, Any]] = None,
                     params: Optional[Mapping[str, Any]] = None) -> tuple[RunConfig, TuneConfig, dict]:
    """(RunConfig, TuneConfig, the [params] table as given) of a config file and overrides
    (None values ignored); the optimizer is built once to check its name and hyper-parameters."""
    from .tuner import make_optimizer

    data = read_toml(path) if path is not None else {}
    where = str(path) if path is not None else "overrides"
    given = {**data.get("params", {}), **{k: v for k, v in (params or {}).items() if v is not None}}
    run = load_config(path, params=given)
    values = {**data.get("tune", {}), **{k: v for k, v in (tune or {}).items() if v is not None}}
    scenario_params = _scenario_params(values.get("scenario", "pick_and_place"), given, where)
    cfg = check_tune(values, scenario_params, where)
    try:
        make_optimizer(cfg.optimizer, cfg.hyper)
    except ValueError as exc:
        raise ValueError(f"{where}: [tune] {exc}") from None
    return run, cfg, given


def _scenario_params(scenario, given, where) -> Params:
    from ..scenarios import SCENARIO_PARAMS

    try:
        return Params.from_mapping({**SCENARIO_PARAMS.get(scenario, {}), **given})
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: [params] {exc}") from None


# ---- the run -----------------------------------------------------------------------------


def build_tasks(scenario: str, run: RunConfig, p: Params, seed: int, trials, workers=None):
    """The host tasks of `trials` of one scenario, as `api.run_cell` builds them."""
    from planners import PlannerSettings

    from .. import api
    from .. import scenarios as sc

    world = sc.scenario_scene(scenario, run.scene)
    planner = PlannerSettings(**run.planner)
    if scenario == "pick_and_place":
        return api.build_pick_and_place(world, p, seed=seed, trials=trials, planner=planner, workers=workers)
    if scenario == "double_intersection":
        return sc.build_double_intersection(p, seed=seed, trials=trials)[0]
    build = sc.build_common_goal if scenario == "common_goal" else sc.build_deadlock
    return build(world, p, seed=seed, trials=trials, planner=planner, workers=workers)


def trial_objective(df, lam: float):
    """Each exact row's objective (docs/tune.md): completion time + λ × (e-stops + unresolved
    deadlock + max(0, r_s − min separation) / r_s)."""
    short = np.maximum(df["safety_radius"] - df["min_separation_m"], 0) / df["safety_radius"]
    return df["completion_time_s"] + lam * (df["emergency_stops"] + df["unresolved_deadlocks"] + short)


def tune(run: RunConfig, cfg: TuneConfig, given: Mapping[str, Any], progress: bool = True,
         workers: Optional[int] = None, log=print) -> dict:
    """`bivo tune`: the optax loop, the trajectory, the exact evaluation. Returns the tables."""
    import jax
    import pandas as pd

    from .. import results, runner
    from ..batch import SimConfig
    from ..scenarios import scenario_scene
    from ..tasks import stack_tasks
    from .tuner import Smoothing, Surrogate, descend, make_optimizer, prepare_batch, to_unconstrained

    p = _scenario_params(cfg.scenario, given, "config")
    world = scenario_scene(cfg.scenario, run.scene)
    precision = runner.resolve_precision("auto")
    dtype = np.float64 if precision == "float64" else np.float32
    ticks = int(round(cfg.horizon_s / p.tau))
    waypoints = [8]

    def batch_of(i: int):
        ids = range(i * cfg.batch_trials, (i + 1) * cfg.batch_trials)
        tasks = build_tasks(cfg.scenario, run, p, cfg.seed, ids, workers)
        need = max(len(leg) for t in tasks for leg in t.legs)
        waypoints[0] = max(waypoints[0], 1 << (need - 1).bit_length())  # one width for every batch, if it fits
        return prepare_batch(stack_tasks(tasks, waypoints[0]), p, world.obstacles, dtype)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="bivo tune", unit="step")

    def report(row):
        if bar is not None:
            bar.set_postfix(objective=f"{row['loss']:.4f}", gain=f"{row['gain_ratio']:.4f}")
            bar.update()

    with jax.enable_x64(precision == "float64"):
        smoothing = cfg.estimator == "smoothing"
        surrogate = Surrogate(SimConfig(mode=_mode(cfg.scenario)), ticks, p.tau,
                              "straight_through" if smoothing else cfg.estimator, checkpoint_every=cfg.checkpoint_every)
        if smoothing:
            surrogate = Smoothing(surrogate, cfg.smoothing_sigma, cfg.smoothing_pairs, cfg.seed)
        rows = descend(surrogate, batch_of, to_unconstrained(cfg.start_m, cfg.start_k_scale), cfg.steps,
                       make_optimizer(cfg.optimizer, cfg.hyper), cfg.safety_weight, cfg.temperature, report)
    if bar is not None:
        bar.close()
    trajectory = pd.DataFrame(rows)
    out = Path(cfg.out)
    paths = results.write_results(trajectory, out, stem="trajectory")
    m, k = rows[-1]["m"], rows[-1]["k_scale"]
    k = min(k, 100.0)  # Params' range (docs/model.md §2); the gain K/mu is what matters
    log(f"tuned: m = {m:.6g}, k_scale = {k:.6g} (K/mu = {k * (1 + m):.6g}); "
        f"thesis: m = {THESIS.m}, k_scale = {THESIS.k_scale} (K/mu = {THESIS.k_scale * (1 + THESIS.m):.6g})")
    evaluation, comparison = evaluate(run, cfg, given, {"tuned": (m, k), "defaults": (THESIS.m, THESIS.k_scale)},
                                      progress=progress, workers=workers)
    paths.update({f"evaluation_{k_}": v for k_, v in results.write_results(evaluation, out, stem="evaluation").items()})
    paths["comparison"] = results.write_csv(comparison, out / "comparison.csv")
    paths["tuned"] = _write_tuned(out / "tuned.toml", given, m, k)
    log(format_comparison(comparison))
    log(f"wrote {', '.join(str(v) for v in paths.values())}")
    return dict(trajectory=trajectory, evaluation=evaluation, comparison=comparison, paths=paths)


def _mode(scenario: str) -> int:
    from ..tasks import PICK_AND_PLACE, SCRIPTED

    return PICK_AND_PLACE if scenario == "pick_and_place" else SCRIPTED


def evaluate(run: RunConfig, cfg: TuneConfig, given: Mapping[str, Any], settings: Mapping[str, tuple],
             progress: bool = False, workers: Optional[int] = None):
    """Each setting (name -> (m, k_scale)) on the held-out trials by the exact simulator; the
    rows with their `objective`, and the paired comparison of every setting with `defaults`."""
    import pandas as pd

    from .. import api
    from ..stats import paired_table

    frames = []
    for name, (m, k) in settings.items():
        spec = {"model": "vo", "scenario": cfg.scenario, "seed": cfg.eval_seed,
                "params": {**given, "m": float(m), "k_scale": float(k)}, "planner": dict(run.planner)}
        df = api.run_cell(spec, trial_range=(0, cfg.eval_trials), progress=progress, workers=workers,
                          scene=run.scene)
        df.insert(0, "setting", name)
        frames.append(df)
    df = pd.concat(frames, ignore_index=True)
    df["objective"] = trial_objective(df, cfg.safety_weight)
    pairs = [(name, "defaults") for name in settings if name != "defaults"]
    metrics = ["objective", "completion_time_s", "task_error", "emergency_stops", "unresolved_deadlocks"]
    return df, paired_table(df, "setting", pairs, metrics, on=("seed", "trial"))


def format_comparison(comparison) -> str:
    """The paired table as text: means, the mean difference with its 95 % CI, Wilcoxon p."""
    from ..stats import format_p

    lines = [f"{'metric':<22} {'a':<8} {'mean a':>10} {'mean b':>10} {'a - b [95 % CI]':>32} {'p':>9}  (b = defaults)"]
    for r in comparison.itertuples():
        ci = f"{r.mean_diff:+.4f} [{r.ci_low:+.4f}, {r.ci_high:+.4f}]"
        lines.append(f"{r.metric:<22} {r.a:<8} {r.mean_a:>10.4f} {r.mean_b:>10.4f} {ci:>32} {format_p(r.wilcoxon_p):>9}")
    return "\n".join(lines)


def _write_tuned(path: Path, given: Mapping[str, Any], m: float, k: float) -> Path:
    from ..io import atomic_write

    values = {**given, "m": m, "k_scale": k}
    body = "\n".join(f"{key} = {_toml(v)}" for key, v in values.items())
    text = f"# bivo tune's parameters: bivo run --config {path.name}\n[params]\n{body}\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text), make_parents=True)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(float(v)) if isinstance(v, float) else repr(v)
