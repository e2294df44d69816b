"""The one-trial core of the simulator (docs/model.md §3–§6): no batch axis anywhere.

Every stage is a pure function `stage(structure, sp, task, state) -> state` of one
trial (the MJX shape: static structure, traced parameters, data):

| module        | owns                                                               |
|---------------|--------------------------------------------------------------------|
| `structure`   | `Structure`: the static mode, coordination model, DONE-arm replan    |
| `types`       | `SimParams` (traced), `Task`, `State`; enums, tolerances             |
| `registry`    | the variants by name: `VELOCITY_FUNCTIONS`, `MODELS`                 |
| `coordination`| the coordination models (docs/model.md §7): entries of hooks                  |
| `arms`        | the arm model interface (`ArmModel`) and the point arms, `PointArms`       |
| `mjx_arms`    | `MjxArms`: RCM instrument shafts measured in MuJoCo MJX (docs/arms.md) |
| `rcm`         | the RCM arms' closed-form inverse kinematics; segment–segment distance |
| `geometry`    | arc-length lookup on the padded path table; written-out (safe) norms |
| `velocity`    | the velocity functions d(x) (docs/model.md §6): entries of laws               |
| `state`       | `init_state` and the masked updates the stages write with            |
| `bookkeeping` | step (1): leg ends, pauses, leg starts, claims, completion, timeout  |
| `predict`     | step (2): the collision run (docs/model.md §5) and the response to it         |
| `advance`     | steps (3)–(8): e-stop, velocity, hold, move, metrics, reset, deadlock |
| `deadlock`    | which arm a deadlock replans, and to where (docs/model.md §6.11)     |
| `step`        | `step`: one tick of one trial, the stages composed                   |
| `rollout`     | `rollout`: a fixed horizon of `step`s that `jax.grad` passes through  |

The batch layer (`bivo_jax.batch`) runs the same stages over a batch, with slots,
quick predictions and fast-forwarding for speed; the core does not know it exists.
"""

from .rollout import rollout
from .step import step

__all__ = ["rollout", "step"]
