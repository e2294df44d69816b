"""The jitted, vmapped simulator of SPEC §3–§6.

One trial's tick is written for a single trial as three pure stages, and the
trial batch appears once, in `_iteration` (STYLE §2):

| stage          | SPEC §6 order | what it does                                        |
|----------------|---------------|-----------------------------------------------------|
| `bookkeeping`  | (1)           | leg ends, pauses, leg starts, object claims         |
| `predict`      | (2)           | collision run, slow-arm rule, common goal, DONE arm |
| `advance`      | (3)–(8)       | e-stop, velocity functions, hold, move, metrics,    |
|                |               | reset check, deadlock timer; then t += 1            |

Predictions are rarer than ticks (hundreds per trial against ~10⁴ ticks) and each
walks a horizon of thousands of ticks, so computing one for every trial on
every tick (which `vmap` of a `cond` would do) is out of the question. Leg
ends and pause ends are rarer still, and bookkeeping touches most of the
state. So each iteration first marks booked every trial whose bookkeeping is
a no-op (`booking_due` is a cheap test), then gathers at most `slots(B)`
trials whose bookkeeping or prediction is due, books and predicts those, and
scatters them back; a due trial that found no slot simply does not advance
this iteration. Most predictions, though, are of one kind that needs no search:
a slow-down that stopped the slow arm has the fast arm at its collision point
the next tick, and the prediction its reset asks for finds the arms within δc
and closing in, a run from k = 0, tick after tick until they stop closing in
(~90 % of a pick-and-place trial's ~600 predictions). Those are settled from
the two ticks k = 0, 1 in slots of their own (`_quick_predictions`, B /
`quick_divisor` of them), cheap enough to give them many more than the
prediction slots. Then every booked trial with no prediction due moves one tick,
and, where `SimConfig.motion_ticks()` > 1, more ticks while its bookkeeping stays a
no-op. Every trial has its own clock `t`, so waiting changes nothing in its
result (SPEC §11): the same mechanism suspends a trial while the host plans a
deadlock escape. How many slots and motion ticks an iteration has is chosen
per backend (`AUTO_SCHEDULE`): on the CPU each slot's work is paid in full, on
a GPU a wider iteration costs far less than the iterations it saves.

The collision run (SPEC §5) is found exactly at tick resolution, without
evaluating every tick: blocks of `BLOCK` ticks are evaluated, each read
through all the phases it settles (opening stretch, entry, exit), and the
gaps between them are skipped by the larger of two safe bounds: the Lipschitz
bound |Δd| ≤ 2·S0 per tick (both arms move at most S0 per tick), and, for
point arms, the exact entry or exit of the current pair of straight segments
solved as a quadratic, less `EXACT_MARGIN`. So no tick is skipped whose side
of δc is in doubt (`tests/test_scenes.py` checks it against the dense
per-tick check), and a prediction takes about two blocks. A few take ten times
that, and under `vmap` a loop runs as long as its longest lane, so the slots'
searches take their first two trips together and the searches still going run
on in fewer lanes (`_search_slots`).

Arm positions are recomputed from an anchor (s = anchor_s + d(x)) rather
than accumulated, so float32 arc lengths do not drift over thousands of ticks.

The motion stage never gathers from the path table: each arm keeps the
segment it is on (`State.seg_*`); a step that would leave it is not taken,
and the trial waits, like a trial waiting for a prediction slot, for the
gathered step to look up the segment at the arc length it wanted
(`refresh_segments`). With `SimConfig.max_skip` > 1, quiet stretches of
ticks are advanced at once (`quiet_ticks`), with the result of single ticks;
on the CPU its bounds cost more than the ticks they save, so the default is
tick by tick.

The arm model seam: `ArmModel` turns two tool tips into a separation and a
tool tip into an environment-collision flag. `PointArms` is SPEC's point
model; the MJX volumetric model plugs in here.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from . import status as st
from .params import RESET_POINTS, VELOCITY_FUNCTIONS, Params
from .tasks import (
    KIND_SCRIPTED,
    KIND_TO_BOWL,
    KIND_TO_HOME,
    PICK_AND_PLACE,
    TaskArrays,
)

ARRIVAL_TOL = 1e-6
GROWTH_TOL = 1e-9
BLOCK = 32  # ticks evaluated per step of the collision-run search
LIPSCHITZ_MARGIN = 1.001  # head-room on 2·S0 for rounding in the skip bound
EXACT_MARGIN = 5e-5  # m: head-room for rounding where the search solves a segment pair's stay within δc
FAST_FORWARD = 512  # a SimConfig.max_skip that fast-forwards (what the tests use)
DENSE = 32  # ticks of a fast-forward window evaluated one by one where the arms' motion is not linear
SKIP_MARGIN = 1e-6  # m: head-room for rounding in the fast-forward bounds (`quiet_ticks`)

MOVE, PAUSE, DONE = 0, 1, 2
FREE, ADJUSTED = 0, 1
REQ_NONE, REQ_DEADLOCK, REQ_DONE_ARM = 0, 1, 2
# Coordination models (SPEC §7): all run the same arm FSMs on the same legs.
VO, INDEPENDENT, HCSM, SEQUENTIAL = 0, 1, 2, 3
MODELS = {"vo": VO, "independent": INDEPENDENT, "hcsm": HCSM, "sequential": SEQUENTIAL}
VF_STEP, VF_QUADRATIC, VF_NATLOG = 0, 1, 2


def _dataclass_pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


# ---- the three kinds of data (STYLE §1) ---------------------------------------------


@_dataclass_pytree
class SimParams:
    """Dynamic numeric parameters (traced; changing them does not recompile).

    boxes: (nb, 2, 3) static obstacle centres and half extents, m.
    spheres: (ns, 4) static sphere centres and radii, m.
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
    boxes: jax.Array
    spheres: jax.Array

    @staticmethod
    def build(p: Params, boxes=(), spheres=(), dtype=jnp.float32) -> "SimParams":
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
            velocity_function=i(VELOCITY_FUNCTIONS.index(p.velocity_function)),
            reset_last=jnp.asarray(p.reset_point == RESET_POINTS[1]),
            boxes=f(box_arr),
            spheres=f(sph_arr),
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
    rate (2,): `natlog_rate` of mu, written with it.
    slow: arm slowed by the active adjustment (-1 none); c_fast: the fast
    arm's collision point as arc length (inf: no path reset).
    booked: this tick's bookkeeping has run; pending: a prediction is due.
    seg_* (per arm): the `path_segment` the motion last used, valid for arc lengths
    in [seg_lo, seg_hi) of the current path (empty after a path change); a tick
    whose step leaves it waits (seg_due) for the next gathered step to look up
    the segment at seg_want, so the motion itself never gathers from the path table.
    req_*: a suspended trial's request to the host planner: its kind, the arm to replan
    (req_arm) and the size of the volume to plan around. The volume's centre is the other
    arm's position, pos[1 - req_arm], for both kinds (a deadlock's stopped arm, a DONE arm),
    and a suspended trial does not move, so the host reads it there (`runner._requests`)
    and it has no field. A deadlock's temporary obstacle (SPEC §6) lives only in that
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
    rate: jax.Array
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


# ---- the arm model seam -----------------------------------------------------------


class ArmModel(Protocol):
    """Geometry of the two arms, seen by the simulator through two pure functions."""

    def separation(self, pos: jax.Array) -> jax.Array:
        """(2, 3) tool tips -> scalar distance between the arms, m."""

    def env_collision(self, pos: jax.Array, sp: SimParams) -> jax.Array:
        """(2, 3) tool tips -> (2,) bool: arm touches a static obstacle."""

    def env_clearance(self, pos: jax.Array, sp: SimParams) -> jax.Array:
        """(2, 3) tool tips -> (2,) lower bound of each arm's distance to the static
        obstacles, m (0 inside one). The fast-forward (`quiet_ticks`) relies on
        `separation` and `env_clearance` changing by at most the tips' travel; a
        model that cannot promise it runs with `SimConfig(max_skip=1)`."""


@dataclasses.dataclass(frozen=True)
class PointArms:
    """SPEC's point arms: the tool tip is the arm."""

    def separation(self, pos):
        return _norm(pos[0] - pos[1])

    def env_collision(self, pos, sp):
        inside_box = jnp.all(jnp.abs(pos[:, None, :] - sp.boxes[None, :, 0]) < sp.boxes[None, :, 1], axis=-1)
        inside_sph = _norm(pos[:, None, :] - sp.spheres[None, :, :3]) < sp.spheres[None, :, 3]
        return jnp.any(inside_box, axis=1) | jnp.any(inside_sph, axis=1)

    def env_clearance(self, pos, sp):
        excess = jnp.abs(pos[:, None, :] - sp.boxes[None, :, 0]) - sp.boxes[None, :, 1]
        to_box = jnp.maximum(jnp.max(excess, axis=-1), 0)  # the largest axis excess: <= the distance, 0 inside
        to_sph = jnp.maximum(_norm(pos[:, None, :] - sp.spheres[None, :, :3]) - sp.spheres[None, :, 3], 0)
        inf = jnp.asarray(jnp.inf, pos.dtype)
        return jnp.minimum(jnp.min(to_box, axis=1, initial=inf), jnp.min(to_sph, axis=1, initial=inf))


# ---- geometry ---------------------------------------------------------------------


def _segment_index(cum: jax.Array, n: jax.Array, s: jax.Array) -> jax.Array:
    """Index of the segment used at arc length s of a padded polyline (cum +inf padded, n in use)."""
    return jnp.clip(jnp.sum(cum[1:] <= s), 0, n - 2)


def point_at(pts: jax.Array, cum: jax.Array, n: jax.Array, s: jax.Array) -> jax.Array:
    """Position at arc length s on a padded polyline: pts (W, 3), cum (W,) (+inf padded), n in use."""
    i = _segment_index(cum, n, s)
    return on_segment((pts[i], pts[i + 1], cum[i], cum[i + 1]), s)


