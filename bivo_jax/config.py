"""Run configuration: a TOML file, overridden by command-line options.

A config file has up to five tables, each optional:

| table       | becomes                        | keys                                   |
|-------------|--------------------------------|----------------------------------------|
| `[params]`  | `bivo_jax.params.Params`       | any `Params` field (docs/model.md §2)           |
| `[scene]`   | `bivo_jax.scene.Scene`         | see `Scene.from_mapping`               |
| `[planner]` | `planners.PlannerSettings`     | passed through as a dict               |
| `[arms]`    | `arms_config.ArmsConfig`       | model, file, ports, prediction,        |
|             |                                | sample_every, actuated, substeps       |
|             |                                | (docs/arms.md)                         |
| `[run]`     | the remaining `RunConfig` keys | n_trials, seed, out, workers,          |
|             |                                | batch_size, chunk_ticks, devices       |
| `[tune]`    | `bivo_jax.tune.run.TuneConfig` | read by `bivo tune` only               |

Everything is validated here, on the host, before anything compiles: an unknown
table or key, or a bad value, raises a `ValueError` that names it and the file;
so does a scene whose object box cannot hold `n_objects` objects
(`scene.check_placeable`).
`planners` (and so OMPL) is imported only by `RunConfig.planner_settings()` and
by the key check of `[planner]`, never at import time.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from bivo_jax.arms_config import ArmsConfig
from bivo_jax.io import load_toml
from bivo_jax.params import Params, with_preset
from bivo_jax.scene import DEFAULT_SCENE, Scene, check_placeable

TABLES = ("params", "scene", "planner", "run", "arms", "tune")
RUN_KEYS = ("n_trials", "seed", "out", "workers", "batch_size", "chunk_ticks", "devices")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything one `bivo run` needs; host-side, never passed into jit.

    Attributes:
      params: validated algorithm parameters.
      scene: the workspace.
      planner: keyword arguments for `planners.PlannerSettings` (may be empty).
      arms: the arm model (`[arms]`; default point arms).
      n_trials: number of trials, indices 0 … n_trials-1 (docs/model.md §11).
      seed: sweep seed; every random draw derives from (seed, trial index).
      out: output directory.
      workers: host planning processes; None lets the runner choose.
      batch_size: the most trials simulated at once (the trials go in the fewest
        batches of at most this many, of one padded size); None: the backend's
        (`api.default_batch`: 4096 on the CPU, 131 072 per device used on accelerators).
      chunk_ticks: the most ticks a device call advances a trial before returning to
        the host (in whole loop iterations of `batch.SimConfig.motion_ticks()` ticks each);
        None: the backend's (`batch.AUTO_SCHEDULE` chunk).
      devices: the most devices a batch is split over (`runner.devices_for`); None:
        all of JAX's default backend (on the CPU one per core, `bivo_jax.cpu_devices`).
    """

    params: Params = dataclasses.field(default_factory=Params)
    scene: Scene = DEFAULT_SCENE
    planner: dict[str, Any] = dataclasses.field(default_factory=dict)
    arms: ArmsConfig = ArmsConfig()
    n_trials: int = 1000
    seed: int = 0
    out: Path = Path("runs/latest")
    workers: int | None = None
    batch_size: int | None = None
    chunk_ticks: int | None = None
    devices: int | None = None

    def __post_init__(self):
        _check_run_values({k: getattr(self, k) for k in RUN_KEYS}, where="RunConfig")
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "planner", dict(self.planner))

    def planner_settings(self):
        """`planners.PlannerSettings(**planner)`; imports OMPL on first use."""
        from planners import PlannerSettings

        return PlannerSettings(**self.planner)


