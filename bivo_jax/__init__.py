"""bivo_jax: a batch evaluator of the thesis' two-arm velocity-obstacle framework.

Public API:

| name                   | what it is                                                  |
|------------------------|-------------------------------------------------------------|
| `Params`               | validated algorithm parameters (docs/model.md §2)                    |
| `Scene`, `Box`, `Sphere`, `DEFAULT_SCENE` | scenes as data (docs/model.md §1)                 |
| `TrialTask`, `scripted_task`, `stack_tasks` | trials on the host; bring your own paths |
| `simulate`, `trace`    | run a padded batch on the device (`bivo_jax.runner`)        |
| `simulate_trial`       | the NumPy oracle, one trial (`bivo_jax.oracle`)             |
| `build_pick_and_place`, `HostReplanner`, `run_pick_and_place` | end-to-end jobs (`bivo_jax.api`) |
| `to_dataframe`, `summarize`, `status_counts`, `write_results` | result tables (`bivo_jax.results`) |

Each name is imported from its module when it is first used, so importing the
package, or a host-side module of it (`scene`, `params`, `io`, ...), does not
import JAX: the planner's worker processes import `bivo_jax.scene` and never
load JAX. `bivo_jax.runner` gives JAX's CPU backend one device per core when it
is imported (`bivo_jax.cpu_devices`).

Modules that jit (`core`, `batch`, `runner`) never import OMPL; `planners` is host-only.
"""

import importlib

_EXPORTS = {
    "Params": "params",
    "Scene": "scene", "Box": "scene", "Sphere": "scene", "DEFAULT_SCENE": "scene",
    "TrialTask": "tasks", "scripted_task": "tasks", "stack_tasks": "tasks",
    "simulate_trial": "oracle",
    "simulate": "runner", "trace": "runner",
    "HostReplanner": "api", "build_pick_and_place": "api", "run_pick_and_place": "api",
    "to_dataframe": "results", "summarize": "results", "status_counts": "results", "write_results": "results",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    """A public name, imported from its module on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