def path_row(task: Task, row: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(pts, cum, n) of row `row` of the task's paths (a leg, or replan slot row - L)."""
    return task.paths_pts[row], task.paths_cum[row], task.paths_n[row]


def path_segment(task: Task, path: jax.Array, s: jax.Array):
    """The segment of row `path` that `point_at` uses at arc length s: its end points
    a, b, their arc lengths c0, c1, and the range [lo, hi) of arc lengths that
    use this segment too (-inf / +inf at the path's first / last segment).

    Reads only the row's arc lengths and the segment's two points: under vmap a
    whole row of points per trial and arm would be a large gather."""
    cum, n = task.paths_cum[path], task.paths_n[path]
    i = _segment_index(cum, n, s)
    c0, c1 = cum[i], cum[i + 1]
    a, b = task.paths_pts[path, i], task.paths_pts[path, i + 1]
    inf = jnp.asarray(jnp.inf, c0.dtype)
    lo = jnp.where(i == 0, -inf, c0)
    hi = jnp.where(i == n - 2, inf, c1)
    return a, b, c0, c1, lo, hi


def on_segment(seg, s: jax.Array) -> jax.Array:
    """Position at arc length s on a `path_segment` (the formula of `point_at`)."""
    a, b, c0, c1 = seg[:4]
    length = c1 - c0
    f = jnp.where(length > 0, (s - c0) / jnp.where(length > 0, length, 1), 0)
    return a + (b - a) * f


def arm_point(task: Task, path: jax.Array, s: jax.Array) -> jax.Array:
    """Position at arc length s along row `path` of the task's paths (= `point_at`
    of `path_row`, without materialising the row)."""
    return on_segment(path_segment(task, path, s), s)


def _norm(v):
    """Euclidean norm over the last axis of length 3, written out (XLA on the CPU
    reduces a minor axis of 3 far slower than it adds three squares)."""
    return jnp.sqrt(_dot3(v, v))


def _dot3(u, v):
    """Sum of u * v over the last axis of length 3, written out: XLA on the CPU turns the
    reduction into a batched dot product (a library call per block of lanes), far slower
    than three products and two adds."""
    w = u * v
    return w[..., 0] + w[..., 1] + w[..., 2]


def _cached_points(st_: State, new_s: jax.Array, need: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Both arms' positions at arc lengths new_s from their cached segments, and
    whether an arm that needs its position (`need`) is off its segment (a miss:
    the tick waits for the lookup). A non-finite arc length is never a miss: its
    NaN position ends the trial as a numerical error."""
    seg = (st_.seg_a, st_.seg_b, st_.seg_c0, st_.seg_c1)
    pos = jax.vmap(on_segment)(seg, new_s)
    hit = (st_.seg_lo <= new_s) & (new_s < st_.seg_hi)
    return pos, jnp.any(need & jnp.isfinite(new_s) & ~hit)


def refresh_segments(st_: State, task: Task) -> State:
    """The gathered step's lookup for a tick that missed: each arm's segment at seg_want."""
    segs = [path_segment(task, st_.path[a], st_.seg_want[a]) for a in range(2)]
    new = st_.replace(**{f"seg_{n}": jnp.stack([g[i] for g in segs]) for i, n in enumerate(("a", "b", "c0", "c1", "lo",
                                                                                               "hi"))},
                      seg_due=jnp.asarray(False))
    return _merge(st_.seg_due, new, st_)


def _dist(a, b):
    return _norm(a - b)


# ---- velocity functions (SPEC §6) ---------------------------------------------------


def _safe_mu(mu: jax.Array, sp: SimParams) -> jax.Array:
    return jnp.where(mu > sp.s0, mu, 2 * sp.s0)


def _natlog_k(safe_mu: jax.Array, sp: SimParams) -> jax.Array:
    return sp.k_scale * safe_mu * (1 + sp.m)


def natlog_rate(mu: jax.Array, sp: SimParams) -> jax.Array:
    """log1p(-S0/K): the natlog function's exponent per tick for a slowed arm's mu. Kept in
    the state (`State.rate`) from the anchor on: log1p is the dearest op of a motion tick."""
    return jnp.log1p(-sp.s0 / _natlog_k(_safe_mu(mu, sp), sp))


def adjusted_distance(fn: jax.Array, x: jax.Array, mu: jax.Array, sp: SimParams,
                      rate: Optional[jax.Array] = None) -> jax.Array:
    """d(x) for the step, quadratic and natlog functions (eqs. 4.2–4.6, 3.9–3.11);
    rate: `natlog_rate(mu, sp)` where the caller has it.

    Written in cancellation-free forms so that float32 keeps its digits:
    quadratic b = 2 S0 / (1 + r), a = -S0² / (mu (1 + r)²), r = √(1 - S0/mu);
    natlog K (1 - e^(-x/T)) = -K expm1(x log1p(-S0/K)).
    """
    s0 = sp.s0
    xf = x.astype(mu.dtype)
    safe_mu = _safe_mu(mu, sp)
    r = jnp.sqrt(1 - s0 / safe_mu)
    b = 2 * s0 / (1 + r)
    a = -(s0 * s0) / (safe_mu * (1 + r) ** 2)
    n = -b / (2 * a)
    quad = jnp.where(xf <= n, a * xf * xf + b * xf, safe_mu)
    k = _natlog_k(safe_mu, sp)
    rate = natlog_rate(mu, sp) if rate is None else rate
    nat = jnp.minimum(safe_mu, -k * jnp.expm1(xf * rate))
    step = xf * sp.s_step
    d = jnp.select([fn == VF_STEP, fn == VF_QUADRATIC], [step, quad], nat)
    d = jnp.where(mu <= s0, jnp.where(x >= 1, mu, 0), d)
    return jnp.where(mu <= 0, 0, d)


def arm_distance(st_: State, x: jax.Array, sp: SimParams) -> jax.Array:
    """Both arms' distances d(x) from their anchors at ticks x (2,)."""
    free = x.astype(st_.s.dtype) * sp.s0
    adj = adjusted_distance(sp.velocity_function, x, st_.mu, sp, st_.rate)
    return jnp.where(st_.mode == FREE, free, adj)


# ---- state construction -----------------------------------------------------------


def init_state(task: Task, sp: SimParams, mode: int) -> State:
    dtype = task.paths_pts.dtype
    n = task.objects.shape[0]
    n_leg = task.legs_ok.shape[0]
    z2f = jnp.zeros(2, dtype)
    z2i = jnp.zeros(2, jnp.int32)
    f2 = jnp.zeros(2, bool)
    pause_end = task.initial_pause if mode != PICK_AND_PLACE else z2i
    i0 = jnp.asarray(0, jnp.int32)
    inf = jnp.asarray(jnp.inf, dtype)
    return State(
        phase=jnp.full(2, PAUSE, jnp.int32),
        pause_end=pause_end.astype(jnp.int32),
        leg=jnp.full(2, -1, jnp.int32),
        path=jnp.asarray([n_leg, n_leg + 1], jnp.int32),  # the replan slots hold the starts
        path_len=z2f,
        goal=task.start,
        kind=jnp.full(2, KIND_SCRIPTED, jnp.int32),
        anchor_s=z2f,
        x=z2i,
        mode=z2i,
        mu=z2f,
        rate=z2f,
        s=z2f,
        pos=task.start,
        estop=f2,
        estop_episode=f2,
        held=f2,
        script_step=jnp.full(2, -1, jnp.int32),
        carrying=jnp.full(2, -1, jnp.int32),
        done_replanned=f2,
        claimed=jnp.zeros(n, bool),
        bowl_lock=jnp.asarray(-1, jnp.int32),
        turn=i0,
        t=i0,
        status=jnp.asarray(st.RUNNING, jnp.int32),
        end_tick=i0,
        slow=jnp.asarray(-1, jnp.int32),
        c_fast=inf,
        episode_arm=jnp.asarray(-1, jnp.int32),
        prox_arm=jnp.asarray(-1, jnp.int32),
        # the separation the tick-0 safety check compares against: arms that start within
        # r_s have not come within it (SPEC §6), so they are not stopped for it
        prev_sep=_dist(task.start[0], task.start[1]),
        deadlock_ticks=i0,
        in_collision=jnp.asarray(False),
        in_env=f2,
        pending=jnp.asarray(False),
        booked=jnp.asarray(False),
        req_kind=i0,
        req_arm=i0,
        req_size=jnp.asarray(0, dtype),
        n_replans=i0,
        **{c: i0 for c in COUNTERS},
        marks_hit=i0,
        min_separation=_dist(task.start[0], task.start[1]),
        seg_a=jnp.zeros((2, 3), dtype),
        seg_b=jnp.zeros((2, 3), dtype),
        seg_c0=z2f,
        seg_c1=z2f,
        seg_lo=jnp.full(2, jnp.inf, dtype),
        seg_hi=jnp.full(2, -jnp.inf, dtype),
        seg_want=z2f,
        seg_due=jnp.asarray(False),
    )


@functools.partial(jax.jit, static_argnames=("mode",))
def init_batch(tasks: Task, sp: SimParams, mode: int) -> State:
    """Initial states of a batch (fresh buffers: `run_chunk` donates them)."""
    return jax.vmap(init_state, in_axes=(0, None, None))(tasks, sp, mode)


# ---- small state updates ------------------------------------------------------------


def _merge(mask, new, old):
    """`new` where `mask` (a scalar, or one value per lane), else `old`, leaf by leaf. A
    leaf that `new` did not touch (the same traced value) stays `old`'s, so that
    `_on_slots` writes nothing back for it."""
    return jax.tree.map(lambda n, o: o if n is o else jnp.where(_lanes(mask, n), n, o).astype(o.dtype), new, old)


def _set(arr, a, value, where=True):
    """arr with row a (an arm index, static or traced) set to value where `where`: a select, not a
    scatter (under vmap a scatter into a (B, 2) field is a separate, slow loop on the CPU)."""
    hit = (jnp.arange(arr.shape[0]) == a) & where
    return jnp.where(hit.reshape(hit.shape + (1,) * (arr.ndim - 1)), value, arr).astype(arr.dtype)


def _anchor(st_: State, a: int | jax.Array, where, mode=FREE, mu=None, rate=None) -> State:
    zero = jnp.zeros((), st_.mu.dtype)
    return st_.replace(
        anchor_s=_set(st_.anchor_s, a, st_.s[a], where),
        x=_set(st_.x, a, 0, where),
        mode=_set(st_.mode, a, mode, where),
        mu=_set(st_.mu, a, zero if mu is None else mu, where),
        rate=_set(st_.rate, a, zero if rate is None else rate, where),
    )


def _pick(arr, a):
    """arr[a] for a traced arm index a (0 or 1): a select of the two rows, which vectorises over
    the batch, where the indexed read would be a gather under vmap."""
    return jnp.where(a == 0, arr[0], arr[1])


def _finish(st_: State, status, tick, where) -> State:
    where = where & (st_.status == st.RUNNING)
    return st_.replace(status=jnp.where(where, status, st_.status), end_tick=jnp.where(where, tick, st_.end_tick))


def _choose_slow_arm(st_: State) -> jax.Array:
    moving = st_.phase == MOVE
    goal = st_.goal
    by_goal = jnp.where(_dist(goal[0], st_.pos[1]) <= _dist(goal[1], st_.pos[0]), 0, 1)
    return jnp.where(moving[0] != moving[1], jnp.where(moving[0], 0, 1), by_goal).astype(jnp.int32)


# ---- (1) bookkeeping ----------------------------------------------------------------


def _bookkeep_arm(st_: State, a: int | jax.Array, task: Task, sp: SimParams, mode: int, model: int) -> State:
    t = st_.t
    # every write below is masked by an event of a running trial not yet booked this tick
    running = (st_.status == st.RUNNING) & ~st_.booked
    p_steps = task.script_legs.shape[1]
    n_obj = task.objects.shape[0]
    # leg end
    arrived = running & (st_.phase[a] == MOVE) & (st_.path_len[a] - st_.s[a] <= ARRIVAL_TOL)
    last_pt = st_.goal[a]
    st_ = st_.replace(
        s=_set(st_.s, a, st_.path_len[a], arrived),
        pos=_set(st_.pos, a, last_pt, arrived),
        episode_arm=jnp.where(arrived & (st_.episode_arm == a), -1, st_.episode_arm),
        c_fast=jnp.where(arrived & (st_.slow == a), jnp.inf, st_.c_fast),
        slow=jnp.where(arrived & (st_.slow == a), -1, st_.slow),
        estop=_set(st_.estop, a, False, arrived),
        prox_arm=jnp.where(arrived & (st_.prox_arm == a), -1, st_.prox_arm),
        pending=st_.pending | arrived,
    )
    st_ = _anchor(st_, a, arrived)
    kind = st_.kind[a]
    if mode == PICK_AND_PLACE:
        # sequential cycles end at home, where the arm waits for its next turn
        to_done = (kind == KIND_TO_HOME) & (model != SEQUENTIAL)
        pause = jnp.where(kind == KIND_TO_HOME, 0, sp.pause_ticks)
        st_ = st_.replace(carrying=_set(st_.carrying, a, -1, arrived & (kind == KIND_TO_BOWL)))
    else:
        step = st_.script_step[a]
        nxt = jnp.minimum(step + 1, p_steps - 1)
        to_done = (step + 1 >= p_steps) | (task.script_legs[a, nxt] < 0)
        pause = task.script_pauses[a, jnp.clip(step, 0, p_steps - 1)]
    st_ = st_.replace(
        phase=_set(st_.phase, a, jnp.where(to_done, DONE, PAUSE), arrived),
        pause_end=_set(st_.pause_end, a, t + pause, arrived & ~to_done),
    )
    if model == SEQUENTIAL:  # arriving home ends a cycle: the other arm's turn
        st_ = st_.replace(turn=jnp.where(arrived & (kind == KIND_TO_HOME) & (st_.turn == a), 1 - a, st_.turn))
    # pause end: start the next leg
    begin = running & (st_.phase[a] == PAUSE) & (t >= st_.pause_end[a])
    if mode == PICK_AND_PLACE:
        carrying = st_.carrying[a]
        dropped = begin & (st_.kind[a] == KIND_TO_BOWL) & (t == st_.pause_end[a])  # a drop ends now
        other_done = st_.phase[1 - a] == DONE
        if model == HCSM:
            # the bowl lock: held from leaving for the bowl until the drop ends
            st_ = st_.replace(bowl_lock=jnp.where(dropped & (st_.bowl_lock == a), -1, st_.bowl_lock))
            begin = begin & ~((carrying >= 0) & (st_.bowl_lock == 1 - a))
        if model == SEQUENTIAL:
            # whole home -> object -> bowl -> home cycles, one arm at a time
            begin = begin & ~((carrying < 0) & (st_.turn != a) & ~other_done)
        d_obj = _dist(task.objects, st_.pos[a][None, :])
        d_obj = jnp.where(st_.claimed, jnp.inf, d_obj)
        if model == HCSM:
            d_obj = jnp.where(task.side == a, d_obj, jnp.inf)  # its own side of the median y
        best = jnp.argmin(d_obj).astype(jnp.int32)
        have = jnp.isfinite(d_obj[best])
        at_home = (st_.leg[a] < 0) | (st_.kind[a] == KIND_TO_HOME)
        if model == SEQUENTIAL:
            have = have & at_home  # after a drop it goes home first
        claim = begin & (carrying < 0) & have
        leg = jnp.where(
            carrying >= 0,
            2 * n_obj + carrying,
            jnp.where(have, jnp.where(at_home, a * n_obj + best, 3 * n_obj + best), jnp.where(at_home, -1, 4 * n_obj + a)),
        )
        st_ = st_.replace(
            claimed=st_.claimed.at[best].set(st_.claimed[best] | claim),
            carrying=_set(st_.carrying, a, best, claim),
        )
        if model == HCSM:
            st_ = st_.replace(bowl_lock=jnp.where(begin & (carrying >= 0) & task.legs_ok[leg], a, st_.bowl_lock))
    else:
        step = st_.script_step[a] + 1
        leg = jnp.where(step < p_steps, task.script_legs[a, jnp.minimum(step, p_steps - 1)], -1)
        st_ = st_.replace(script_step=_set(st_.script_step, a, step, begin))
    leg = leg.astype(jnp.int32)
    done = begin & (leg < 0)
    safe_leg = jnp.maximum(leg, 0)
    failed = begin & (leg >= 0) & ~task.legs_ok[safe_leg]
    start = begin & (leg >= 0) & ~failed
    st_ = _finish(st_, st.PLANNING_FAILED, t, failed)
    st_ = st_.replace(
        phase=_set(st_.phase, a, jnp.where(done, DONE, MOVE), done | start),
        leg=_set(st_.leg, a, leg, start),
        path=_set(st_.path, a, safe_leg, start),
        path_len=_set(st_.path_len, a, task.paths_len[safe_leg], start),
        goal=_set(st_.goal, a, task.paths_pts[safe_leg, task.paths_n[safe_leg] - 1], start),
        kind=_set(st_.kind, a, task.leg_kind[safe_leg], start),
        s=_set(st_.s, a, 0, start),
        done_replanned=_set(st_.done_replanned, a, False, start),
        pos=_set(st_.pos, a, task.paths_pts[safe_leg, 0], start),
        pending=st_.pending | done | start,
        seg_lo=_set(st_.seg_lo, a, jnp.inf, start),
        seg_hi=_set(st_.seg_hi, a, -jnp.inf, start),
    )
    return _anchor(st_, a, start)


def bookkeeping(st_: State, task: Task, sp: SimParams, mode: int, model: int = VO) -> State:
    """SPEC §6 step (1), arm 1 before arm 2; then trial completion and timeout."""
    run_it = ~st_.booked & (st_.status == st.RUNNING)
    # arm 1, then arm 2, as one loop body with a traced arm index: the state machine is
    # compiled once instead of twice (a third of the loop's compile), and runs faster too.
    # Every write is masked by `run_it` where it is made (`_bookkeep_arm`'s events), so a
    # trial already booked or not running comes out unchanged without a select of every field.
    new = jax.lax.fori_loop(0, 2, lambda a, s: _bookkeep_arm(s, a, task, sp, mode, model), st_)
    both_done = jnp.all(new.phase == DONE)
    new = _finish(new, st.OK, new.t, both_done & run_it)
    new = _finish(new, st.TIMEOUT, new.t, (new.t >= sp.max_ticks) & run_it)
    return new.replace(booked=st_.booked | run_it)


# ---- (2) collision prediction (SPEC §5) ---------------------------------------------


def _remaining_ticks(st_: State, sp: SimParams) -> jax.Array:
    rem = st_.path_len - st_.s
    return jnp.maximum(0, jnp.ceil((rem - ARRIVAL_TOL) / sp.s0)).astype(jnp.int32)


def _future_distance(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, k: jax.Array):
    """Separation d at future ticks k (a run of consecutive ticks), both arms at
    default speed, and its growth d[i+1] - d[i].

    The growth decides whether arms already within δc are departing, against a
    threshold of 1 nm per tick (SPEC §5): far below float32 resolution of d
    itself (~4 nm at 5 cm). So it is computed from the arms' displacements,
    which on a straight segment are exactly S0 along it:
    d' - d = Δr · (2 r + Δr) / (d' + d), with r the separation vector.
    """
    moving = st_.phase == MOVE
    dtype = st_.s.dtype

    def along(pts, cum, n, length, s0_arc, a):
        raw = s0_arc + k.astype(dtype) * sp.s0
        s = jnp.minimum(raw, length)
        seg = jax.vmap(_segment_index, in_axes=(None, None, 0))(cum, n, s)  # point_at's segment, once
        a0, a1, c0, c1 = pts[seg], pts[seg + 1], cum[seg], cum[seg + 1]
        p = on_segment((a0, a1, c0[:, None], c1[:, None]), s[:, None])
        e = a1 - a0
        seg_len = c1 - c0
        # exact per-tick step: S0 while short of the end; the remainder, then 0, at the end
        ds = jnp.where(raw[1:] <= length, sp.s0, s[1:] - s[:-1])
        step = e[:-1] * (ds / jnp.where(seg_len[:-1] > 0, seg_len[:-1], 1))[:, None]
        same = seg[1:] == seg[:-1]
        # past the last tick: the velocity on its segment, and the ticks that surely stay on it
        vel = e[-1] * (sp.s0 / jnp.where(seg_len[-1] > 0, seg_len[-1], 1))
        left = jnp.floor((c1[-1] - s[-1]) / sp.s0) - 1
        return p, jnp.where(same[:, None], step, p[1:] - p[:-1]), vel, left

    def future(a):
        pts, cum, n = path_row(task, st_.path[a])
        p, dp, vel, left = along(pts, cum, n, st_.path_len[a], st_.s[a], a)
        p = jnp.where(moving[a], p, st_.pos[a][None, :])
        dp = jnp.where(moving[a], dp, 0)
        return p, dp, jnp.where(moving[a], vel, 0), jnp.where(moving[a], left, jnp.inf)

    p0, dp0, v0, left0 = future(0)
    p1, dp1, v1, left1 = future(1)
    d = jax.vmap(arm_model.separation)(jnp.stack([p0, p1], axis=1))
    if isinstance(arm_model, PointArms):
        r = p0[:-1] - p1[:-1]
        dr = dp0 - dp1
        growth = _dot3(dr, 2 * r + dr) / jnp.maximum(d[1:] + d[:-1], 1e-30)
    else:
        growth = d[1:] - d[:-1]
    return d, growth, (p0[-1] - p1[-1], v0 - v1, jnp.minimum(left0, left1))


def _linear_ticks(tail, radius: jax.Array, within: bool) -> jax.Array:
    """Ticks j >= 0 past the last evaluated tick through which the separation surely stays
    within `radius` (within=True) or outside it, where both tool tips move linearly:
    r0 + j v, for the `left` ticks they surely stay on their segments. 0 where the last
    tick is not strictly on that side. ‖r0 + j v‖ is convex, so its sub-level set is an
    interval and every tick up to the returned one is on the same side."""
    r0, v, left = tail
    a = _dot3(v, v)
    b = 2 * _dot3(r0, v)
    c = _dot3(r0, r0) - radius * radius
    disc = b * b - 4 * a * c
    root = jnp.sqrt(jnp.maximum(disc, 0))
    left = jnp.minimum(left, 2.0**30)
    # the roots of a j² + b j + c in their cancellation-free forms
    if within:  # c < 0: one root each side of 0; the larger one
        q = b + root
        up = jnp.where(b >= 0, -2 * c / jnp.where(q > 0, q, 1), (root - b) / jnp.where(a > 0, 2 * a, 1))
        j = jnp.minimum(jnp.where((b >= 0) & (q <= 0), jnp.inf, up), left)  # q <= 0: no relative motion
        ok = c < 0
    else:  # c > 0: a root ahead only when closing in (b < 0) and the line gets within radius
        enters = (b < 0) & (disc >= 0)
        j = jnp.where(enters, jnp.minimum(2 * c / jnp.where(enters, root - b, 1), left), left)
        ok = c > 0
    return jnp.where(ok, jnp.maximum(jnp.floor(j), 0), 0).astype(jnp.int32)


# search phases (the carry's `phase`)
STRETCH, ENTRY, EXIT, FINISHED = range(4)


def _search_start(st_: State, sp: SimParams, active=True) -> tuple:
    """The search's carry before its first trip: (k, phase, k_first, k_last, found, h);
    active=False: already finished (no trips)."""
    moving = st_.phase == MOVE
    rem = _remaining_ticks(st_, sp)
    h = jnp.where(moving[0] & moving[1], jnp.minimum(rem[0], rem[1]), jnp.where(moving[0], rem[0], rem[1]))
    return (jnp.int32(0), jnp.where(active, STRETCH, FINISHED).astype(jnp.int32), jnp.int32(0), jnp.int32(0),
            jnp.asarray(False), h.astype(jnp.int32))


def _search_trip(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, c: tuple) -> tuple:
    """One trip of the search: one block of ticks, read through as far as it goes (a phase
    that ends inside the block hands its tick to the next phase, which reads on from there),
    then the skip to the next block."""
    k, phase, k_first, k_last, found, h = c
    dc = sp.detection_range
    lip = 2 * sp.s0 * LIPSCHITZ_MARGIN
    offs = jnp.arange(BLOCK + 1, dtype=jnp.int32)
    ks = k + offs
    d, growth, tail = _future_distance(st_, task, sp, arm_model, jnp.minimum(ks, h))
    valid = ks <= h
    inside = (d <= dc) & valid
    # STRETCH: departing arms already within δc are not a conflict
    grow = growth > GROWTH_TOL
    brk = ~((ks[:-1] < h) & inside[:-1] & grow)
    has_brk = jnp.any(brk)
    j = jnp.argmax(brk).astype(jnp.int32)
    in_stretch = phase == STRETCH
    at = jnp.where(in_stretch, j, 0)
    phase = jnp.where(in_stretch & has_brk, jnp.where(inside[j], EXIT, ENTRY), phase)
    k_first = jnp.where(in_stretch & has_brk & inside[j], ks[j], k_first)
    # ENTRY: first tick within δc, else skip ahead by the Lipschitz bound
    in_entry = phase == ENTRY
    entering = inside & (offs >= at)
    has_in = jnp.any(entering)
    ji = jnp.argmax(entering).astype(jnp.int32)
    gap = jnp.floor((d[BLOCK] - dc) / lip).astype(jnp.int32)
    if isinstance(arm_model, PointArms):
        gap = jnp.maximum(gap, _linear_ticks(tail, dc + EXACT_MARGIN, within=False))
    e_over = ~has_in & (ks[BLOCK] >= h)
    phase = jnp.where(in_entry, jnp.where(has_in, EXIT, jnp.where(e_over, FINISHED, ENTRY)), phase)
    k_first = jnp.where(in_entry & has_in, ks[ji], k_first)
    at = jnp.where(in_entry & has_in, ji, at)
    # EXIT: first tick outside δc (or past the horizon) ends the run
    in_exit = phase == EXIT
    leaving = ~inside & (offs >= at)
    has_out = jnp.any(leaving)
    jo = jnp.argmax(leaving).astype(jnp.int32)
    room = jnp.floor((dc - d[BLOCK]) / lip).astype(jnp.int32)
    if isinstance(arm_model, PointArms):
        room = jnp.maximum(room, _linear_ticks(tail, dc - EXACT_MARGIN, within=True))
    ends = in_exit & has_out
    new_k = jnp.select([phase == STRETCH, phase == ENTRY], [k + BLOCK, ks[BLOCK] + jnp.maximum(1, gap)],
                       ks[BLOCK] + jnp.maximum(1, room))
    return (new_k, jnp.where(ends, FINISHED, phase).astype(jnp.int32), k_first,
            jnp.where(ends, jnp.minimum(ks[jo] - 1, h), k_last), found | ends, h)


def _search_result(st_: State, c: tuple) -> tuple:
    _, _, k_first, k_last, found, _ = c
    return found & jnp.any(st_.phase == MOVE), k_first, k_last


def collision_run(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, active=True):
    """First contiguous run [k_first, k_last] of ticks 0..H within δc (SPEC §5).

    Returns (found, k_first, k_last). Exact at tick resolution: see the module
    docstring for the block-and-skip search. active=False: no search (under
    vmap, a lane whose prediction is not due then adds no trips to the loop).
    The gathered step runs the same trips over its slots with `_search_slots`.
    """
    return _search_result(st_, _search_trips(st_, task, sp, arm_model, _search_start(st_, sp, active)))


def _search_trips(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, c: tuple,
                  limit: Optional[int] = None) -> tuple:
    """Trips of the search from carry `c` until it finishes, or after `limit` trips."""
    if limit is None:
        return jax.lax.while_loop(lambda c: c[1] != FINISHED, lambda c: _search_trip(st_, task, sp, arm_model, c), c)
    c, _ = jax.lax.while_loop(lambda cn: (cn[0][1] != FINISHED) & (cn[1] < limit),
                              lambda cn: (_search_trip(st_, task, sp, arm_model, cn[0]), cn[1] + 1), (c, jnp.int32(0)))
    return c


def _slow_down(st_: State, slow, mu, c_fast, where, sp: SimParams) -> State:
    rate = natlog_rate(mu, sp)
    st_ = _anchor(st_, slow, where, ADJUSTED, mu, rate)  # slow: a traced arm index
    new_episode = where & (st_.episode_arm != slow)
    return st_.replace(
        slow=jnp.where(where, slow, st_.slow),
        c_fast=jnp.where(where, c_fast, st_.c_fast),
        adjustment_updates=st_.adjustment_updates + where,
        velocity_adjustments=st_.velocity_adjustments + new_episode,
        episode_arm=jnp.where(where, slow, st_.episode_arm),
    )


def predict(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, replan_done_arm: bool = True,
            active=True) -> State:
    """SPEC §5–§6: one prediction; its outcome replaces what came before (active=False:
    the result is to be discarded, and its search is skipped)."""
    st_ = _predict_setup(st_)
    return _predict_apply(st_, sp, replan_done_arm, *collision_run(st_, task, sp, arm_model, active), task)


def _predict_setup(st_: State) -> State:
    """What a prediction does before its search."""
    st_ = st_.replace(estop=jnp.zeros(2, bool), prox_arm=jnp.asarray(-1, jnp.int32), pending=jnp.asarray(False),
                      predictions=st_.predictions + 1)
    for a in range(2):
        st_ = _anchor(st_, a, st_.mode[a] != FREE)  # an arm already at v0 keeps its anchor
    return st_


def _path_slow_down(st_: State, sp: SimParams, slow, k_c, where) -> tuple[State, jax.Array]:
    """A run's response (SPEC §6): slow arm `slow` to its collision point k_c ticks ahead (mu,
    at most its remaining path), the fast arm's collision point, where `where`; and mu."""
    moving = st_.phase == MOVE
    fast = 1 - slow
    rem = st_.path_len - st_.s
    ahead = k_c.astype(rem.dtype) * sp.s0
    mu = jnp.minimum(ahead, rem[slow])
    c_fast = jnp.where(moving[fast], jnp.minimum(st_.s[fast] + ahead, st_.path_len[fast]), jnp.inf)
    return _slow_down(st_, slow, mu, c_fast, where, sp), mu


def _predict_apply(st_: State, sp: SimParams, replan_done_arm: bool, found, k_first, k_last, task: Task) -> State:
    """A prediction's outcome, given its search's collision run (SPEC §5–§6)."""
    moving = st_.phase == MOVE
    both = moving[0] & moving[1]
    k_c = jnp.where(both & sp.reset_last, k_last, k_first)
    slow = _choose_slow_arm(st_)
    fast = 1 - slow
    goal = st_.goal
    rem = st_.path_len - st_.s
    # the other arm is DONE and will never move: replan around it (once per leg); a leg
    # already detoured around it goes on at v0: the detour was the response
    done_case = found & (st_.phase[fast] == DONE) & ~st_.done_replanned[slow] & replan_done_arm
    detoured = found & (st_.phase[fast] == DONE) & st_.done_replanned[slow] & replan_done_arm
    g_to_done = _dist(goal[slow], st_.pos[fast])
    radius = jnp.where(g_to_done < sp.detection_range + 0.005, sp.safety_radius, sp.detection_range + 0.005)
    goal_blocked = done_case & (g_to_done <= sp.safety_radius)  # within r_s (≤): no replan can end there
    st_ = _finish(st_, st.PLANNING_FAILED, st_.t, goal_blocked)
    ask = done_case & ~goal_blocked
    st_ = st_.replace(
        done_replanned=jnp.where(done_case, st_.done_replanned.at[slow].set(True), st_.done_replanned),
        status=jnp.where(ask, st.SUSPENDED, st_.status),
        req_kind=jnp.where(ask, REQ_DONE_ARM, st_.req_kind),
        req_arm=jnp.where(ask, slow, st_.req_arm),
        req_size=jnp.where(ask, radius, st_.req_size),
    )
    found = found & ~detoured
    path_case = found & ~done_case
    st_ = st_.replace(collisions_detected=st_.collisions_detected + found)
    st_, mu = _path_slow_down(st_, sp, slow, k_c, path_case)
    if task.marks.shape[0]:
        # which crossing this response is about: the mark nearest the slow arm's collision point
        cp = arm_point(task, st_.path[slow], st_.s[slow] + mu)
        m = jnp.argmin(_dist(task.marks, cp[None, :])).astype(jnp.int32)
        st_ = st_.replace(marks_hit=jnp.where(path_case, st_.marks_hit | (1 << m), st_.marks_hit))
    common = ~found & both & (_dist(goal[0], goal[1]) <= sp.detection_range)
    slow_cg = jnp.where(rem[0] >= rem[1], 0, 1).astype(jnp.int32)
    st_ = _slow_down(st_, slow_cg, rem[slow_cg], jnp.asarray(jnp.inf, rem.dtype), common, sp)
    clear = ~found & ~common
    return st_.replace(
        slow=jnp.where(clear, -1, st_.slow),
        c_fast=jnp.where(clear, jnp.inf, st_.c_fast),
        episode_arm=jnp.where(clear, -1, st_.episode_arm),
    )


# A prediction whose collision run starts at once: the arms are within δc and not departing,
# so the run's first tick is k = 0 and, with `reset_point` first, the response needs nothing
# else of the search (SPEC §5–§6). It is the common case, not a corner: once a slow-down has
# stopped the slow arm (mu = 0), the fast arm reaches its collision point the next tick, the
# reset asks for a new prediction, and that one starts at k = 0 again, tick after tick, until
# the arms stop closing in (a pick-and-place trial makes ~600 predictions, ~90 % of them so).
# `_quick_predictions` makes these in slots of their own, from the two ticks k = 0, 1 that
# decide them, without the search, and leaves every other prediction to the prediction slots. It takes
# only the trials whose decision is not in doubt: within δc by more than QUICK_MARGIN and
# closing in by more than QUICK_MARGIN per tick beyond GROWTH_TOL (the search computes the
# same two ticks in another order, and float32 rounds each to a few nm).
QUICK_MARGIN = 1e-6  # m


def _quick_run_start(st_: State, sp: SimParams) -> tuple[jax.Array, jax.Array]:
    """(whether the collision run of a prediction made now surely starts at k = 0 and calls
    for a path slow-down, the slow arm it picks), from the cached segments (point arms).

    Only trials for which `collision_run` returns k_first = 0 with `found`, and
    `_predict_apply` takes its path case with k_c = k_first: the fast arm is not DONE (no
    replan around it) and `reset_point` is first or an arm stands still. Taken only where
    every moving arm's cached segment holds its arc lengths at k = 0 and k = 1, so each
    position is the one `_future_distance` computes from the path table."""
    moving = st_.phase == MOVE
    seg = (st_.seg_a, st_.seg_b, st_.seg_c0, st_.seg_c1)
    s1 = jnp.minimum(st_.s + sp.s0, st_.path_len)
    held = (st_.seg_lo <= st_.s) & (st_.s < st_.seg_hi) & (st_.seg_lo <= s1) & (s1 < st_.seg_hi)
    p0 = jnp.where(moving[:, None], jax.vmap(on_segment)(seg, st_.s), st_.pos)
    p1 = jnp.where(moving[:, None], jax.vmap(on_segment)(seg, s1), st_.pos)
    r, dr = p0[0] - p0[1], (p1[0] - p0[0]) - (p1[1] - p0[1])
    d0, d1 = _norm(r), _norm(p1[0] - p1[1])
    growth = _dot3(dr, 2 * r + dr) / jnp.maximum(d0 + d1, 1e-30)
    slow = _choose_slow_arm(st_)
    both = moving[0] & moving[1]
    on = held | ~moving
    fast_phase = jnp.where(slow == 0, st_.phase[1], st_.phase[0])  # a select, not a gather
    ok = ((moving[0] | moving[1]) & on[0] & on[1] & (d0 <= sp.detection_range - QUICK_MARGIN)
          & (growth < GROWTH_TOL - QUICK_MARGIN) & (fast_phase != DONE) & ~(both & sp.reset_last))
    return ok, slow


def _predict_now(st_: State, sp: SimParams, marks: jax.Array, where, slow) -> State:
    """`predict` where `_quick_run_start` holds: `_predict_setup`, then `_predict_apply`'s path
    case with k_c = 0 (`_path_slow_down`, as there), where `where`."""
    new = _predict_setup(st_)
    new = new.replace(collisions_detected=new.collisions_detected + 1)
    new, mu = _path_slow_down(new, sp, slow, jnp.int32(0), True)
    if marks.shape[0]:
        # `_predict_apply`'s collision point, on the slow arm's cached segment (it holds s)
        cp = on_segment(tuple(x[slow] for x in (new.seg_a, new.seg_b, new.seg_c0, new.seg_c1)), new.s[slow] + mu)
        m = jnp.argmin(_dist(marks, cp[None, :])).astype(jnp.int32)
        new = new.replace(marks_hit=new.marks_hit | (1 << m))
    return _merge(where, new, st_)


def _quick_predictions(cfg: "SimConfig", sp: SimParams, tasks: Task, state: State, due: jax.Array) -> State:
    """Make the due predictions that `_quick_run_start` settles, of running trials that are
    booked with no bookkeeping or segment lookup due (their tick then moves), in
    `quick_slots(B)` slots of their own; the rest wait for the prediction slots."""
    k = cfg.quick_slots(due.shape[0])
    if cfg.model != VO or not isinstance(cfg.arm_model, PointArms) or not k:
        return state
    cand = state.pending & state.booked & ~due & ~state.seg_due & (state.status == st.RUNNING)

    def quick(sub, rows):
        ok, slow = jax.vmap(_quick_run_start, in_axes=(0, None))(sub, sp)
        return jax.vmap(_predict_now, in_axes=(0, None, 0, 0, 0))(sub, sp, tasks.marks[rows], ok, slow)

    return _on_slots(quick, state, cand, k, cfg.skips_idle_slots())


# ---- (3)–(8) one tick's motion ------------------------------------------------------


def _stop(st_: State, a, where) -> State:
    """E-stop arm a (traced index) where `where`; count a new e-stop episode."""
    hit = jnp.arange(2) == a
    new_ep = where & ~_pick(st_.estop, a) & ~_pick(st_.estop_episode, a)
    return st_.replace(
        estop=st_.estop | (hit & where),
        estop_episode=st_.estop_episode | (hit & where),
        emergency_stops=st_.emergency_stops + new_ep,
    )


def _arc_after(st_: State, x: jax.Array, sp: SimParams, coordinate: bool) -> jax.Array:
    """Both arms' arc lengths once their velocity functions have reached ticks x (2,)
    (not clipped by e-stops: the caller knows which arms move).

    Both arms at once are one elementwise computation; a stack of per-arm calls
    (`jnp.stack([... for a in range(2)])`) is a concatenation, which XLA's CPU
    backend vectorises less well."""
    if coordinate:
        d = arm_distance(st_, x, sp)
    else:  # the baselines always move at S0
        d = x.astype(st_.s.dtype) * sp.s0
    return jnp.minimum(st_.anchor_s + d, st_.path_len)


def quiet_ticks(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, coordinate: bool, k_max: int,
                model: int = VO):
    """How many ticks k (1 … k_max) this booked trial may advance at once, and the
    smallest separation at the ends of ticks t … t+k-2 (inf when k = 1).

    k > 1 only where ticks t+1 … t+k-1 are provably quiet: no bookkeeping event
    (leg end, pause end, timeout), no velocity reset, no e-stop, hold or
    deadlock count, no collision onset (arm-arm or arm-environment). Then the
    k ticks are one tick with the velocity functions evaluated k ticks on
    (positions are recomputed from the anchor, never accumulated), and tick
    t+k-1 itself is handled in full by `advance`, so the result is that of k
    single ticks.

    The bounds: each tool tip moves at most its arc length along its path, so
    the separation and the clearance to obstacles change by at most the arcs
    travelled. k is first chosen from per-tick travel bounds, then checked
    with the exact arc lengths of tick t+k-1 (the formulas a single tick
    uses); any doubt gives k = 1. The separation minimum: where both arms
    move at S0 on one segment each (or stand), their separation is convex in
    the tick, so the minimum over the window is at one of the two ticks
    around the vertex of its parabola, evaluated exactly as single ticks
    would; otherwise (a slowed arm decelerating) every tick of a window of at
    most DENSE ticks is evaluated, and the window ends before the first tick
    that comes within the thresholds. The only
    state that differs from k single ticks is `prev_sep`, which then holds the
    separation at tick t instead of t+k-1: it is only ever compared with r_s,
    and both are beyond it.
    """
    dtype = st_.s.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    if k_max <= 1:
        return jnp.int32(1), inf
    margin = jnp.asarray(SKIP_MARGIN, dtype)
    moving = st_.phase == MOVE
    if coordinate:  # quadratic steps reach up to 2 S0; the others at most S0
        free = st_.mode == FREE
        # a slowed arm whose velocity function has come to rest at its collision point
        standing = (_arc_after(st_, st_.x + k_max, sp, True) == st_.s) & ~free
        speed = jnp.where(moving & ~standing, jnp.where(free, sp.s0, 2 * sp.s0), 0)
        free = free | standing
    else:
        free = jnp.ones(2, bool)
        speed = jnp.where(moving, sp.s0, 0)
    linear = jnp.all(~moving | free)  # both at S0 on straight segments, or standing

    def room(gap, v):  # largest j with j·v < gap, inf when v = 0 (as a float)
        return jnp.where(v > 0, jnp.floor(gap / jnp.where(v > 0, v, 1)), inf)

    sep = arm_model.separation(st_.pos)
    floor_sep = sp.collision_distance  # no tick of the window may reach it (nor r_s, under VO)
    if coordinate:
        floor_sep = jnp.maximum(floor_sep, sp.safety_radius)
    clear = arm_model.env_clearance(st_.pos, sp)
    segs = [path_segment(task, st_.path[a], st_.s[a]) for a in range(2)]
    bounds = [jnp.where(linear, room(sep - floor_sep - 2 * margin, speed[0] + speed[1]), inf)]
    for a in range(2):
        bounds.append(room(clear[a] - 2 * margin, speed[a]))
        to_end = st_.path_len[a] - ARRIVAL_TOL - 2 * margin - st_.s[a]
        stops_short = (st_.anchor_s[a] + st_.mu[a] < st_.path_len[a] - ARRIVAL_TOL - 2 * margin) & ~free[a]
        bounds.append(jnp.where(stops_short, inf, room(to_end, speed[a])))
        bounds.append(room(segs[a][5] - 2 * margin - st_.s[a], speed[a]))  # stays on its segment
    slow = st_.slow
    fast = jnp.clip(1 - slow, 0, 1)
    resets = (slow >= 0) & jnp.isfinite(st_.c_fast)
    if coordinate:
        bounds.append(jnp.where(resets, room(st_.c_fast - ARRIVAL_TOL - 2 * margin - st_.s[fast], speed[fast]), inf))
    k = 1 + jnp.min(jnp.stack(bounds))  # ticks t+1 … t+k-1 within every bound
    k = jnp.clip(jnp.nan_to_num(k, nan=1.0, posinf=k_max), 1, k_max).astype(jnp.int32)
    # a pause ends at pause_end; an overdue one (its leg start held back) only stays
    # quiet while it is held back, and this tick's bookkeeping may just have released it
    pausing = st_.phase == PAUSE
    wait = jnp.where(st_.pause_end > st_.t, st_.pause_end - st_.t, jnp.where(_start_blocked(st_, model), k_max, 1))
    k = jnp.minimum(k, jnp.min(jnp.where(pausing, wait, k_max)))
    k = jnp.clip(jnp.minimum(k, sp.max_ticks - st_.t), 1, k_max)

    def arc(j):  # the arms' arc lengths at the end of tick t+j-1, as single ticks compute them
        return jnp.where(moving, _arc_after(st_, st_.x + j, sp, coordinate), st_.s)

    def pos_at(j):
        s_ = arc(j)
        return jnp.stack([jnp.where(moving[a], on_segment(segs[a], s_[a]), st_.pos[a]) for a in range(2)])

    # Linear window: the separation is convex in the tick; its minimum is next to the vertex.
    vel = jnp.stack([jnp.where(speed[a] > 0, (segs[a][1] - segs[a][0]) * (sp.s0 / jnp.maximum(segs[a][3] - segs[a][2],
                                                                                          1e-30)), 0)
                     for a in range(2)])
    rel, w = st_.pos[0] - st_.pos[1], vel[0] - vel[1]
    ww = jnp.dot(w, w)
    vertex = jnp.nan_to_num(jnp.where(ww > 0, -jnp.dot(rel, w) / jnp.where(ww > 0, ww, 1), 1), posinf=k_max, neginf=1)
    j_lo = jnp.clip(jnp.floor(jnp.clip(vertex, 1, k_max)).astype(jnp.int32), 1, jnp.maximum(k - 1, 1))
    j_hi = jnp.clip(j_lo + 1, 1, jnp.maximum(k - 1, 1))
    linear_min = jnp.minimum(arm_model.separation(pos_at(j_lo)), arm_model.separation(pos_at(j_hi)))
    # Any other window: every tick of the first DENSE evaluated; k stops before the first within floor_sep.
    js = jnp.arange(1, DENSE, dtype=jnp.int32)
    dense = jax.vmap(lambda j: arm_model.separation(pos_at(j)))(js)
    first_low = jnp.min(jnp.where(dense <= floor_sep + margin, js, DENSE))
    k = jnp.where(linear, k, jnp.minimum(k, first_low))
    dense_min = jnp.min(jnp.where(js < k, dense, inf))
    window_min = jnp.where(linear, linear_min, dense_min)

    # the checks, at tick t+k-1 (the windows' arc lengths are monotone in the tick)
    s_j = arc(k - 1)
    travel = s_j - st_.s
    lo, hi = jnp.stack([g[4] for g in segs]), jnp.stack([g[5] for g in segs])
    ok = jnp.all(~moving | ((st_.path_len - s_j > ARRIVAL_TOL) & (s_j >= lo) & (s_j < hi)))
    ok &= ~linear | (sep - travel[0] - travel[1] > floor_sep + margin)
    ok &= window_min > floor_sep + margin
    ok &= jnp.all((travel <= 0) | (clear > travel + margin))
    ok &= jnp.all(jnp.isfinite(st_.pos)) & jnp.all(jnp.isfinite(st_.path_len)) & jnp.all(jnp.isfinite(s_j))
    if coordinate:
        ok &= ~resets | ~moving[fast] | (s_j[fast] < st_.c_fast - ARRIVAL_TOL)
        ok &= ~jnp.any(st_.estop) & (st_.prox_arm < 0)
    k = jnp.where(ok, k, 1)
    return k, jnp.where(k > 1, window_min, inf)


def _step_targets(st_: State, sp: SimParams, k: jax.Array, coordinate: bool, ready: jax.Array):
    """Where each moving arm's velocity function puts it after k more ticks (arc
    length, position from its cached segment), and whether the tick is taken
    (`live`: ready, and no moving arm leaves its cached segment) or waits for the
    lookup (`wait`). Steps (3)–(4) change none of the function's inputs, so an
    arm's target is known before them; an arm they stop simply does not move."""
    moving = st_.phase == MOVE
    new_s = jnp.where(moving, _arc_after(st_, st_.x + k, sp, coordinate), st_.s)
    new_pos, miss = _cached_points(st_, new_s, moving)
    return new_s, new_pos, ready & ~miss, ready & miss


def _taken(st_: State, new: State, live: jax.Array, wait: jax.Array, new_s: jax.Array, k: jax.Array) -> State:
    """The end of a tick: the clock moves on by k where it was taken; a waiting
    trial asks for the segments at its targets."""
    return new.replace(t=st_.t + live * k, booked=st_.booked & ~live, seg_due=wait,
                       seg_want=jnp.where(wait, new_s, st_.seg_want))


def advance(st_: State, task: Task, sp: SimParams, arm_model: ArmModel, coordinate: bool = True,
            max_skip: int = 1, model: int = VO, ready=True) -> State:
    """SPEC §6 steps (3)–(8), then the clock moves on: by one tick, or by the
    `quiet_ticks` (at most max_skip) that provably change nothing but the arms'
    positions.

    Only where `ready` and no moving arm leaves its cached segment (`_step_targets`)
    is the tick taken; elsewhere every update is masked out where it is made (a
    select of the whole state afterwards would cost a third of the tick) and a
    trial whose arm left its segment is marked `seg_due`.

    coordinate=False (the baselines of SPEC §7): no e-stop, hold, reset or
    deadlock; the arms only move and are measured.
    """
    k, window_min = quiet_ticks(st_, task, sp, arm_model, coordinate, max_skip, model)
    target_s, target_pos, live, wait = _step_targets(st_, sp, k, coordinate, ready)
    if not coordinate:
        return _advance_free(st_, sp, arm_model, k, window_min, target_s, target_pos, live, wait)
    st0 = st_
    moving = st_.phase == MOVE
    # (3) emergency stop on the positions at the start of the tick
    sep = arm_model.separation(st_.pos)
    # the adjusted trials' rule (the slow arm stops within the safety radius) and the
    # others' (a proximity release, then a proximity stop) never meet in one trial, so
    # the two stops are one `_stop` of the arm each rule picks
    adj = st_.slow >= 0
    adj_stop = adj & (sep <= sp.safety_radius) & live
    release = ~adj & (st_.prox_arm >= 0) & (sep > sp.detection_range) & live
    st_ = st_.replace(
        estop=jnp.where(release, st_.estop & (jnp.arange(2) != st_.prox_arm), st_.estop),
        prox_arm=jnp.where(release, -1, st_.prox_arm),
    )
    cand = _choose_slow_arm(st_)
    prox = ~adj & (st_.prox_arm < 0) & (st_.prev_sep > sp.safety_radius) & (sep <= sp.safety_radius) & _pick(moving, cand)
    prox &= live
    st_ = _stop(st_, jnp.where(adj, st_.slow, cand), adj_stop | prox)
    st_ = st_.replace(prox_arm=jnp.where(prox, cand, st_.prox_arm), prev_sep=jnp.where(live, sep, st_.prev_sep))
    # (4) step lengths from the velocity functions, then the fast-arm hold
    # (an arm that cannot move is never held, so the hold reads its target only where it can)
    can = moving & ~st_.estop & live
    d_next, d_now = _dist(target_pos, st_.pos[::-1]), _dist(st_.pos[0], st_.pos[1])  # d_now: the same for both arms
    held = can & st_.estop[::-1] & (d_next <= sp.safety_radius) & (d_next < d_now)
    # (5) move
    go = can & ~held
    advanced = go & (target_s > st_.s)
    st_ = st_.replace(
        x=st_.x + go * k,
        s=jnp.where(go, target_s, st_.s),
        pos=jnp.where(go[:, None], target_pos, st_.pos),
        held=jnp.where(live, held, st_.held),
        estop_episode=st_.estop_episode & ~advanced,
    )
    # (6) metrics
    st_ = _metrics(st_, sp, arm_model, k, window_min, live)
    # (7) velocity reset: the fast arm advanced to or past its collision point
    slow = st_.slow
    fast = jnp.clip(1 - slow, 0, 1)
    reached = _pick(st_.s, fast) >= st_.c_fast - ARRIVAL_TOL  # within 1 µm, as the oracle
    reset = (slow >= 0) & jnp.isfinite(st_.c_fast) & _pick(advanced, fast) & reached
    safe_slow = jnp.clip(slow, 0, 1)
    # The slow arm's return to v0 is not written here: the prediction the reset asks for
    # (`pending`) re-anchors every arm not at v0 (`_predict_setup`) before the trial moves
    # again, with the same values, and nothing before it reads the anchor. Writing it here
    # too would cost five selects over the whole batch on every tick.
    st_ = st_.replace(
        estop=jnp.where(reset, st_.estop & (jnp.arange(2) != safe_slow), st_.estop),
        slow=jnp.where(reset, -1, st_.slow),
        c_fast=jnp.where(reset, jnp.inf, st_.c_fast),
        pending=st_.pending | reset,
    )
    # (8) deadlock timer: one arm stopped by the safety rule, the other held by it
    blocked = (st_.estop[0] & st_.held[1]) | (st_.estop[1] & st_.held[0])
    dl = jnp.where(live, jnp.where(blocked, st_.deadlock_ticks + 1, 0), st_.deadlock_ticks)
    deadlock = (dl >= sp.deadlock_ticks) & (st_.status == st.RUNNING) & live
    stopped = jnp.where(st_.estop[0], 0, 1).astype(jnp.int32)
    st_ = st_.replace(
        deadlock_ticks=jnp.where(deadlock, 0, dl),
        velocity_adjustments=st_.velocity_adjustments - (deadlock & (st_.episode_arm >= 0)),
        episode_arm=jnp.where(deadlock, -1, st_.episode_arm),
        status=jnp.where(deadlock, st.SUSPENDED, st_.status),
        req_kind=jnp.where(deadlock, REQ_DEADLOCK, st_.req_kind),
        req_arm=jnp.where(deadlock, 1 - stopped, st_.req_arm),
    )
    return _taken(st0, st_, live, wait, target_s, k)


def _advance_free(st_: State, sp: SimParams, arm_model: ArmModel, k: jax.Array, window_min: jax.Array,
                  target_s: jax.Array, target_pos: jax.Array, live: jax.Array, wait: jax.Array) -> State:
    go = (st_.phase == MOVE) & live
    new = st_.replace(x=st_.x + go * k, s=jnp.where(go, target_s, st_.s),
                      pos=jnp.where(go[:, None], target_pos, st_.pos))
    new = _metrics(new, sp, arm_model, k, window_min, live)
    return _taken(st_, new, live, wait, target_s, k)


def _metrics(st_: State, sp: SimParams, arm_model: ArmModel, k: jax.Array, window_min: jax.Array,
             live=True) -> State:
    """SPEC §6 step (6) at the end of tick t+k-1: collision onsets, separation minimum
    (window_min: that of the ticks a fast-forward skipped), NaN guard; only where
    the tick is taken (`live`)."""
    sep = arm_model.separation(st_.pos)
    finite = jnp.isfinite(sep)  # as the oracle: a NaN or infinite coordinate makes the separation so
    st_ = _finish(st_, st.NUMERICAL_ERROR, st_.t + k, ~finite & live)
    colliding = sep < sp.collision_distance
    env = arm_model.env_collision(st_.pos, sp)
    return st_.replace(
        min_separation=jnp.where(live, jnp.minimum(jnp.minimum(st_.min_separation, sep), window_min),
                                 st_.min_separation),
        collisions_arm_arm=st_.collisions_arm_arm + (colliding & ~st_.in_collision & live),
        in_collision=jnp.where(live, colliding, st_.in_collision),
        collisions_arm_env=st_.collisions_arm_env + jnp.sum(env & ~st_.in_env & live),
        in_env=jnp.where(live, env, st_.in_env),
    )


# ---- the batched iteration ----------------------------------------------------------


# The loop's schedule where SimConfig leaves it automatic, per JAX backend: prediction slots
# per iteration (B / slot_divisor), quick-prediction slots (B / quick_divisor), motion ticks
# per iteration, the share of suspended trials that ends a device call and the most iterations of
# one call (`chunk`; `runner.simulate`). None of them changes a row (SPEC §11); each is the fastest
# full run measured on that backend (docs/benchmarks.md, "Schedules" and the optimisation log),
# except the accelerators' quick_divisor (B / 8, as their prediction slots) and chunk (4096, the
# length every call had before the CPU's was measured), not measured on a GPU yet.
AUTO_SCHEDULE = {
    "cpu": dict(slot_divisor=64, quick_divisor=16, chunk=512, ticks_per_iteration=1, suspend_share=16,
                straggler_max_skip=1, tail_lanes=1, precompile_stragglers=False, skip_idle_slots=True),
    "accelerator": dict(slot_divisor=8, quick_divisor=8, chunk=4096, ticks_per_iteration=4, suspend_share=64,
                        straggler_max_skip=FAST_FORWARD, tail_lanes=1024, precompile_stragglers=True,
                        skip_idle_slots=False),
}


def backend_kind(backend: Optional[str] = None) -> str:
    """"cpu" or "accelerator": the kind of `backend` (default: JAX's default backend) that the
    backend-dependent defaults (`AUTO_SCHEDULE`, `api.DEFAULT_BATCH`, `runner`'s automatic
    precision) are keyed by."""
    return "cpu" if (backend or jax.default_backend()) == "cpu" else "accelerator"


def auto_schedule(backend: Optional[str] = None) -> dict:
    """The automatic schedule of `backend` (default: JAX's default backend)."""
    return AUTO_SCHEDULE[backend_kind(backend)]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static configuration: changing any field recompiles."""

    mode: int = PICK_AND_PLACE
    model: int = VO  # VO, INDEPENDENT, HCSM or SEQUENTIAL
    predict_slots: int = 0  # trials booked/predicted per iteration; 0: automatic (ceil(B / slot_divisor), at least 1)
    slot_divisor: int = 0  # the automatic slot count's share of the batch; 0: the backend's (`AUTO_SCHEDULE`)
    quick_divisor: int = 0  # slots for predictions whose run starts at once: B / quick_divisor; 0: the
    # backend's (`AUTO_SCHEDULE`); -1: none (every prediction in the prediction slots; the rows are the same)
    # multiples of slots(B) an iteration may use when more trials are due (`_gathered`): each
    # iteration takes the smallest that serves every due trial, else the largest (capped at B)
    slot_tiers: tuple = (1,)
    arm_model: ArmModel = PointArms()
    replan_done_arm: bool = True
    ticks_per_iteration: int = 0  # motion steps a trial may take per loop iteration; 0: the backend's
    max_skip: int = 1  # ticks a quiet trial may advance in one motion step (`quiet_ticks`); 1: tick by tick.
    # Rows do not depend on it (tests/test_shortcuts.py). On the CPU the bounds cost more than the ticks they
    # save (docs/benchmarks.md); on accelerators it is not measured yet.
    devices: int = 1  # devices the batch is split over (`batch_sharding`; the first `devices` of JAX's
    # default backend): each runs the loop on its own rows with its own slots. Rows do not depend on it.
    skip_idle_slots: int = 0  # 1: an iteration in which no trial is due for a slot skips the slots' work
    # (a `lax.cond`); -1: every iteration runs it; 0: the backend's (`AUTO_SCHEDULE`). Rows do not depend on it.

    def quick_slots(self, b: int) -> int:
        """Slots per iteration for the predictions whose run starts at once (`_quick_predictions`)."""
        d = self.quick_divisor or auto_schedule()["quick_divisor"]
        return min(b, max(1, -(-b // d))) if d > 0 else 0

    def divisor(self) -> int:
        return self.slot_divisor or auto_schedule()["slot_divisor"]

    def skips_idle_slots(self) -> bool:
        return self.skip_idle_slots > 0 if self.skip_idle_slots else auto_schedule()["skip_idle_slots"]

    def motion_ticks(self) -> int:
        return self.ticks_per_iteration or auto_schedule()["ticks_per_iteration"]

    def slots(self, b: int) -> int:
        k = self.predict_slots or max(1, -(-b // self.divisor()))
        return min(k, b)

    def tiers(self, b: int) -> tuple:
        """The slot counts an iteration chooses from, ascending."""
        k = self.slots(b)
        return tuple(sorted({min(b, k * int(m)) for m in self.slot_tiers} | {k}))


def _start_blocked(st_: State, model: int) -> jax.Array:
    """(2,) whether each arm's next leg start is held back by HCSM's bowl lock or
    Sequential's turn (only bookkeeping events change either)."""
    arm = jnp.arange(2)
    if model == HCSM:
        return (st_.carrying >= 0) & (st_.bowl_lock == 1 - arm)
    if model == SEQUENTIAL:
        return (st_.carrying < 0) & (st_.turn != arm) & (st_.phase[::-1] != DONE)
    return jnp.zeros(2, bool)


def booking_due(st_: State, sp: SimParams, model: int = VO) -> jax.Array:
    """Whether this tick's bookkeeping can change anything but `booked`.

    False means `bookkeeping` would only mark the tick booked: no arm has
    arrived, no pause ends or has ended (HCSM's lock or Sequential's turn
    blocking a leg start that is already overdue changes nothing), the trial
    is neither complete nor timed out.
    """
    t = st_.t
    arrived = (st_.phase == MOVE) & (st_.path_len - st_.s <= ARRIVAL_TOL)
    over = (st_.phase == PAUSE) & (t >= st_.pause_end)
    starting = over & ((t == st_.pause_end) | ~_start_blocked(st_, model))
    event = jnp.any(arrived | starting) | jnp.all(st_.phase == DONE) | (t >= sp.max_ticks)
    return ~st_.booked & (st_.status == st.RUNNING) & event


class _TrialRows:
    """Trial i's part of a batched table, read in place: `view[k]` is `table[i][k]`.

    A slot's task reads a few rows of the path table (a leg's arc lengths, a segment's
    two points); gathering the trial's whole table into the slot first would move
    (L + 2) × W points per slot and iteration."""

    def __init__(self, table: jax.Array, i: jax.Array):
        self.table, self.i = table, i

    def __getitem__(self, key):
        return self.table[(self.i, *(key if isinstance(key, tuple) else (key,)))]

    @property
    def shape(self):
        return self.table.shape[1:]

    @property
    def dtype(self):
        return self.table.dtype


def _slot_task(tasks: Task, i: jax.Array) -> Task:
    """Trial i's task for a slot: its path points and arc lengths read in place, the rest gathered."""
    big = ("paths_pts", "paths_cum")
    return Task(**{f.name: _TrialRows(getattr(tasks, f.name), i) if f.name in big else getattr(tasks, f.name)[i]
                   for f in dataclasses.fields(Task)})


def _on_slots(fn, state, due: jax.Array, k: int, skip_idle: bool = False):
    """Apply `fn(states, rows)` (a batch of trials in, the same batch out) to at most k
    trials where `due` (gathered into slots, scattered back); the others are unchanged.
    `state`: any tree of arrays with the trials first. skip_idle: where no trial is due,
    run none of it (a `lax.cond`; its slots would only gather, compute and drop)."""
    if skip_idle:
        return jax.lax.cond(jnp.any(due), functools.partial(_on_slots, fn, k=k), lambda s, _: s, state, due)
    b = due.shape[0]
    (idx,) = jnp.nonzero(due, size=k, fill_value=b)
    safe = jnp.minimum(idx, b - 1)
    gathered = jax.tree.map(lambda x: x[safe], state)
    sub = fn(gathered, safe)
    # a leaf fn left as it was gathered (the same traced value) is not written back
    return jax.tree.map(lambda full, g, part: full if part is g else full.at[idx].set(part.astype(full.dtype),
                                                                                      mode="drop"),
                        state, gathered, sub)


def _book_quiet(cfg: SimConfig, sp: SimParams, state: State) -> tuple[State, jax.Array]:
    """Mark booked every running trial whose bookkeeping is a no-op; return the
    state and the trials whose bookkeeping is due."""
    due = jax.vmap(booking_due, in_axes=(0, None, None))(state, sp, cfg.model)
    quiet = (state.status == st.RUNNING) & ~state.booked & ~due
    return state.replace(booked=state.booked | quiet), due


def _tick(cfg: SimConfig, sp: SimParams, tasks: Task, state: State) -> State:
    """Steps (3)–(8) for every trial that is booked and has no prediction due."""
    coordinate = cfg.model == VO
    if not coordinate:  # the baselines never predict: a leg start's request is void
        state = state.replace(pending=jnp.zeros_like(state.pending))
    ready = (state.status == st.RUNNING) & state.booked & ~state.pending
    # a tick whose step leaves an arm's cached segment is not taken: it waits for the lookup
    moved = jax.vmap(advance, in_axes=(0, 0, None, None, None, None, None, 0))(state, tasks, sp, cfg.arm_model,
                                                                               coordinate, cfg.max_skip, cfg.model,
                                                                               ready)
    return jax.tree.map(lambda n, o: n.astype(o.dtype), moved, state)


# Every slot's search takes SEARCH_TRIPS trips together; the searches still going then
# go on, gathered into slots / TAIL_DIVISOR lanes (at least the backend's `tail_lanes` of
# `AUTO_SCHEDULE`, where a lane costs nothing until thousands run), to their ends
# (`_search_slots`).
SEARCH_TRIPS = 2
TAIL_DIVISOR = 16


def _book_and_predict(cfg: SimConfig, sp: SimParams, tasks: Task, sub: State, rows: jax.Array) -> State:
    """Steps (1) and (2) of the trials in slots (`rows` of the batch): bookkeeping, then
    the prediction where one is due, its search run across the slots (`_search_slots`)."""

    def book(st_, i):
        task = _slot_task(tasks, i)
        return refresh_segments(bookkeeping(st_, task, sp, cfg.mode, cfg.model), task)

    sub = jax.vmap(book)(sub, rows)
    if cfg.model != VO:  # the baselines never predict
        return sub
    due = (sub.status == st.RUNNING) & sub.pending
    pre = jax.vmap(_predict_setup)(sub)
    found, k_first, k_last = _search_slots(cfg, sp, tasks, pre, rows, due)
    new = jax.vmap(lambda p, i, f, k1, k2: _predict_apply(p, sp, cfg.replan_done_arm, f, k1, k2, _slot_task(tasks, i)))(
        pre, rows, found, k_first, k_last)
    return _merge(due, new, sub)


def _lanes(mask: jax.Array, like: jax.Array) -> jax.Array:
    """`mask` (a scalar, or one value per lane) shaped to broadcast against `like` (lanes first)."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def _search_slots(cfg: SimConfig, sp: SimParams, tasks: Task, pre: State, rows: jax.Array, due: jax.Array):
    """`collision_run` of every slot where `due` (the slots' states after `_predict_setup`).

    Under vmap a loop runs until its longest lane ends, and while most predictions take
    two trips of the search, one in a hundred takes 3 to 22 (a 500-trial full run:
    97 % took 2): over 125 000 slots nearly every iteration would wait for a 20-trip
    search. So every slot takes up to SEARCH_TRIPS trips together, and the searches
    still going are gathered into slots / TAIL_DIVISOR lanes (at least `tail_lanes`) and
    run to their ends (again, until none is left). The trips are each lane's own, so the runs are those
    of `collision_run`.
    """
    k = due.shape[0]

    def trips(limit):
        return jax.vmap(lambda p, i, c: _search_trips(p, _slot_task(tasks, i), sp, cfg.arm_model, c, limit))

    c = jax.vmap(_search_start, in_axes=(0, None, 0))(pre, sp, due)
    c = trips(SEARCH_TRIPS)(pre, rows, c)
    k2 = min(k, max(1, k // TAIL_DIVISOR, auto_schedule()["tail_lanes"]))

    def tail(c):  # the searches still going, k2 at a time (lanes `j` of the slots), to their ends
        return _on_slots(lambda part, j: trips(None)(jax.tree.map(lambda x: x[j], pre), rows[j], part), c,
                         c[1] != FINISHED, k2)

    c = jax.lax.while_loop(lambda c: jnp.any(c[1] != FINISHED), tail, c)
    return jax.vmap(_search_result)(pre, c)


def _gathered(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, due: jax.Array) -> State:
    """Steps (1)–(2) for the due trials, on the fewest slots of `cfg.tiers(B)` that hold
    them all (else the most): a due trial that finds no slot waits, and every slot costs
    a prediction whether it is used or not (unless `skips_idle_slots` and none is due)."""
    step12 = functools.partial(_book_and_predict, cfg, sp, tasks)
    tiers = cfg.tiers(due.shape[0])
    branches = [functools.partial(_on_slots, step12, k=k, skip_idle=cfg.skips_idle_slots()) for k in tiers]
    if len(branches) == 1:
        return branches[0](state, due)
    n_due = jnp.sum(due, dtype=jnp.int32)
    which = jnp.sum(n_due > jnp.asarray(tiers[:-1], jnp.int32))
    return jax.lax.switch(which, branches, state, due)


def _iteration(cfg: SimConfig, sp: SimParams, tasks: Task, state: State) -> State:
    """One loop iteration for the whole batch: up to `ticks_per_iteration` ticks per trial.

    The first tick: the predictions `_quick_run_start` settles are made in
    `quick_slots(B)` slots of their own; then the trials whose bookkeeping is due
    or whose prediction is still due are gathered into at most `slots(B)` slots,
    booked and predicted there;
    every other running trial's bookkeeping is a no-op and is only marked done.
    Then every trial that is booked and has no prediction due moves. Further
    ticks (ticks_per_iteration > 1) run the motion only, for the trials whose
    bookkeeping stays a no-op (and quick predictions where due); the others wait
    for the next iteration, on their own clocks.
    """
    b = state.t.shape[0]
    state, due = _book_quiet(cfg, sp, state)
    state = _quick_predictions(cfg, sp, tasks, state, due)
    due = due | ((state.status == st.RUNNING) & state.seg_due)
    if cfg.model == VO:
        due = due | ((state.status == st.RUNNING) & state.pending)
    state = _gathered(cfg, sp, tasks, state, due)
    state = _tick(cfg, sp, tasks, state)

    def more(_, s):
        s, due_ = _book_quiet(cfg, sp, s)
        return _tick(cfg, sp, tasks, _quick_predictions(cfg, sp, tasks, s, due_))

    # the further ticks as one loop body: the motion is compiled twice, not once per tick
    return jax.lax.fori_loop(0, cfg.motion_ticks() - 1, more, state) if cfg.motion_ticks() > 1 else state


def _loop(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended):
    limit = jnp.iinfo(jnp.int32).max if max_suspended is None else max_suspended

    def cond(c):
        i, s = c
        waiting = jnp.sum(s.status == st.SUSPENDED, dtype=jnp.int32)
        return (i < chunk) & jnp.any(s.status == st.RUNNING) & (waiting < limit)

    def body(c):
        i, s = c
        return i + 1, _iteration(cfg, sp, tasks, s)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), state))


BATCH_AXIS = "trials"


@functools.lru_cache(maxsize=None)
def _mesh(devices: int) -> jax.sharding.Mesh:
    available = jax.devices()
    if not 1 <= devices <= len(available):
        raise ValueError(f"SimConfig.devices = {devices!r}: JAX's default backend has {len(available)} device(s)")
    return jax.sharding.Mesh(np.array(available[:devices]), (BATCH_AXIS,))


def batch_sharding(devices: int) -> Optional[jax.sharding.NamedSharding]:
    """Batch rows split evenly over the first `devices` devices (None for one device)."""
    if devices <= 1:
        return None
    return jax.sharding.NamedSharding(_mesh(devices), jax.sharding.PartitionSpec(BATCH_AXIS))


def place(tree, devices: int):
    """`tree` (batch-major arrays: a State or a Task) split over `devices` devices, as the
    loop wants it; for one device, gathered onto the first if it lies on several. The
    batch must be a multiple of `devices`."""
    sharding = batch_sharding(devices)
    if sharding is not None:
        return jax.device_put(tree, sharding)
    leaf = jax.tree.leaves(tree)[0]
    on = getattr(leaf, "sharding", None)
    return tree if on is None or len(on.device_set) <= 1 else jax.device_put(tree, jax.devices()[0])


def _shard_limits(max_suspended, devices: int):
    """Each device's share of the suspended-trial limit: `max_suspended` is None (no limit),
    one number for the whole batch (split evenly, rounded up) or one per device."""
    if max_suspended is None:
        return np.full(devices, np.iinfo(np.int32).max, np.int32)
    m = np.asarray(max_suspended, np.int32)  # on the host: the split reads one per device call
    if m.ndim == 0:
        return np.full(devices, -(-m // devices), np.int32)
    if m.shape != (devices,):
        raise ValueError(f"max_suspended has shape {m.shape}: give one number, or one per device ({devices})")
    return m


def _chunk_state(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended=None) -> State:
    return _loop(cfg, sp, tasks, state, chunk, max_suspended)[1]


def _chunk_counted(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk, max_suspended=None):
    return _loop(cfg, sp, tasks, state, chunk, max_suspended)


_chunk_state.__name__ = _chunk_state.__qualname__ = "run_chunk"  # the name JAX gives its compiles
_chunk_counted.__name__ = _chunk_counted.__qualname__ = "run_chunk_counted"


def _device_rows(tree, n: int) -> list:
    """Each of the n devices' rows of a batch-major tree split over them (`place`), as
    single-device arrays: views of the tree's buffers, no copy."""
    leaves, treedef = jax.tree.flatten(place(tree, n))
    per_leaf = [[s.data for s in sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)] for x in leaves]
    return [jax.tree.unflatten(treedef, [p[d] for p in per_leaf]) for d in range(n)]


def _whole(parts: list, n: int):
    """The inverse of `_device_rows`: one batch-major tree split over n devices, no copy."""
    sharding = batch_sharding(n)
    leaves = [jax.tree.leaves(p) for p in parts]
    out = [jax.make_array_from_single_device_arrays((sum(ls[i].shape[0] for ls in leaves),) + leaves[0][i].shape[1:],
                                                    sharding, [ls[i] for ls in leaves])
           for i in range(len(leaves[0]))]
    return jax.tree.unflatten(jax.tree.structure(parts[0]), out)


def _on_device(tree, d: int):
    """A replicated (small) tree, or its abstract form, committed to device d."""
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[d])
    if all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(tree)):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type, sharding=dev), tree)
    return jax.device_put(tree, dev)