def _check_run_values(values: Mapping[str, Any], where: str) -> None:
    def integer(name: str, lo: int, hi: int | None = None, optional: bool = False):
        value = values[name]
        if value is None and optional:
            return
        bad = isinstance(value, bool) or not isinstance(value, int)
        bad = bad or value < lo or (hi is not None and value > hi)
        if bad:
            allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
            raise ValueError(f"{where}: {name} = {value!r}: must be {allowed}")

    integer("n_trials", 1)
    integer("seed", 0, 2**63 - 1)
    integer("workers", 1, optional=True)
    integer("batch_size", 1, optional=True)
    integer("chunk_ticks", 1, optional=True)
    integer("devices", 1, optional=True)
    if not isinstance(values["out"], (str, Path)) or str(values["out"]) == "":
        raise ValueError(f"{where}: out = {values['out']!r}: must be a directory path")


def check_planner(planner: Mapping[str, Any], where: str) -> None:
    """Check a [planner] table (of a config or a sweep file) against `planners.PlannerSettings`
    when that is importable.

    Unknown keys and values that PlannerSettings rejects (ValueError/TypeError)
    become a ValueError naming the file; without OMPL the check is skipped and
    the dict is checked when the planners are built.
    """
    try:
        from planners import PlannerSettings
    except ImportError:
        return
    known = {f.name for f in dataclasses.fields(PlannerSettings)}
    unknown = sorted(set(planner) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} in [planner]; known keys: {', '.join(sorted(known))}")
    try:
        PlannerSettings(**planner)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: [planner] {exc}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a config file; unreadable or malformed files raise ValueError naming the file."""
    path = Path(path)
    data = load_toml(path, "config file")
    for key, value in data.items():
        if key not in TABLES:
            raise ValueError(f"{path}: unknown table or key {key!r}; known tables: {', '.join(TABLES)}")
        if not isinstance(value, dict):
            raise ValueError(f"{path}: {key!r} must be a table [{key}]")
    unknown = sorted(set(data.get("run", {})) - set(RUN_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown key {unknown[0]!r} in [run]; known keys: {', '.join(RUN_KEYS)}")
    return data


def load_config(
    path: str | Path | None = None,
    *,
    params: Mapping[str, Any] | None = None,
    scene: Mapping[str, Any] | None = None,
    planner: Mapping[str, Any] | None = None,
    run: Mapping[str, Any] | None = None,
    arms: Mapping[str, Any] | None = None,
) -> RunConfig:
    """Build a validated RunConfig from an optional TOML file plus overrides.

    Each override mapping is merged over the file's table of the same name, so
    an override wins; keys whose value is None are ignored (an option not
    given). Without a file, defaults are used (docs/model.md §2, the default scene).

    Raises:
      ValueError naming the file (or "overrides") and the offending table, key
      or field.
    """
    data = read_toml(path) if path is not None else {}
    where = str(path) if path is not None else "overrides"

    def merged(table: str, override: Mapping[str, Any] | None) -> dict[str, Any]:
        out = dict(data.get(table, {}))
        out.update({k: v for k, v in (override or {}).items() if v is not None})
        return out

    run_values = merged("run", run)
    unknown = sorted(set(run_values) - set(RUN_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} in [run]; known keys: {', '.join(RUN_KEYS)}")
    defaults = {f.name: f.default for f in dataclasses.fields(RunConfig) if f.name in RUN_KEYS}
    run_values = {**defaults, **run_values}
    _check_run_values(run_values, where=f"{where}: [run]")
    run_values["out"] = Path(run_values["out"])

    try:
        built_params = Params.from_mapping(with_preset(merged("params", params)))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: [params] {exc}") from None

    scene_values = merged("scene", scene)
    try:
        built_scene = Scene.from_mapping(scene_values) if scene_values else DEFAULT_SCENE
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{where}: [scene] {exc}") from None

    try:
        check_placeable(built_scene, built_params.n_objects, run_values["seed"], run_values["n_trials"])
    except ValueError as exc:
        raise ValueError(f"{where}: [params] {exc}") from None

    planner_values = merged("planner", planner)
    check_planner(planner_values, where)

    try:
        built_arms = ArmsConfig.from_mapping(merged("arms", arms))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: [arms] {exc}") from None

    return RunConfig(params=built_params, scene=built_scene, planner=planner_values, arms=built_arms, **run_values)
