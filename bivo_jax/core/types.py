"""The core's data (STYLE §1): one trial, no batch axis.

| name        | kind                 | what it holds                                             |
|-------------|----------------------|-----------------------------------------------------------|
| `SimParams` | traced parameters    | docs/model.md §2 lengths, tick counts, obstacles, the arm model; the velocity functions (static) |
| `Task`      | traced, one trial    | the planned legs as a padded path table, objects, script  |
| `State`     | traced, one trial    | groups: `ArmState` (per arm), `TrialState`, `PairState`, `Request`, `Counters`, `Sched` |

Enums (`MOVE`/`PAUSE`/`DONE`/`WAIT`, `FREE`/`ADJUSTED`, `REQ_*`) and the tolerances of docs/model.md live here
too, so every stage reads them from one place.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..params import DEADLOCK_SHAPES, RESET_POINTS, SLOW_HYSTERESES, Params
from .arms import ArmModel, PointArms
from .registry import VELOCITY_FUNCTIONS

ARRIVAL_TOL = 1e-6  # m: an arm within 1 µm of its leg end has arrived (docs/model.md §6)
GROWTH_TOL = 1e-9  # m per tick: "departing" arms separate faster than this (docs/model.md §5)
# the radius of the sphere a DONE arm is replanned around (docs/model.md §6: δc plus 5 mm of clearance)
DONE_ARM_MARGIN = 0.005  # m

MOVE, PAUSE, DONE = 0, 1, 2
# mid-leg, standing until the other arm's swapped leg ends (docs/model.md §6.11, `swap`)
WAIT = 3
FREE, ADJUSTED = 0, 1
REQ_NONE, REQ_DEADLOCK, REQ_DONE_ARM = 0, 1, 2


def _dataclass_pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


class _Record:
    """`replace` for the state's frozen dataclasses: `st.replace(arm=st.arm.replace(s=...))`."""

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)


# ---- the three kinds of data (STYLE §1) ---------------------------------------------


@_dataclass_pytree
class SimParams:
    """Dynamic numeric parameters (traced; changing them does not recompile).

    boxes: (nb, 2, 3) static obstacle centres and half extents, m.
    spheres: (ns, 4) static sphere centres and radii, m.
    arms: the arm model (`arms.ArmModel`), a pytree: its arrays are traced too.
    deadlock_box, deadlock_sphere: the temporary volume's half-extent b and shape, which
    the deadlock resolution tests goals against (docs/model.md §6.11).
    deadlock_resolution (static): `params.DEADLOCK_RESOLUTIONS`; "thesis" compiles no
    code of the other two, so the default's program is the thesis' alone.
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
    deadlock_box: jax.Array
    deadlock_sphere: jax.Array
    boxes: jax.Array
    spheres: jax.Array
    arms: ArmModel = PointArms()
    # the velocity functions (`registry.VELOCITY_FUNCTIONS` when built), in the order
    # `velocity_function` indexes: static, so a function registered later is a new program
    velocity_functions: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    deadlock_resolution: str = dataclasses.field(default="thesis", metadata=dict(static=True))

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
            deadlock_box=f(p.deadlock_box),
            deadlock_sphere=jnp.asarray(p.deadlock_shape == DEADLOCK_SHAPES[1]),
            boxes=f(box_arr),
            spheres=f(sph_arr),
            arms=arms,
            velocity_functions=tuple(VELOCITY_FUNCTIONS.values()),
            deadlock_resolution=p.deadlock_resolution,
        )


@_dataclass_pytree
class Task:
    """One trial's task on the device (see `bivo_jax.tasks.TaskArrays`)."""

    paths_pts: jax.Array  # (L + A, W, 3) the planned legs, then each arm's replan slot (row L + arm)
    paths_cum: jax.Array  # (L + A, W) arc lengths, +inf padded
    paths_n: jax.Array  # (L + A,) waypoints in use
    paths_len: jax.Array  # (L + A,)
    legs_ok: jax.Array  # (L,)
    leg_kind: jax.Array  # (L,)
    start: jax.Array  # (A, 3) each arm's start (A arms: the one pair, 2, is wired)
    objects: jax.Array  # (N, 3)
    side: jax.Array  # (N,) arm that owns each object under HCSM's side split
    marks: jax.Array  # (M, 3) points of interest (double-intersection crossings); M may be 0
    script_legs: jax.Array  # (A, P)
    script_pauses: jax.Array  # (A, P)
    initial_pause: jax.Array  # (A,)