def _abstract_rows(tree, n: int, d: int):
    """Device d's rows of a batch-major tree split over n devices, as ShapeDtypeStructs."""
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[d])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((x.shape[0] // n,) + x.shape[1:], x.dtype,
                                                       weak_type=getattr(x, "weak_type", False), sharding=dev), tree)


_POOL: dict = {}


def _each_device(fn, n: int) -> list:
    """[fn(0), ..., fn(n-1)], each in a thread of its own (in this thread's precision), so that
    the devices' compiles run side by side and no device waits for another's dispatch."""
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOL.get(n)
    if pool is None:
        pool = _POOL[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="bivo-device")
    x64 = jax.config.jax_enable_x64  # a thread starts with the global value, not this context's

    def one(d):
        with jax.enable_x64(x64):
            return fn(d)

    return list(pool.map(one, range(n)))


class _Compiled:
    """`_SplitLoop.lower(...).compile()` where the batch is split: one executable per device,
    called as the single-device one is, `(sp, tasks, state, chunk, max_suspended=None)`."""

    def __init__(self, compiled: list, counted: bool):
        self.compiled, self.counted = compiled, counted

    def __call__(self, sp, tasks, state, chunk, max_suspended=None):
        n = len(self.compiled)
        return _split_call(lambda d, *a: self.compiled[d](*a), n, self.counted, sp, tasks, state, chunk, max_suspended)

    def cost_analysis(self):
        return self.compiled[0].cost_analysis()  # every device's program is the same


