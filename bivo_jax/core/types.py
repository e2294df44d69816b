"""The core's data (STYLE §1): one trial, no batch axis.

| name        | kind                 | what it holds                                             |
|-------------|----------------------|-----------------------------------------------------------|
| `SimParams` | traced parameters    | docs/model.md §2 lengths, tick counts, obstacles, the arm model; the velocity functions (static) |
| `Task`      | traced, one trial    | the planned legs as a padded path table, objects, script  |
| `State`     | traced, one trial    | arm FSMs, the active adjustment, counters, motion cache   |

Enums (`MOVE`/`PAUSE`/`DONE`, `FREE`/`ADJUSTED`, `REQ_*`) and the tolerances of docs/model.md live here
too, so every stage reads them from one place.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..params import RESET_POINTS, SLOW_HYSTERESES, Params
from .arms import ArmModel, PointArms
from .registry import VELOCITY_FUNCTIONS

ARRIVAL_TOL = 1e-6  # m: an arm within 1 µm of its leg end has arrived (docs/model.md §6)
GROWTH_TOL = 1e-9  # m per tick: "departing" arms separate faster than this (docs/model.md §5)
# the radius of the sphere a DONE arm is replanned around (docs/model.md §6: δc plus 5 mm of clearance)
DONE_ARM_MARGIN = 0.005  # m

MOVE, PAUSE, DONE = 0, 1, 2
FREE, ADJUSTED = 0, 1
REQ_NONE, REQ_DEADLOCK, REQ_DONE_ARM = 0, 1, 2


def _dataclass_pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


# ---- the three kinds of data (STYLE §1) ---------------------------------------------


@_dataclass_pytree
class SimParams:
    """Dynamic numeric parameters (traced; changing them does not recompile).

    boxes: (nb, 2, 3) static obstacle centres and half extents, m.
    spheres: (ns, 4) static sphere centres and radii, m.
    arms: the arm model (`arms.ArmModel`), a pytree: its arrays are traced too.
    """

    s0: jax.Array
    s_step: jax.Array
    detection_range: jax.Array
    safety_radius: jax.Array
    m: jax.Array
    k_scale: jax.Array
    collision_distance: jax.Array
    pause_ticks: jax.Array
    deadlock_ticks: jax.Array
    max_ticks: jax.Array
    velocity_function: jax.Array
    reset_last: jax.Array
    hysteresis: jax.Array
    boxes: jax.Array
    spheres: jax.Array
    arms: ArmModel = PointArms()
    # the velocity functions (`registry.VELOCITY_FUNCTIONS` when built), in the order
    # `velocity_function` indexes: static, so a function registered later is a new program
    velocity_functions: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    @staticmethod
    def build(p: Params, boxes=(), spheres=(), dtype=jnp.float32, arms: ArmModel = PointArms()) -> "SimParams":
        p.validate()
        f = lambda v: jnp.asarray(v, dtype)
        i = lambda v: jnp.asarray(v, jnp.int32)
        box_arr = np.array([[b.center, b.half_extents] for b in boxes], dtype=float).reshape(-1, 2, 3)
        sph_arr = np.array([[*s.center, s.radius] for s in spheres], dtype=float).reshape(-1, 4)
        return SimParams(
            s0=f(p.step_length),
            s_step=f(p.step_function_length),
            detection_range=f(p.detection_range),
            safety_radius=f(p.safety_radius),
            m=f(p.m),
            k_scale=f(p.k_scale),
            collision_distance=f(p.collision_distance),
            pause_ticks=i(p.pause_ticks),
            deadlock_ticks=i(p.deadlock_ticks),
            max_ticks=i(p.max_ticks),
            velocity_function=i(list(VELOCITY_FUNCTIONS).index(p.velocity_function)),
            reset_last=jnp.asarray(p.reset_point == RESET_POINTS[1]),
            hysteresis=jnp.asarray(p.slow_hysteresis == SLOW_HYSTERESES[1]),
            boxes=f(box_arr),
            spheres=f(sph_arr),
            arms=arms,
            velocity_functions=tuple(VELOCITY_FUNCTIONS.values()),
        )


@_dataclass_pytree
class Task:
    """One trial's task on the device (see `bivo_jax.tasks.TaskArrays`)."""

    paths_pts: jax.Array  # (L + 2, W, 3) the planned legs, then each arm's replan slot (row L + arm)
    paths_cum: jax.Array  # (L + 2, W) arc lengths, +inf padded
    paths_n: jax.Array  # (L + 2,) waypoints in use
    paths_len: jax.Array  # (L + 2,)
    legs_ok: jax.Array  # (L,)
    leg_kind: jax.Array  # (L,)
    start: jax.Array  # (2, 3)
    objects: jax.Array  # (N, 3)
    side: jax.Array  # (N,) arm that owns each object under HCSM's side split
    marks: jax.Array  # (M, 3) points of interest (double-intersection crossings); M may be 0
    script_legs: jax.Array  # (2, P)
    script_pauses: jax.Array  # (2, P)
    initial_pause: jax.Array  # (2,)


