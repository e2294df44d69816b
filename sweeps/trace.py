"""Record one trial for the report's 3D figure (thesis figs. 4.2.5, 3.7.1).

    python -m sweeps.trace RESULTS_DIR [--trial N] [--seed S] [--model M] [--out FILE]

plans one pick-and-place trial of the default parameters, runs it through the
NumPy oracle (`bivo_jax.oracle`, the executable reading of docs/model.md that the
JAX simulator is tested against) and writes `RESULTS_DIR/trace.npz`, which
`bivo report RESULTS_DIR` draws. Without `--trial`, the trial is the first of
the VO cell in RESULTS_DIR whose deadlock was resolved by a replan (so the
figure shows a temporary box), else the first with a velocity adjustment,
else trial 0.

The file holds `bivo_jax.report.TRACE_KEYS`: pos (T, 2, 3), t (T,) s, estop
(T, 2), collision_points (K, 2, 3) (each prediction's collision point of arm
1 and arm 2; NaN where an arm has none) and collision_ticks (K,), temp_box_center (M, 3),
temp_box_half (M,), objects, bowl, homes, plus trial, seed and model.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from bivo_jax.oracle import Oracle
from bivo_jax.params import Params


class RecordingOracle(Oracle):
    """The oracle, also recording collision points, temporary volumes and e-stops per tick."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.collision_points: list[np.ndarray] = []
        self.collision_ticks: list[int] = []
        self.box_centers: list[np.ndarray] = []
        self.box_halves: list[float] = []
        self.estops: list[list[bool]] = []

    def slow_down(self, slow: int, mu: float, c_fast: float, t: int):
        super().slow_down(slow, mu, c_fast, t)
        points = np.full((2, 3), np.nan)
        arm, fast = self.arms[slow], self.arms[1 - slow]
        if arm.path is not None:
            points[slow] = arm.path.at(min(arm.anchor_s + mu, arm.path.length))
        if fast.path is not None and math.isfinite(c_fast):
            points[1 - slow] = fast.path.at(c_fast)
        self.collision_points.append(points)
        self.collision_ticks.append(t)

    def deadlock(self, t: int):
        super().deadlock(t)
        if self.temp_obstacle is not None:
            center, _, size = self.temp_obstacle
            self.box_centers.append(np.asarray(center, float))
            self.box_halves.append(float(size))

    def tick(self, t: int):
        super().tick(t)
        self.estops.append([bool(a.estop) for a in self.arms])


def pick_trial(results_dir: Path) -> int:
    """The first VO (default parameters) trial with a resolved deadlock, else one with an adjustment, else 0."""
    from bivo_jax.report import select
    from sweeps.runner import load_results

    df = load_results(results_dir)
    if df.empty:
        return 0
    rows = select(df, "pick_and_place", models=["vo"]).sort_values(["seed", "trial"])
    for mask in (rows["path_recalculations"] > 0, rows["velocity_adjustments"] > 0):
        hit = rows.loc[mask & (rows["status"].astype(str) == "ok")]
        if not hit.empty:
            return int(hit.iloc[0]["trial"])
    return 0


def record_trial(trial: int, *, seed: int = 0, model: str = "vo", params: Params | None = None,
                 planner: dict | None = None) -> dict[str, np.ndarray]:
    """Plan and simulate one pick-and-place trial; the arrays of a trace file."""
    from planners import PlannerSettings

    from bivo_jax import api
    from bivo_jax.scene import DEFAULT_SCENE

    params = (params or Params()).validate()
    settings = PlannerSettings(**dict(planner or {}))
    (task,) = api.build_pick_and_place(DEFAULT_SCENE, params, seed=seed, trials=[trial], planner=settings)
    replanner = api.HostReplanner(DEFAULT_SCENE, params, seed, settings)
    try:
        oracle = RecordingOracle(task, params, replanner, True, trial, model)
        result = oracle.run()
    finally:
        close = getattr(replanner, "close", None)
        if close is not None:
            close()
    pos = np.asarray(result.trace, float)
    estop = np.asarray(oracle.estops[: len(pos)], bool).reshape(-1, 2)
    if len(estop) < len(pos):
        estop = np.vstack([estop, np.zeros((len(pos) - len(estop), 2), bool)])
    return {
        "pos": pos,
        "t": np.arange(len(pos)) * params.tau,
        "estop": estop,
        "collision_points": np.asarray(oracle.collision_points, float).reshape(-1, 2, 3),
        "collision_ticks": np.asarray(oracle.collision_ticks, np.int64),
        "temp_box_center": np.asarray(oracle.box_centers, float).reshape(-1, 3),
        "temp_box_half": np.asarray(oracle.box_halves, float),
        "objects": np.asarray(task.objects, float),
        "bowl": np.asarray(DEFAULT_SCENE.bowl, float),
        "homes": np.asarray(DEFAULT_SCENE.homes, float),
        "trial": np.asarray(trial),
        "seed": np.asarray(seed),
        "model": np.asarray(model),
        "status": np.asarray(int(result.status)),
    }


def write_trace(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write a trace file atomically (`bivo_jax.io.atomic_write`)."""
    from bivo_jax.io import atomic_write

    def write(tmp: Path):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return atomic_write(path, write, make_parents=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.trace", description=__doc__.split("\n\n")[0])
    parser.add_argument("results", metavar="RESULTS_DIR", help="sweep results (where trace.npz goes)")
    parser.add_argument("--trial", type=int, help="trial index (default: chosen from the results)")
    parser.add_argument("--seed", type=int, default=0, help="sweep seed (default 0)")
    parser.add_argument("--model", default="vo", help="coordination model (default vo)")
    parser.add_argument("--out", help="trace file (default RESULTS_DIR/trace.npz)")
    args = parser.parse_args(argv)
    results = Path(args.results)
    trial = args.trial if args.trial is not None else pick_trial(results)
    arrays = record_trial(trial, seed=args.seed, model=args.model)
    path = write_trace(Path(args.out) if args.out else results / "trace.npz", arrays)
    print(f"trial {trial} (seed {args.seed}, {args.model}): {len(arrays['pos'])} ticks, "
          f"{len(arrays['collision_points'])} collision predictions, {len(arrays['temp_box_center'])} temporary "
          f"boxes -> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