class _Lowered:
    def __init__(self, lowered: list, counted: bool):
        self.lowered, self.counted = lowered, counted

    def compile(self) -> _Compiled:
        return _Compiled(_each_device(lambda d: self.lowered[d].compile(), len(self.lowered)), self.counted)


def _split_call(call, n: int, counted: bool, sp, tasks, state, chunk, max_suspended):
    """One device call per device on its own rows, dispatched from a thread each; the rows
    come back as one batch split over the n devices."""
    limits = _shard_limits(max_suspended, n)
    tasks_d, state_d = _device_rows(tasks, n), _device_rows(state, n)
    outs = _each_device(lambda d: call(d, _on_device(sp, d), tasks_d[d], state_d[d], chunk, np.int32(limits[d])), n)
    if counted:
        return jnp.max(jnp.stack([jax.device_put(i, jax.devices()[0]) for i, _ in outs])), _whole([s for _, s in outs], n)
    return _whole(outs, n)


def _split_args(sp, tasks, state, chunk, max_suspended=None) -> tuple:
    return sp, tasks, state, chunk, max_suspended


class _SplitLoop:
    """The device call: up to `chunk` loop iterations. With `cfg.devices` = n > 1 the batch
    (placed by `place`) is split over n devices, and each device runs an executable of its
    own on its rows, all n dispatched at once: every device's loop has its own slots, stops
    on its own and never waits for another's trials, so no row depends on the split.

    One executable per device, not one program partitioned over them (`shard_map`): on
    the CPU, where each device is a core, XLA ran the partitioned program's iteration about
    1.35 x slower than the same rows as one executable per device (docs/benchmarks.md).
    The price is a compile per device: compiled side by side, but an XLA compile already
    keeps about 1.5 cores busy, so on 2 cores the pair takes about 1.7 x one compile."""

    def __init__(self, fun, counted: bool):
        self.jitted = jax.jit(fun, static_argnames=("cfg",), donate_argnames=("state",))
        self.counted = counted
        functools.update_wrapper(self, fun)

    def __call__(self, cfg: SimConfig, *args):
        """(cfg, sp, tasks, state, chunk, max_suspended=None)."""
        n = cfg.devices
        if n <= 1:
            return self.jitted(cfg, *args)  # as given: an omitted max_suspended is another program
        one = dataclasses.replace(cfg, devices=1)
        return _split_call(lambda d, *a: self.jitted(one, *a), n, self.counted, *_split_args(*args))

    def lower(self, cfg: SimConfig, *args):
        """As `jax.jit(...).lower`; with the batch split, one lowering per device (of its rows),
        whose `compile()` compiles them side by side."""
        n = cfg.devices
        if n <= 1:
            return self.jitted.lower(cfg, *args)
        sp, tasks, state, chunk, _ = _split_args(*args)
        one = dataclasses.replace(cfg, devices=1)
        return _Lowered([self.jitted.lower(one, _on_device(sp, d), _abstract_rows(tasks, n, d),
                                           _abstract_rows(state, n, d), chunk, np.int32(0)) for d in range(n)],
                        self.counted)

    def _cache_size(self) -> int:
        return self.jitted._cache_size()