@_dataclass_pytree
class State:
    """One trial's dynamic state. Per-arm fields have a leading axis of 2.

    path (2,): row of `Task.legs_*` the arm follows (a leg, or its replan slot);
    path_len (2,), goal (2, 3): that path's length and end, cached.
    kind (2,): the current leg's KIND_* (what arriving means).
    s (2,): arc length along it; anchor_s, x, mode, mu: s = anchor_s + d(x);
    vf_aux (2,): the velocity function's `aux` of mu (`velocity.velocity_aux`), written with it.
    slow: arm slowed by the active adjustment (-1 none); c_fast: the fast
    arm's collision point as arc length (inf: no path reset).
    booked: this tick's bookkeeping has run; pending: a prediction is due.
    seg_* (per arm): the `path_segment` the motion last used, valid for arc lengths
    in [seg_lo, seg_hi) of the current path (empty after a path change); a tick
    whose step leaves it waits (seg_due) for the next gathered step to look up
    the segment at seg_want, so the motion itself never gathers from the path table.
    arm: the arm model's own metrics (`ArmModel.init_samples`; `{}` for point arms).
    req_*: a suspended trial's request to the host planner: its kind, the arm to replan
    (req_arm) and the size of the volume to plan around. The volume's centre is the other
    arm's position, pos[1 - req_arm], for both kinds (a deadlock's stopped arm, a DONE arm),
    and a suspended trial does not move, so the host reads it there (`runner._requests`)
    and it has no field. A deadlock's temporary obstacle (docs/model.md §6) lives only in that
    request: no later replan and nothing in the loop treat it as an obstacle, so "removed
    by a prediction that finds no run" changes nothing that can be observed.
    """

    phase: jax.Array
    pause_end: jax.Array
    leg: jax.Array
    path: jax.Array
    path_len: jax.Array
    goal: jax.Array
    kind: jax.Array
    anchor_s: jax.Array
    x: jax.Array
    mode: jax.Array
    mu: jax.Array
    vf_aux: jax.Array
    s: jax.Array
    pos: jax.Array
    estop: jax.Array
    estop_episode: jax.Array
    held: jax.Array
    script_step: jax.Array
    carrying: jax.Array
    done_replanned: jax.Array
    claimed: jax.Array
    bowl_lock: jax.Array
    turn: jax.Array
    t: jax.Array
    status: jax.Array
    end_tick: jax.Array
    slow: jax.Array
    c_fast: jax.Array
    episode_arm: jax.Array
    prox_arm: jax.Array
    prev_sep: jax.Array
    deadlock_ticks: jax.Array
    in_collision: jax.Array
    in_env: jax.Array
    pending: jax.Array
    booked: jax.Array
    req_kind: jax.Array
    req_arm: jax.Array
    req_size: jax.Array
    n_replans: jax.Array
    velocity_adjustments: jax.Array
    adjustment_updates: jax.Array
    emergency_stops: jax.Array
    path_recalculations: jax.Array
    unresolved_deadlocks: jax.Array
    collisions_arm_arm: jax.Array
    collisions_arm_env: jax.Array
    predictions: jax.Array
    collisions_detected: jax.Array
    marks_hit: jax.Array
    min_separation: jax.Array
    seg_a: jax.Array
    seg_b: jax.Array
    seg_c0: jax.Array
    seg_c1: jax.Array
    seg_lo: jax.Array
    seg_hi: jax.Array
    seg_want: jax.Array
    seg_due: jax.Array
    arm: dict

    def replace(self, **kw) -> "State":
        return dataclasses.replace(self, **kw)


COUNTERS = (
    "velocity_adjustments",
    "adjustment_updates",
    "emergency_stops",
    "path_recalculations",
    "unresolved_deadlocks",
    "collisions_arm_arm",
    "collisions_arm_env",
    "predictions",
    "collisions_detected",
)
