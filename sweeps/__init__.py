"""Sweeps: TOML grids of cells run resumably through `bivo_jax.api.run_cell`.

| name                 | what it does                                                      |
|----------------------|-------------------------------------------------------------------|
| `load_sweep`         | read and validate a sweep file into a `SweepConfig` of `Cell`s    |
| `sweep_from_mapping` | the same from a parsed TOML document                              |
| `run_sweep`          | compute every unfinished cell in atomic Parquet parts             |
| `load_results`       | all rows of every finished cell under a directory                 |
| `load_cells`, `load_sweeps` | the manifests (specs, compute and wall times)              |
| `sweep_main`         | `bivo sweep FILE.toml …` (also `python -m sweeps FILE.toml …`)   |

The thesis experiments are the `*.toml` files next to this module; see
`sweeps/README.md`.
"""

from pathlib import Path

from sweeps.runner import (
    Cell,
    SweepConfig,
    SweepError,
    SweepResult,
    cell_finished,
    cell_progress,
    compute_cells,
    consolidate_cell,
    load_cells,
    load_results,
    load_sweep,
    load_sweeps,
    make_cell,
    part_ranges,
    run_sweep,
    sweep_from_mapping,
    sweep_main,
)

# The thesis experiments shipped with the package.
EXPERIMENTS_DIR = Path(__file__).resolve().parent


def experiment_files() -> list[Path]:
    """The sweep files of the thesis experiments, sorted by name."""
    return sorted(EXPERIMENTS_DIR.glob("*.toml"))


__all__ = [
    "Cell", "SweepConfig", "SweepError", "SweepResult", "cell_finished", "cell_progress", "compute_cells",
    "consolidate_cell", "experiment_files", "load_cells", "load_results", "load_sweep", "load_sweeps",
    "make_cell", "part_ranges", "run_sweep", "sweep_from_mapping", "sweep_main",
]