run_chunk = _SplitLoop(_chunk_state, counted=False)
run_chunk.__doc__ = """run_chunk(cfg, sp, tasks, state, chunk, max_suspended=None) -> State

Up to `chunk` iterations (traced: any length, one compile); stops once no trial runs,
or once `max_suspended` trials (traced; default: no limit) wait for the host.

With `cfg.devices` > 1 the batch is split over that many devices (`place` it so),
each running its own loop (`_SplitLoop`); `max_suspended` is then one limit per device,
or one for the batch that each device takes an even share of.

A suspended trial's clock stands still, so where a call stops changes no row. The
state is donated."""

run_chunk_counted = _SplitLoop(_chunk_counted, counted=True)
run_chunk_counted.__doc__ = """`run_chunk` that also returns the number of iterations it ran (for benchmarks;
split over devices: the most any device ran)."""


@functools.partial(jax.jit, static_argnames=("cfg", "chunk"))
def trace_chunk(cfg: SimConfig, sp: SimParams, tasks: Task, state: State, chunk: int):
    """Like run_chunk, but records every iteration (see `runner.trace`)."""

    cfg = dataclasses.replace(cfg, ticks_per_iteration=1, max_skip=1)

    def body(s, _):
        before = jax.vmap(bookkeeping, in_axes=(0, 0, None, None, None))(s, tasks, sp, cfg.mode, cfg.model)
        new = _iteration(cfg, sp, tasks, s)
        valid = (before.status == st.RUNNING) & (new.t > s.t)
        rec = dict(t=s.t, pos=before.pos, phase=before.phase, slow=new.slow, estop=new.estop, held=new.held,
                   velocity_adjustments=new.velocity_adjustments, adjustment_updates=new.adjustment_updates,
                   emergency_stops=new.emergency_stops, path_recalculations=new.path_recalculations,
                   predictions=new.predictions, collisions_detected=new.collisions_detected, valid=valid)
        return new, rec

    return jax.lax.scan(body, state, None, length=chunk)


