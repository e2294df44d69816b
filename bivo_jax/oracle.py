"""A slow, readable NumPy/Python oracle of docs/model.md §3–§6, one trial at a time.

This is the simulation the way the thesis' own code would be written: a loop
over ticks, an `if` for every rule, float64 throughout. It exists to check the
JAX simulator (`bivo_jax.core`, run by `bivo_jax.batch`) trial by trial, and as the executable reading
of docs/model.md: where docs/model.md is silent, the decision is made here first, in a
comment, and the JAX version follows it.

It also records *near-boundary comparisons*: every threshold comparison whose
two sides are closer than `NEAR` (relative) is logged with its tick, so that a
test can show that a trial on which float32 JAX and float64 oracle disagree
was decided by a comparison within float32 rounding of its boundary.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from typing import Optional

import numpy as np

from . import status as st
from .core.coordination import MODELS
from .core.types import DONE_ARM_MARGIN
from .core.velocity import VELOCITY_FUNCTIONS
from .params import Params
from .replan import Replanner, ReplanRequest
from .tasks import (
    hcsm_sides,
    KIND_SCRIPTED,
    KIND_TO_BOWL,
    KIND_TO_HOME,
    KIND_TO_OBJECT,
    PICK_AND_PLACE,
    TrialTask,
    clean_polyline,
    leg_bowl_to_home,
    leg_bowl_to_object,
    leg_home_to_object,
    leg_object_to_bowl,
)

ARRIVAL_TOL = 1e-6  # m: an arm within 1 µm of its leg end has arrived (docs/model.md §6)
GROWTH_TOL = 1e-9  # m per tick: "departing" arms separate faster than this (docs/model.md §5)
# Relative closeness logged as a near-boundary comparison: float32 arc lengths,
# re-anchored at every prediction, drift by ~1e-7 m over a trial (hundreds of
# re-anchors of a 0.4 m leg), so "within float32 rounding" is ~1 µm at δc.
NEAR = 2e-5

MOVE, PAUSE, DONE = 0, 1, 2
WAIT = 3  # mid-leg, standing until the other arm's swapped leg ends (docs/model.md §6.11)
FREE, ADJUSTED = 0, 1


class Path:
    """A polyline with arc-length lookup (thesis eqs. 3.6–3.8, without materialising points)."""

    def __init__(self, points: np.ndarray):
        self.points = [tuple(float(c) for c in p) for p in clean_polyline(points)]
        self.cum = [0.0]
        for a, b in zip(self.points[:-1], self.points[1:]):
            self.cum.append(self.cum[-1] + math.dist(a, b))
        self.length = self.cum[-1]

    def at(self, s: float) -> tuple[float, float, float]:
        n = len(self.points)
        i = min(max(bisect.bisect_right(self.cum, s) - 1, 0), n - 2)
        seg = self.cum[i + 1] - self.cum[i]
        f = (s - self.cum[i]) / seg if seg > 0 else 0.0
        a, b = self.points[i], self.points[i + 1]
        return (a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f)

    def at_many(self, s: np.ndarray) -> np.ndarray:
        """`at` for an array of arc lengths, same arithmetic."""
        pts, cum = np.asarray(self.points), np.asarray(self.cum)
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(pts) - 2)
        seg = cum[i + 1] - cum[i]
        f = np.where(seg > 0, (s - cum[i]) / np.where(seg > 0, seg, 1.0), 0.0)
        a, b = pts[i], pts[i + 1]
        return a + (b - a) * f[:, None]


@dataclasses.dataclass
class Arm:
    phase: int = PAUSE
    pause_end: int = 0
    leg: int = -1
    path: Optional[Path] = None
    anchor_s: float = 0.0
    x: int = 0  # ticks advanced since the anchor
    mode: int = FREE
    mu: float = 0.0
    s: float = 0.0
    pos: tuple = (0.0, 0.0, 0.0)
    estop: bool = False
    estop_episode: bool = False
    held: bool = False
    script_step: int = -1
    carrying: int = -1  # object index being carried (pick-and-place)
    done_replanned: bool = False

    @property
    def moving(self) -> bool:
        return self.phase == MOVE

    def goal(self):
        return self.path.points[-1] if self.path is not None else self.pos

    def remaining(self) -> float:
        return self.path.length - self.s


@dataclasses.dataclass
class OracleResult:
    status: int
    end_tick: int
    velocity_adjustments: int = 0
    adjustment_updates: int = 0
    emergency_stops: int = 0
    path_recalculations: int = 0
    unresolved_deadlocks: int = 0
    collisions_arm_arm: int = 0
    collisions_arm_env: int = 0
    min_separation_m: float = math.inf
    predictions: int = 0
    collisions_detected: int = 0  # predictions that found a run (thesis table 4.3.2)
    near_boundary: list = dataclasses.field(default_factory=list)
    trace: Optional[np.ndarray] = None  # (ticks, 2, 3) positions at the start of each tick
    events: list = dataclasses.field(default_factory=list)


# ---- velocity functions (docs/model.md §6; thesis eqs. 3.9–3.11, 4.2–4.6) -------------------


def adjusted_distance(fn: str, x: int, mu: float, p: Params) -> float:
    """Distance d(x) moved x ticks after an adjustment with collision distance mu began: the
    oracle law of velocity function `fn` (`core.velocity.VELOCITY_FUNCTIONS`)."""
    if mu <= 0.0:
        return 0.0  # a run starting now: hold
    if mu <= p.step_length:
        return mu if x >= 1 else 0.0  # one step straight to the collision point
    return VELOCITY_FUNCTIONS[fn].oracle(x, mu, p)


class Oracle:
    """Simulates one trial. `run()` returns an OracleResult."""

    def __init__(self, task: TrialTask, p: Params, replanner: Optional[Replanner] = None, trace: bool = False,
                 trial: int = 0, model: str = "vo"):
        if model not in MODELS:
            raise ValueError(f"model = {model!r}: must be one of {', '.join(MODELS)}")
        self.trial, self.model = trial, MODELS[model]  # its hooks: `model.oracle`
        self.bowl_lock = -1  # HCSM: the arm holding the bowl
        self.turn = 0  # sequential: the arm whose pick-and-drop cycle it is
        self.side = hcsm_sides(task.objects)
        self.task, self.p = task, p.validate()
        self.replanner = replanner
        self.want_trace = trace
        self.paths = [Path(leg) for leg in task.legs]
        self.s0 = p.step_length
        self.arms = [Arm(pos=tuple(float(c) for c in task.start[a])) for a in range(2)]
        self.claimed = [False] * len(task.objects)
        self.r = OracleResult(status=st.RUNNING, end_tick=0)
        # trial-level response state
        self.slow = -1  # arm slowed by the active adjustment, -1 none
        self.c_fast = math.inf  # fast arm's collision point (arc length); inf: no path reset
        self.episode_arm = -1
        self.prox_arm = -1  # arm stopped by the no-adjustment safety rule
        self.prev_sep = self.sep()  # arms that start within r_s have not come within it
        self.deadlock_ticks = 0
        self.in_collision = False
        self.in_env = [False, False]
        self.pending = False
        self.temp_obstacle = None
        self.n_replans = 0

    # ---- helpers ---------------------------------------------------------------
    def near(self, what: str, t: int, lhs: float, rhs: float, scale: float):
        """Log a comparison lhs vs rhs closer than float32 rounding at magnitude `scale`."""
        if abs(lhs - rhs) <= NEAR * max(abs(rhs), scale):
            self.r.near_boundary.append((t, what, lhs - rhs))

    def sep(self) -> float:
        return math.dist(self.arms[0].pos, self.arms[1].pos)

    def anchor(self, arm: Arm, mode: int = FREE, mu: float = 0.0):
        arm.anchor_s, arm.x, arm.mode, arm.mu = arm.s, 0, mode, mu

    def start_leg(self, a: int, leg: int, t: int) -> bool:
        arm = self.arms[a]
        if not self.task.legs_ok[leg]:
            self.finish(st.PLANNING_FAILED, t)
            return False
        arm.leg, arm.path, arm.phase, arm.s = leg, self.paths[leg], MOVE, 0.0
        arm.done_replanned = False
        self.anchor(arm)
        arm.pos = arm.path.at(0.0)
        self.pending = True  # trigger (a)
        return True

    def finish(self, status: int, t: int):
        if self.r.status == st.RUNNING:
            self.r.status, self.r.end_tick = status, t

    def next_leg(self, a: int, t: int) -> int:
        """The leg an arm starts after its pause; -1: done."""
        arm, task, n = self.arms[a], self.task, len(self.task.objects)
        if task.mode != PICK_AND_PLACE:
            arm.script_step += 1
            if arm.script_step >= task.script_legs.shape[1] or task.script_legs[a, arm.script_step] < 0:
                return -1
            return int(task.script_legs[a, arm.script_step])
        if arm.carrying >= 0:  # grabbed: take it to the bowl
            return leg_object_to_bowl(arm.carrying, n)
        best = self.nearest_object(a, t)
        at_home = arm.leg < 0 or task.leg_kind(arm.leg) == KIND_TO_HOME
        if self.model.claims_only_at_home and not at_home:
            best = -1  # after a drop it goes home first
        if best < 0:
            return -1 if at_home else leg_bowl_to_home(a, n)
        self.claimed[best] = True
        arm.carrying = best
        return leg_home_to_object(a, best, n) if at_home else leg_bowl_to_object(best, n)

    def nearest_object(self, a: int, t: int, excluded=lambda j: False) -> int:
        """The object arm a claims from where it stands (docs/model.md §3): the nearest unclaimed
        one by Euclidean distance (the reference code multiplies vectors: a bug) that the model
        lets it claim and that is not `excluded`; -1 if none."""
        arm, task = self.arms[a], self.task
        best, best_d, second = -1, math.inf, math.inf
        for j in range(len(task.objects)):
            if self.claimed[j] or not self.model.oracle.claimable(self, a, j) or excluded(j):
                continue
            d = math.dist(arm.pos, tuple(task.objects[j]))
            if d < best_d:
                best, best_d, second = j, d, best_d
            elif d < second:
                second = d
        if math.isfinite(second):
            self.near("claim", t, best_d, second, 1.0)
        return best

    def begin_next(self, a: int, t: int):
        arm = self.arms[a]
        leg = self.next_leg(a, t)
        if leg < 0:
            arm.phase = DONE
            self.pending = True
            return
        self.start_leg(a, leg, t)

    # ---- (1) task bookkeeping --------------------------------------------------
    def bookkeeping(self, t: int):
        for a, arm in enumerate(self.arms):
            if arm.phase == MOVE:
                self.near("arrival", t, arm.remaining(), ARRIVAL_TOL, arm.path.length)
                if arm.remaining() <= ARRIVAL_TOL:
                    arm.s = arm.path.length
                    arm.pos = arm.path.points[-1]
                    self.end_leg(a, t)
            if arm.phase == PAUSE and t >= arm.pause_end and self.may_begin(a, t):
                self.begin_next(a, t)
            if self.r.status != st.RUNNING:
                return
        if all(arm.phase == DONE for arm in self.arms):
            self.finish(st.OK, t)
        elif t >= self.p.max_ticks:
            self.finish(st.TIMEOUT, t)

    def may_begin(self, a: int, t: int) -> bool:
        """The coordination model's say at a pause end (docs/model.md §7; `model.oracle.may_begin`)."""
        arm = self.arms[a]
        if self.task.mode != PICK_AND_PLACE:
            return True
        # the drop ends on this tick (an arm waiting on afterwards has dropped already)
        dropped = arm.leg >= 0 and self.task.leg_kind(arm.leg) == KIND_TO_BOWL and t == arm.pause_end
        return self.model.oracle.may_begin(self, a, t, dropped)

    def end_leg(self, a: int, t: int):
        arm = self.arms[a]
        kind = self.task.leg_kind(arm.leg)
        if self.arms[1 - a].phase == WAIT:
            self.arms[1 - a].phase = MOVE  # the swapped leg ended: the arm that waited goes on (§6.11)
        if self.episode_arm == a:
            self.episode_arm = -1  # the slowed arm's leg ended: its episode ends
        if self.slow == a:
            self.slow, self.c_fast = -1, math.inf
        arm.estop = False
        if self.prox_arm == a:
            self.prox_arm = -1
        self.anchor(arm)
        self.pending = True  # trigger (b): it is stationary now
        if kind == KIND_TO_HOME:
            self.model.oracle.on_arrival_home(self, a)
            if self.model.ends_at_home:
                arm.phase = DONE
                return
            arm.phase, arm.pause_end = PAUSE, t  # a cycle ended: it waits at home for its next turn
            return
        if kind == KIND_TO_BOWL:
            arm.carrying = -1  # dropped
        if kind == KIND_SCRIPTED:
            step = arm.script_step
            last = step + 1 >= self.task.script_legs.shape[1] or self.task.script_legs[a, step + 1] < 0
            if last:
                arm.phase = DONE
                return
            pause = int(self.task.script_pauses[a, step])
        else:
            pause = self.p.pause_ticks
        arm.phase, arm.pause_end = PAUSE, t + pause
        # a zero pause ends in this same bookkeeping (the caller checks PAUSE next)

    # ---- (2) collision prediction (docs/model.md §5) ------------------------------------
    def future(self, arm: Arm, k: np.ndarray) -> np.ndarray:
        if not arm.moving:
            return np.broadcast_to(np.asarray(arm.pos), (len(k), 3))
        s = np.minimum(arm.s + k * self.s0, arm.path.length)
        return arm.path.at_many(s)

    def remaining_ticks(self, arm: Arm) -> int:
        return max(0, math.ceil((arm.remaining() - ARRIVAL_TOL) / self.s0))

    def collision_run(self, t: int):
        """First contiguous run [k_first, k_last] of future ticks within δc, or None."""
        a1, a2 = self.arms
        if a1.moving and a2.moving:
            h = min(self.remaining_ticks(a1), self.remaining_ticks(a2))
        else:
            h = self.remaining_ticks(a1 if a1.moving else a2)
        k = np.arange(h + 1, dtype=float)
        d = np.linalg.norm(self.future(a1, k) - self.future(a2, k), axis=1)
        dc = self.p.detection_range
        for v in d[np.abs(d - dc) <= NEAR * dc]:
            self.near("detection", t, float(v), dc, dc)
        for arm in (a1, a2):
            if arm.moving:
                q = (arm.remaining() - ARRIVAL_TOL) / self.s0
                if abs(q - round(q)) < 1e-3:
                    self.r.near_boundary.append((t, "horizon", q - round(q)))
        # skip the opening stretch of departing arms
        f = 0
        while f < h and d[f] <= dc:
            # float32 computes this growth to ~1e-11 m: log what is closer than that
            self.near("growth", t, float(d[f + 1] - d[f]), GROWTH_TOL, 2.5e-5)
            if not d[f + 1] - d[f] > GROWTH_TOL:
                break
            f += 1
        inside = np.nonzero(d[f:] <= dc)[0]
        if len(inside) == 0:
            return None
        k_first = f + int(inside[0])
        k_last = k_first
        while k_last < h and d[k_last + 1] <= dc:
            k_last += 1
        return k_first, k_last

    def choose_slow_arm(self) -> int:
        """The arm whose goal is nearest the other arm (docs/model.md §6); a lone mover is slowed."""
        a1, a2 = self.arms
        if a1.moving != a2.moving:
            return 0 if a1.moving else 1
        return 0 if math.dist(a1.goal(), a2.pos) <= math.dist(a2.goal(), a1.pos) else 1

    def run_slow_arm(self) -> int:
        """The arm a prediction that finds a run slows (docs/model.md §6.1): with hysteresis, in
        the re-check of a velocity reset (no arm slowed, the episode goes on) the arm the reset
        released, the episode's; else the goal-nearness choice."""
        recheck = self.slow < 0 and self.episode_arm >= 0
        if self.p.slow_hysteresis == "encounter" and recheck:
            return self.episode_arm
        return self.choose_slow_arm()

    def predict(self, t: int):
        self.pending = False
        for arm in self.arms:
            arm.estop = False  # a prediction supersedes any stop
            if arm.mode != FREE:
                self.anchor(arm)  # back to v0 from here (an arm already at v0 keeps its anchor)
        self.prox_arm = -1
        a1, a2 = self.arms
        run = self.collision_run(t) if (a1.moving or a2.moving) else None
        self.r.predictions += 1
        if run is not None:
            self.r.collisions_detected += 1
            both = a1.moving and a2.moving
            k_c = run[1] if (both and self.p.reset_point == "last") else run[0]
            slow = self.run_slow_arm()
            fast = 1 - slow
            other = self.arms[fast]
            if other.phase == DONE and not self.arms[slow].done_replanned:
                if self.replan_around_done(slow, fast, t):
                    return
                if self.r.status != st.RUNNING:
                    return
            elif other.phase == DONE:
                # this leg was already detoured around the DONE arm (at most once): a goal
                # within δc of it can only be reached through δc, so the detour is the
                # response and the arm goes on at v0 (the safety radius still applies)
                run = None
                self.r.collisions_detected -= 1
            elif other.phase == WAIT:
                # the other arm waits for this arm's swapped leg, which was planned around it
                # (§6.11): waiting for it would never end, so the arm goes on at v0 (likewise)
                run = None
                self.r.collisions_detected -= 1
        if run is not None:
            arm = self.arms[slow]
            mu = min(k_c * self.s0, arm.remaining())
            c_fast = min(other.s + k_c * self.s0, other.path.length) if other.moving else math.inf
            self.slow_down(slow, mu, c_fast, t)
            return
        if a1.moving and a2.moving and math.dist(a1.goal(), a2.goal()) <= self.p.detection_range:
            # common goal (thesis 3.6): slow the arm with the longer way to go (tie: arm 1)
            slow = 0 if a1.remaining() >= a2.remaining() else 1
            self.slow_down(slow, self.arms[slow].remaining(), math.inf, t)
            return
        self.slow, self.c_fast, self.episode_arm = -1, math.inf, -1
        self.temp_obstacle = None

    def slow_down(self, slow: int, mu: float, c_fast: float, t: int):
        self.anchor(self.arms[slow], ADJUSTED, mu)
        self.slow, self.c_fast = slow, c_fast
        self.r.adjustment_updates += 1
        if self.episode_arm != slow:
            self.r.velocity_adjustments += 1
            self.episode_arm = slow
        self.r.events.append((t, "slow", slow))

    # ---- host replanning (suspends the trial; its clock does not move) -------------
    def ask_host(self, req: ReplanRequest):
        self.n_replans += 1
        return None if self.replanner is None else self.replanner(req)

    def set_path(self, a: int, points: np.ndarray):
        arm = self.arms[a]
        arm.path, arm.s = Path(points), 0.0
        arm.pos = arm.path.at(0.0)
        self.anchor(arm)

    def replan_around_done(self, mover: int, done: int, t: int) -> bool:
        arm, other = self.arms[mover], self.arms[done]
        arm.done_replanned = True
        radius = self.p.detection_range + DONE_ARM_MARGIN
        if math.dist(arm.goal(), other.pos) < radius:
            radius = self.p.safety_radius
            if math.dist(arm.goal(), other.pos) <= radius:  # within r_s (≤)
                self.finish(st.PLANNING_FAILED, t)
                return False
        req = ReplanRequest("done_arm", mover, np.array(arm.pos), np.array(arm.goal()), np.array(other.pos),
                            "sphere", radius, self.p.deadlock_escape, self.n_replans, self.trial)
        path = self.ask_host(req)
        if path is None:
            self.finish(st.PLANNING_FAILED, t)
            return False
        self.set_path(mover, path)
        self.r.path_recalculations += 1
        self.r.events.append((t, "replan_done_arm", mover))
        self.predict(t)  # trigger (d), in the same tick
        return True

    # ---- one tick --------------------------------------------------------------
    def tick(self, t: int):
        p, arms = self.p, self.arms
        if not self.model.coordinates:
            self.move_uncoordinated(t)
            return
        if self.pending:
            self.predict(t)  # (2)
            if self.r.status != st.RUNNING:
                return
        # (3) emergency stop on the positions at the start of the tick
        sep = self.sep()
        for a, arm in enumerate(arms):
            arm.held = False
        if self.slow >= 0:
            self.near("safety", t, sep, p.safety_radius, p.safety_radius)
            if sep <= p.safety_radius:
                self.stop(self.slow, t)
        else:
            if self.prox_arm >= 0 and sep > p.detection_range:
                arms[self.prox_arm].estop = False
                self.prox_arm = -1
            if self.prox_arm < 0 and self.prev_sep > p.safety_radius and sep <= p.safety_radius:
                a = self.choose_slow_arm()
                if arms[a].moving:
                    self.prox_arm = a
                    self.stop(a, t)
        self.prev_sep = sep
        # (4) step lengths, then the fast-arm hold
        new_s = [arm.s for arm in arms]
        for a, arm in enumerate(arms):
            if arm.moving and not arm.estop:
                new_s[a] = min(arm.anchor_s + self.distance(arm, arm.x + 1), arm.path.length)
        for a, arm in enumerate(arms):
            other = arms[1 - a]
            if arm.moving and not arm.estop and other.estop:
                nxt = arm.path.at(new_s[a])
                d_next, d_now = math.dist(nxt, other.pos), math.dist(arm.pos, other.pos)
                self.near("hold", t, d_next, p.safety_radius, p.safety_radius)
                if d_next <= p.safety_radius and d_next < d_now:
                    arm.held = True
                    new_s[a] = arm.s
        # (5) move
        advanced = [False, False]
        for a, arm in enumerate(arms):
            if arm.moving and not arm.estop and not arm.held:
                arm.x += 1
                advanced[a] = new_s[a] > arm.s
                arm.s = new_s[a]
                arm.pos = arm.path.at(arm.s)
                if advanced[a]:
                    arm.estop_episode = False
        # (6) metrics
        if not self.measure(t):
            return
        # (7) velocity reset: the fast arm reached its collision point
        if self.slow >= 0 and math.isfinite(self.c_fast):
            fast = arms[1 - self.slow]
            # "reached" within the arrival tolerance: the fast arm lands on its collision
            # point exactly (s = anchor + k·S0), so a bare >= would be decided by rounding
            self.near("reset", t, fast.s, self.c_fast - ARRIVAL_TOL, fast.path.length)
            if advanced[1 - self.slow] and fast.s >= self.c_fast - ARRIVAL_TOL:
                arm = arms[self.slow]
                arm.estop = False
                self.anchor(arm)
                self.r.events.append((t, "reset", self.slow))
                self.slow, self.c_fast = -1, math.inf
                self.pending = True  # trigger (c)
        # (8) deadlock timer
        blocked = any(arms[a].estop and arms[1 - a].held for a in range(2))
        self.deadlock_ticks = self.deadlock_ticks + 1 if blocked else 0
        if self.deadlock_ticks >= p.deadlock_ticks:
            self.deadlock(t)

    def move_uncoordinated(self, t: int):
        """The baselines: no prediction, no slowing, no e-stop; move and measure."""
        for arm in self.arms:
            if arm.moving:
                arm.x += 1
                arm.s = min(arm.anchor_s + arm.x * self.s0, arm.path.length)
                arm.pos = arm.path.at(arm.s)
        self.measure(t)

    def measure(self, t: int) -> bool:
        """(6) collision onsets and the separation minimum; False on a NaN."""
        p, arms = self.p, self.arms
        sep = self.sep()
        if not math.isfinite(sep):
            self.finish(st.NUMERICAL_ERROR, t + 1)
            return False
        self.r.min_separation_m = min(self.r.min_separation_m, sep)
        self.near("collision", t, sep, p.collision_distance, p.collision_distance)
        colliding = sep < p.collision_distance
        if colliding and not self.in_collision:
            self.r.collisions_arm_arm += 1
        self.in_collision = colliding
        for a, arm in enumerate(arms):
            inside = bool(self.env_inside(arm.pos))
            if inside and not self.in_env[a]:
                self.r.collisions_arm_env += 1
            self.in_env[a] = inside
        return True

    def env_inside(self, pos) -> bool:
        return False

    def distance(self, arm: Arm, x: int) -> float:
        if arm.mode == FREE:
            return x * self.s0
        return adjusted_distance(self.p.velocity_function, x, arm.mu, self.p)

    def stop(self, a: int, t: int):
        arm = self.arms[a]
        if not arm.estop and not arm.estop_episode:
            self.r.emergency_stops += 1
            self.r.events.append((t, "estop", a))
        arm.estop = True
        arm.estop_episode = True

    def deadlock(self, t: int):
        self.deadlock_ticks = 0
        p, arms = self.p, self.arms
        stopped = 0 if arms[0].estop else 1
        if self.episode_arm >= 0:
            self.r.velocity_adjustments -= 1  # episodes ending in a deadlock are not counted (thesis 4.1.1)
            self.episode_arm = -1
        self.r.events.append((t, "deadlock", stopped))
        mover, goal = self.resolve(stopped, t)
        center = np.array(arms[1 - mover].pos)  # the volume is always at the other arm
        self.temp_obstacle = (center, p.deadlock_shape, p.deadlock_box)
        req = ReplanRequest("deadlock", mover, np.array(arms[mover].pos), np.array(goal), center,
                            p.deadlock_shape, p.deadlock_box, p.deadlock_escape, self.n_replans, self.trial)
        path = self.ask_host(req)
        if path is None:
            self.r.unresolved_deadlocks = 1
            self.finish(st.UNRESOLVED_DEADLOCK, t + 1)
            return
        self.set_path(mover, path)
        self.r.path_recalculations += 1
        self.pending = True  # trigger (d)

    def in_volume(self, point, center, t: int) -> bool:
        """Strictly inside the temporary volume at `center` (the planner's test)."""
        p = self.p
        if p.deadlock_shape == "sphere":
            size = math.dist(point, center)
        else:
            size = max(abs(a - b) for a, b in zip(point, center))
        self.near("volume", t, size, p.deadlock_box, p.deadlock_box)
        return size < p.deadlock_box

    def resolve(self, stopped: int, t: int):
        """docs/model.md §6.11 `deadlock_resolution`: the arm a deadlock replans, and its goal."""
        p, arms, held = self.p, self.arms, 1 - stopped
        goal = arms[held].goal()
        if p.deadlock_resolution == "thesis" or not self.in_volume(goal, arms[stopped].pos, t):
            return held, goal  # the held arm goes around the stopped one
        if p.deadlock_resolution in ("defer", "defer_swap"):
            new_goal = self.defer(held, stopped, t)
            if new_goal is not None:
                return held, new_goal
            if p.deadlock_resolution == "defer":
                return held, goal
        # swap (and defer_swap where nothing was deferred): the stopped arm goes around the held one, which waits
        self.r.events.append((t, "swap", stopped))
        arms[held].phase = WAIT
        return stopped, arms[stopped].goal()

    def defer(self, held: int, stopped: int, t: int):
        """docs/model.md §6.11 `defer`: the held arm, on its way to an object, takes the nearest other
        one outside the volume at the stopped arm; its goal, or None where nothing is deferred."""
        arm, task = self.arms[held], self.task
        if task.mode != PICK_AND_PLACE or task.leg_kind(arm.leg) != KIND_TO_OBJECT:
            return None
        n, center = len(task.objects), self.arms[stopped].pos
        best = self.nearest_object(held, t, excluded=lambda j: self.in_volume(tuple(task.objects[j]), center, t))
        if best < 0:
            return None
        self.r.events.append((t, "defer", held, arm.carrying, best))
        self.claimed[arm.carrying], self.claimed[best] = False, True
        from_home = arm.leg < 2 * n
        arm.carrying = best
        arm.leg = leg_home_to_object(held, best, n) if from_home else leg_bowl_to_object(best, n)
        return tuple(float(c) for c in task.objects[best])

    def run(self) -> OracleResult:
        trace = []
        self.env_inside = self._make_env_test()
        t = 0
        self.r.min_separation_m = self.sep()
        for a, arm in enumerate(self.arms):
            arm.pause_end = int(self.task.initial_pause[a]) if self.task.mode != PICK_AND_PLACE else 0
        while True:
            self.bookkeeping(t)  # (1)
            if self.r.status != st.RUNNING:
                break
            if self.want_trace:
                trace.append([self.arms[0].pos, self.arms[1].pos])
            self.tick(t)
            if self.r.status != st.RUNNING:
                break
            t += 1
        if self.want_trace:
            self.r.trace = np.asarray(trace)
        return self.r

    def _make_env_test(self):
        """A plain-Python 'tool tip strictly inside a static obstacle' test."""
        from .scene import Box

        boxes = [(o.center, o.half_extents) for o in self.task.obstacles if isinstance(o, Box)]
        spheres = [(o.center, o.radius) for o in self.task.obstacles if not isinstance(o, Box)]

        def inside(pos):
            for c, h in boxes:
                if abs(pos[0] - c[0]) < h[0] and abs(pos[1] - c[1]) < h[1] and abs(pos[2] - c[2]) < h[2]:
                    return True
            return any(math.dist(pos, c) < r for c, r in spheres)

        return inside


def simulate_trial(task: TrialTask, p: Params, replanner: Optional[Replanner] = None, trace: bool = False,
                   trial: int = 0, model: str = "vo") -> OracleResult:
    return Oracle(task, p, replanner, trace, trial, model).run()
