"""bivo_jax: a batch evaluator of the thesis' two-arm velocity-obstacle framework.

Public API:

| name                   | what it is                                                  |
|------------------------|-------------------------------------------------------------|
| `Params`               | validated algorithm parameters (SPEC §2)                    |
| `Scene`, `Box`, `Sphere`, `DEFAULT_SCENE` | scenes as data (SPEC §1)                 |
| `TrialTask`, `scripted_task`, `stack_tasks` | trials on the host; bring your own paths |
| `simulate`, `trace`    | run a padded batch on the device (`bivo_jax.runner`)        |
| `simulate_trial`       | the NumPy oracle, one trial (`bivo_jax.oracle`)             |
| `build_pick_and_place`, `HostReplanner`, `run_pick_and_place` | end-to-end jobs (`bivo_jax.api`) |
| `to_dataframe`, `summarize`, `status_counts`, `write_results` | result tables (`bivo_jax.results`) |

Modules that jit (`core`, `batch`, `runner`) never import OMPL; `planners` is host-only.
"""

from . import cpu_devices as _cpu_devices

_cpu_devices.configure()  # before any JAX operation: one CPU device per core

from .params import Params  # noqa: E402
from .scene import DEFAULT_SCENE, Box, Scene, Sphere  # noqa: E402
from .tasks import TrialTask, scripted_task, stack_tasks  # noqa: E402
from .oracle import simulate_trial  # noqa: E402
from .runner import simulate, trace  # noqa: E402
from .api import HostReplanner, build_pick_and_place, run_pick_and_place  # noqa: E402
from .results import status_counts, summarize, to_dataframe, write_results  # noqa: E402

__all__ = [
    "Params", "Scene", "Box", "Sphere", "DEFAULT_SCENE", "TrialTask", "scripted_task", "stack_tasks",
    "simulate", "trace", "simulate_trial", "HostReplanner", "build_pick_and_place", "run_pick_and_place",
    "to_dataframe", "summarize", "status_counts", "write_results",
]