def to_device_tasks(arrs: TaskArrays, dtype=jnp.float32, slot_waypoints: int = 32) -> Task:
    """Device form of a batch: its legs, then each arm's (empty) replan slot, in one table
    as wide as the longest leg or `slot_waypoints`, whichever is more. Only the legs'
    own waypoints travel; the padding is written on the device (`_path_table`)."""
    w = max(arrs.legs_pts.shape[2], slot_waypoints)
    host = np.dtype(dtype)  # cast before the transfer: a million trials' legs are gigabytes
    n = np.concatenate([np.sum(np.isfinite(arrs.legs_cum), axis=-1), np.full((arrs.n_trials, 2), 2)], axis=1)
    length = np.concatenate([arrs.legs_len, np.zeros((arrs.n_trials, 2))], axis=1)
    f = lambda a: jnp.asarray(np.asarray(a, host))
    i = lambda a: jnp.asarray(a, jnp.int32)
    start = f(arrs.start)
    pts, cum = _path_table(f(arrs.legs_pts), f(arrs.legs_cum), start, w)
    return Task(
        paths_pts=pts,
        paths_cum=cum,
        paths_n=i(n),
        paths_len=f(length),
        legs_ok=jnp.asarray(arrs.legs_ok),
        leg_kind=i(arrs.leg_kind),
        start=start,
        objects=f(arrs.objects),
        side=i(arrs.side),
        marks=f(arrs.marks),
        script_legs=i(arrs.script_legs),
        script_pauses=i(arrs.script_pauses),
        initial_pause=i(arrs.initial_pause),
    )


@functools.partial(jax.jit, static_argnames="w")
def _path_table(legs_pts, legs_cum, start, w: int):
    """The (B, L + 2, w) path table from the legs (B, L, n): each leg padded by repeating its
    last point (never reached) with arc lengths inf, then each arm's replan slot holding
    its start as a zero-length path."""
    b, n_leg, n = legs_pts.shape[:3]
    inf = jnp.asarray(jnp.inf, legs_cum.dtype)
    legs = jnp.concatenate([legs_pts, jnp.broadcast_to(legs_pts[:, :, -1:], (b, n_leg, w - n, 3))], axis=2)
    slots = jnp.broadcast_to(start[:, :, None, :], (b, 2, w, 3))
    cum_legs = jnp.concatenate([legs_cum, jnp.full((b, n_leg, w - n), inf)], axis=2)
    cum_slots = jnp.where(jnp.arange(w) < 2, jnp.zeros((), legs_cum.dtype), inf)
    cum = jnp.concatenate([cum_legs, jnp.broadcast_to(cum_slots, (b, 2, w))], axis=1)
    return jnp.concatenate([legs, slots], axis=1), cum