@_dataclass_pytree
class ArmState(_Record):
    """Each arm's state: every field has a leading arm axis (A arms; the stages wire one pair,
    arms 0 and 1, through `state.other`, `state.partner` and `state.pair_rows`).

    phase: MOVE / PAUSE / DONE, or WAIT (standing mid-leg while the other arm's swapped leg runs,
    docs/model.md §6.11); pause_end: the tick its pause ends; leg: the leg it is on
    (-1: none yet); path: the row of `Task.paths_*` it follows (a leg, or its replan slot);
    path_len, goal (, 3): that path's length and end, cached; kind: the current leg's
    KIND_* (what arriving means); s: the arc length along it; anchor_s, x, mode, mu:
    s = anchor_s + d(x) (mode FREE or ADJUSTED); vf_aux: the velocity function's `aux` of mu
    (`velocity.velocity_aux`), written with it; pos (, 3): the tool tip; estop: stopped;
    estop_episode: inside an e-stop episode (what `emergency_stops` counts); held: held by
    the fast-arm rule; script_step: the scripted step it is on; carrying: the object it
    carries (-1: none); done_replanned: its leg was replanned around a DONE arm; in_env:
    it touches a static obstacle (an onset is counted).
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
    in_env: jax.Array


@_dataclass_pytree
class TrialState(_Record):
    """The trial's clock and status, and the task's bookkeeping.

    t: the clock (ticks); status: a `status` code; end_tick: the tick it ended at (0 while
    running). claimed (N,): the objects claimed; bowl_lock: HCSM's, the arm holding the bowl
    (-1: free); turn: Sequential's, the arm whose cycle it is; marks_hit: a bit per mark of
    `Task.marks` a response was about (docs/model.md §8).
    """

    t: jax.Array
    status: jax.Array
    end_tick: jax.Array
    claimed: jax.Array
    bowl_lock: jax.Array
    turn: jax.Array
    marks_hit: jax.Array


@_dataclass_pytree
class PairState(_Record):
    """What belongs to the pair of arms, not to either (scalars of the trial; arm indices
    are -1 for none).

    slow: the arm slowed by the active adjustment; c_fast: the fast arm's collision point
    as arc length (inf: no path reset); episode_arm: the slowed arm of the velocity
    adjustment episode under way (docs/model.md §8); prox_arm: the arm stopped by the
    proximity rule; prev_sep: the separation at the previous tick's start (the safety
    check's); deadlock_ticks: the deadlock timer; in_collision: the arms are within the
    collision distance (an onset is counted); min_separation: the tool tips' smallest
    separation so far.
    """

    slow: jax.Array
    c_fast: jax.Array
    episode_arm: jax.Array
    prox_arm: jax.Array
    prev_sep: jax.Array
    deadlock_ticks: jax.Array
    in_collision: jax.Array
    min_separation: jax.Array


@_dataclass_pytree
class Request(_Record):
    """A suspended trial's request to the host planner (docs/model.md §6), int32 scalars but `size`.

    kind: REQ_* (REQ_NONE once answered); arm: the arm to replan; size: the size of the
    volume to plan around; n_replans: the requests answered so far (a replan's seed).
    The volume's centre is the other arm's position for both kinds (a deadlock's stopped
    arm, or its held arm after a swap, docs/model.md §6.11; a DONE arm), and a suspended
    trial does not move, so the host reads it there (`runner._requests`) and it has no
    field; the goal is the arm's `goal`. A deadlock's temporary obstacle lives only
    in that request: no later replan and nothing in the loop treat it as an obstacle, so
    "removed by a prediction that finds no run" changes nothing that can be observed.
    """

    kind: jax.Array
    arm: jax.Array
    size: jax.Array
    n_replans: jax.Array


@_dataclass_pytree
class Counters(_Record):
    """The trial's event counts (docs/model.md §8), int32 scalars: each is a row column."""

    velocity_adjustments: jax.Array
    adjustment_updates: jax.Array
    emergency_stops: jax.Array
    path_recalculations: jax.Array
    unresolved_deadlocks: jax.Array
    collisions_arm_arm: jax.Array
    collisions_arm_env: jax.Array
    predictions: jax.Array
    collisions_detected: jax.Array


COUNTERS = tuple(f.name for f in dataclasses.fields(Counters))  # the counters' row columns, in order


@_dataclass_pytree
class Sched(_Record):
    """The schedule: which stage is due, and the motion's segment cache. The batch layer
    schedules its slots by them (docs/architecture.md); the stages read and write them
    where they must, and `step` composes the stages by them.

    booked: this tick's bookkeeping has run; pending: a prediction is due (docs/model.md §6:
    at a leg's start or end, a velocity reset, a replan).
    seg_* (per arm, a leading arm axis): the `path_segment` the motion last used, valid for
    arc lengths in [seg_lo, seg_hi) of the current path (empty after a path change); a
    tick whose step leaves it waits (seg_due) for the next gathered step to look up the
    segment at seg_want, so the motion itself never gathers from the path table.
    """

    pending: jax.Array
    booked: jax.Array
    seg_a: jax.Array
    seg_b: jax.Array
    seg_c0: jax.Array
    seg_c1: jax.Array
    seg_lo: jax.Array
    seg_hi: jax.Array
    seg_want: jax.Array
    seg_due: jax.Array


@_dataclass_pytree
class State(_Record):
    """One trial's dynamic state, in groups by what each field belongs to.

    arm: each arm's state (`ArmState`, a leading arm axis).
    trial: the trial's clock, status and task bookkeeping (`TrialState`).
    pair: the pair of arms' adjustment, stops and separation (`PairState`).
    request: a suspended trial's request to the host planner (`Request`).
    counters: the event counts (`Counters`).
    sched: which stage is due, and the motion's segment cache (`Sched`).
    samples: the arm model's own metrics (`ArmModel.init_samples`; `{}` for point arms).
    """

    arm: ArmState
    trial: TrialState
    pair: PairState
    request: Request
    counters: Counters
    sched: Sched
    samples: dict
