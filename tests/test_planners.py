"""Tests of planners/ against the real OMPL (docs/model.md §4, §6).

Hand-built geometries: a wall that blocks the straight segment, a goal sealed
in a shell of boxes, a deadlock volume the start sits inside. Every path is
checked independently with the exact `segment_free` test.
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import hypothesis
import hypothesis.strategies as hst
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # allow a bare `pytest` as well as `python -m pytest`
    sys.path.insert(0, str(ROOT))

import planners  # noqa: E402
from bivo_jax.scene import Box, Sphere  # noqa: E402
from planners import (  # noqa: E402
    PlanCache,
    PlannerSettings,
    plan_around_sphere,
    plan_batch,
    plan_escape,
    plan_leg,
    plan_path,
    segment_free,
)
from planners import ompl_backend  # noqa: E402

LO = (-0.25, -0.30, -0.02)
HI = (0.25, 0.30, 0.40)
TABLE = Box(center=(0.0, 0.0, 0.0), half_extents=(0.199, 0.278, 0.015))
# A thin wall across the straight segment START -> GOAL (x = 0, |y| < 0.2, z < 0.22).
WALL = Box(center=(0.0, 0.0, 0.10), half_extents=(0.005, 0.20, 0.12))
START = (-0.10, 0.0, 0.05)
GOAL = (0.10, 0.0, 0.05)
FAST = PlannerSettings(max_iterations=1500)


def assert_valid_path(res, start, goal, obstacles):
    """ok, exact endpoints, every vertex inside the bounds, every segment free."""
    assert res.status == "ok", res.message
    path = res.path
    assert path.dtype == np.float64 and path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2
    assert np.array_equal(path[0], np.asarray(start, dtype=float))
    assert np.array_equal(path[-1], np.asarray(goal, dtype=float))
    assert np.all(path > np.asarray(LO)) and np.all(path < np.asarray(HI))
    for a, b in zip(path[:-1], path[1:]):
        assert segment_free(a, b, obstacles), (a, b)


def digest(path: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(path).tobytes()).hexdigest()


@pytest.fixture
def no_ompl(monkeypatch):
    """Make any OMPL call fail the test."""

    def boom(*args, **kwargs):
        raise AssertionError("OMPL was called")

    monkeypatch.setattr(ompl_backend, "plan_path", boom)


# ---- exact geometry ---------------------------------------------------------------


def test_segment_free_is_exact_for_boxes_and_spheres():
    box = Box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1))
    assert not segment_free((-1, 0, 0), (1, 0, 0), [box])  # through the middle
    assert segment_free((-1, 0.1, 0), (1, 0.1, 0), [box])  # slides along a face: touching is free
    assert not segment_free((-1, 0.0999, 0), (1, 0.0999, 0), [box])  # 0.1 mm inside
    assert segment_free((-1, 0, 0), (-0.1, 0, 0), [box])  # ends on the face
    assert not segment_free((0.05, 0.05, 0.05), (0.06, 0.06, 0.06), [box])  # entirely inside
    # Cuts a corner for 1.4 mm of its length: a 5 mm sampled check could miss it.
    assert not segment_free((0.149, 0.05, 0.0), (0.05, 0.149, 0.0), [box])
    assert segment_free((0.151, 0.05, 0.0), (0.05, 0.151, 0.0), [box])
    ball = Sphere((0.0, 0.0, 0.0), 0.1)
    assert segment_free((-1, 0.1, 0), (1, 0.1, 0), [ball])  # tangent
    assert not segment_free((-1, 0.0999, 0), (1, 0.0999, 0), [ball])
    assert segment_free((0.2, 0, 0), (1, 0, 0), [ball])  # pointing away, closest point = endpoint


def test_bounding_box_reject_changes_no_segment_answer():
    """`segment_free_packed` skips a box when the segment's bounding box misses it (the
    OMPL motion validator's hot path). On 60 000 segments whose coordinates are often a
    face's value exactly or one ulp beside it, it answers exactly as the slab and
    closest-point tests alone do."""
    from planners.geometry import _segment_hits_box, _segment_hits_sphere, pack_obstacles, segment_free_packed

    packed = pack_obstacles([TABLE, WALL, Box((0.05, -0.1, 0.2), (0.03, 0.03, 0.03)), Sphere((-0.1, 0.1, 0.1), 0.04)])
    faces = [sorted({b[i] for b in packed.boxes} | {b[i + 3] for b in packed.boxes}) for i in range(3)]
    rng = np.random.default_rng(7)

    def coordinate(axis):
        pick = rng.integers(4)
        if pick == 0:
            return float(rng.uniform(LO[axis], HI[axis]))
        v = float(rng.choice(faces[axis]))
        return v if pick == 1 else float(np.nextafter(v, np.inf if pick == 2 else -np.inf))

    outcomes = {True: 0, False: 0}
    for _ in range(60_000):
        a = tuple(coordinate(i) for i in range(3))
        b = tuple(coordinate(i) if rng.random() < 0.5 else a[i] + float(rng.normal(0, 0.05)) for i in range(3))
        d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        want = not any(_segment_hits_box(a, d, box) for box in packed.boxes) and not any(
            _segment_hits_sphere(a, d, sp) for sp in packed.spheres)
        assert segment_free_packed(a, b, packed) == want, (a, b)
        outcomes[want] += 1
    assert min(outcomes.values()) > 10_000  # both answers are common


def _scalar_code(a, b, packed, low, high, force):
    """The straight-shortcut decision of one leg from the scalar tests (the OMPL callbacks')."""
    from planners.geometry import point_in_bounds, point_in_obstacles, segment_free_packed
    from planners.legs import INVALID_GOAL, INVALID_START, NEEDS_OMPL, STRAIGHT

    if not point_in_bounds(*a, low, high) or point_in_obstacles(*a, packed):
        return INVALID_START
    if not point_in_bounds(*b, low, high) or point_in_obstacles(*b, packed):
        return INVALID_GOAL
    return STRAIGHT if (not force or a == b) and segment_free_packed(a, b, packed) else NEEDS_OMPL


@hypothesis.settings(max_examples=100, deadline=None)
@hypothesis.given(hst.data())
def test_quick_codes_decide_every_leg_as_the_scalar_tests_do(data):
    """`quick_codes` (all legs of a batch at once, NumPy) gives every leg the decision that
    the scalar point and segment tests give it, on random legs around boxes and spheres
    whose coordinates are often a (grown) face, a bound, a sphere's extreme point, one ulp
    beside one, or the other endpoint's: invalid start / invalid goal / straight / OMPL."""
    from planners.geometry import pack_obstacles
    from planners.legs import quick_codes

    unit = hst.floats(0.0, 1.0)
    obstacles = [Box((data.draw(hst.floats(-0.2, 0.2)), data.draw(hst.floats(-0.25, 0.25)), data.draw(unit) * 0.3),
                     tuple(data.draw(hst.floats(0.0, 0.1)) for _ in range(3)))
                 for _ in range(data.draw(hst.integers(0, 3)))]
    obstacles += [Sphere((data.draw(hst.floats(-0.2, 0.2)), data.draw(hst.floats(-0.25, 0.25)), data.draw(unit) * 0.3),
                         data.draw(hst.floats(0.0, 0.1))) for _ in range(data.draw(hst.integers(0, 2)))]
    settings = PlannerSettings(clearance=data.draw(hst.sampled_from([0.0, 0.0, 0.004, 0.01])),
                               force_planner=data.draw(hst.booleans()))
    packed = pack_obstacles(obstacles, settings.clearance)
    special = [sorted({LO[i], HI[i]} | {bx[i] for bx in packed.boxes} | {bx[i + 3] for bx in packed.boxes}
                      | {sp[i] + k * sp[3] for sp in packed.spheres for k in (-1, 0, 1)}) for i in range(3)]

    rng = np.random.default_rng(data.draw(hst.integers(0, 2**32 - 1)))

    def coordinates(n, other=None):
        """(n, 3): uniform, a special value, one ulp above or below one, or `other`'s."""
        out = rng.uniform(np.subtract(LO, 0.02), np.add(HI, 0.02), (n, 3))
        pick = rng.integers(5 if other is None else 6, size=(n, 3))
        for i in range(3):
            v = np.asarray(special[i])[rng.integers(len(special[i]), size=n)]
            v = np.where(pick[:, i] == 2, np.nextafter(v, np.inf), np.where(pick[:, i] == 3, np.nextafter(v, -np.inf), v))
            out[:, i] = np.where((pick[:, i] >= 1) & (pick[:, i] <= 3), v, out[:, i])
            if other is not None:
                out[:, i] = np.where(pick[:, i] == 5, other[:, i], out[:, i])
        return out

    a = coordinates(300)
    b = coordinates(300, a)
    starts, goals = [tuple(p) for p in a.tolist()], [tuple(p) for p in b.tolist()]
    codes = quick_codes(a, b, obstacles, LO, HI, settings)
    want = [_scalar_code(a, b, packed, LO, HI, settings.force_planner) for a, b in zip(starts, goals)]
    assert codes.tolist() == want


def test_quick_codes_on_faces_and_spheres_by_hand():
    from planners.legs import INVALID_GOAL, INVALID_START, NEEDS_OMPL, STRAIGHT, quick_codes

    box, ball = Box((0.0, 0.0, 0.1), (0.05, 0.05, 0.05)), Sphere((0.1, 0.1, 0.1), 0.03)
    legs = {
        ((-0.1, 0.05, 0.1), (0.1, 0.05, 0.1)): STRAIGHT,  # slides along a face
        ((-0.1, 0.0499, 0.1), (0.1, 0.0499, 0.1)): NEEDS_OMPL,  # 0.1 mm inside
        ((-0.05, 0.0, 0.1), (-0.2, 0.0, 0.1)): STRAIGHT,  # starts on a face, leaves
        ((0.0, 0.0, 0.1), (0.2, 0.2, 0.2)): INVALID_START,
        ((0.2, 0.2, 0.2), (0.1, 0.1, 0.1)): INVALID_GOAL,  # the ball's centre
        ((0.0, 0.13, 0.1), (0.2, 0.13, 0.1)): STRAIGHT,  # tangent to the ball
        ((0.0, 0.1299, 0.1), (0.2, 0.1299, 0.1)): NEEDS_OMPL,
        ((0.2, 0.2, 0.2), (0.2, 0.2, 0.2)): STRAIGHT,  # start == goal
        ((0.2, 0.2, 0.5), (0.2, 0.2, 0.2)): INVALID_START,  # above the bounds
        ((0.2, 0.2, 0.2), (0.25, 0.2, 0.2)): INVALID_GOAL,  # on the bounds: outside
    }
    codes = quick_codes([a for a, _ in legs], [b for _, b in legs], [box, ball], LO, HI, PlannerSettings())
    assert codes.tolist() == list(legs.values())
    forced = quick_codes([a for a, _ in legs], [b for _, b in legs], [box, ball], LO, HI,
                         PlannerSettings(force_planner=True))
    assert forced.tolist() == [NEEDS_OMPL if c == STRAIGHT and a != b else c for (a, b), c in legs.items()]


# ---- legs -------------------------------------------------------------------------


def test_free_straight_segment_is_used_without_ompl(no_ompl):
    start, goal = (-0.10, 0.10, 0.20), (0.05, -0.12, 0.033)
    res = plan_leg(start, goal, [TABLE], LO, HI)
    assert res.ok and res.planner == "straight" and res.iterations == 0
    assert np.array_equal(res.path, np.array([start, goal]))


def test_wall_forces_rrtstar_and_path_is_collision_free():
    obstacles = [TABLE, WALL]
    assert not segment_free(START, GOAL, obstacles)
    res = plan_leg(START, GOAL, obstacles, LO, HI, PlannerSettings(), seed=3)
    assert res.planner == "RRTstar" and res.iterations > 0
    assert_valid_path(res, START, GOAL, obstacles)
    assert len(res.path) >= 3  # a detour, not the straight line
    # Over the wall (z = 0.22) is the shortest way: 2 * hypot(0.1, 0.17) = 0.394 m.
    assert 0.39 < res.length < 0.60
    assert res.length > np.linalg.norm(np.subtract(GOAL, START))


def test_force_planner_uses_ompl_even_when_straight_is_free():
    start, goal = (-0.10, 0.10, 0.20), (0.10, -0.10, 0.20)
    res = plan_leg(start, goal, [TABLE], LO, HI, PlannerSettings(force_planner=True), seed=1)
    assert res.planner == "RRTstar" and res.iterations > 0
    assert_valid_path(res, start, goal, [TABLE])
    # The cost threshold (1.05 x straight) ends the search well before the budget.
    assert res.iterations < PlannerSettings().max_iterations
    assert res.length <= 1.05 * np.linalg.norm(np.subtract(goal, start)) + 1e-12


def test_same_seed_same_path_and_other_seed_other_path():
    a = plan_path(START, GOAL, [WALL], LO, HI, FAST, seed=11)
    b = plan_path(START, GOAL, [WALL], LO, HI, FAST, seed=12)  # RNG state in between
    c = plan_path(START, GOAL, [WALL], LO, HI, FAST, seed=11)
    assert a.ok and b.ok and c.ok
    assert digest(a.path) == digest(c.path)
    assert digest(a.path) != digest(b.path)


def test_rewiring_picks_rrtstars_neighbourhood_and_other_planners_ignore_it():
    """"radius" (the default, the thesis' Near(T, q_new, |V|)) and "k_nearest" (OMPL's) are two
    RRT* variants: same seed, both valid, different trees; RRTConnect has no rewiring."""
    obstacles = [TABLE, WALL]
    k_nearest = plan_path(START, GOAL, obstacles, LO, HI, FAST.replace(rewiring="k_nearest"), seed=5)
    radius = plan_path(START, GOAL, obstacles, LO, HI, FAST, seed=5)
    assert PlannerSettings().rewiring == "radius"
    for res in (radius, k_nearest):
        assert_valid_path(res, START, GOAL, obstacles)
    assert digest(radius.path) != digest(k_nearest.path)
    again = plan_path(START, GOAL, obstacles, LO, HI, FAST.replace(rewiring="radius"), seed=5)
    assert digest(again.path) == digest(radius.path)
    connect = PlannerSettings(planner="RRTConnect", max_iterations=1500)
    a = plan_path(START, GOAL, obstacles, LO, HI, connect, seed=5)
    b = plan_path(START, GOAL, obstacles, LO, HI, connect.replace(rewiring="k_nearest"), seed=5)
    assert a.ok and digest(a.path) == digest(b.path)


def test_parent_choice_without_delayed_checks_grows_the_same_tree(monkeypatch):
    """`ompl_backend.DELAY_CC` (OMPL's setDelayCC) changes which motions RRT* checks,
    never the cheapest valid parent it picks: the same paths with it on and off, for both
    neighbourhoods, while the number of motion checks (`PlanResult.motion_checks`) differs
    (so the setting reaches OMPL)."""
    obstacles = [TABLE, WALL]
    assert ompl_backend.DELAY_CC is False
    for rewiring in ("k_nearest", "radius"):
        settings = FAST.replace(rewiring=rewiring)
        for seed in (3, 4, 5):
            found = {}
            for delay in (False, True):
                monkeypatch.setattr(ompl_backend, "DELAY_CC", delay)
                res = plan_path(START, GOAL, obstacles, LO, HI, settings, seed=seed)
                assert_valid_path(res, START, GOAL, obstacles)
                assert res.motion_checks > 0
                found[delay] = (digest(res.path), res.iterations, res.motion_checks)
            assert found[False][:2] == found[True][:2], (rewiring, seed, found)
            assert found[False][2] != found[True][2], (rewiring, seed, found)


def test_same_seed_same_path_in_a_fresh_process():
    here = plan_path(START, GOAL, [WALL], LO, HI, FAST, seed=11)
    script = textwrap.dedent(
        f"""
        import hashlib, numpy as np
        from bivo_jax.scene import Box
        from planners import plan_path, PlannerSettings
        r = plan_path({START}, {GOAL}, [Box({WALL.center}, {WALL.half_extents})], {LO}, {HI},
                      PlannerSettings(max_iterations={FAST.max_iterations}), seed=11)
        print(r.status, hashlib.sha256(np.ascontiguousarray(r.path).tobytes()).hexdigest())
        """
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.split() == ["ok", digest(here.path)]


def test_invalid_endpoints_are_statuses_not_exceptions():
    inside_table = (0.0, 0.0, 0.0)
    res = plan_leg(START, inside_table, [TABLE], LO, HI, PlannerSettings(force_planner=True))
    assert res.status == "invalid_goal" and res.path.shape == (0, 3)
    res = plan_path(inside_table, START, [TABLE], LO, HI)
    assert res.status == "invalid_start" and not res.ok
    res = plan_leg(START, (0.0, 0.0, 0.5), [TABLE], LO, HI)  # above the bounds
    assert res.status == "invalid_goal"


def test_enclosed_goal_is_no_path_within_the_budget():
    center, r, t = np.array([0.10, 0.10, 0.20]), 0.05, 0.01
    shell = []
    for axis in range(3):
        for side in (-1, 1):
            c = center.copy()
            c[axis] += side * r
            h = [r + t] * 3
            h[axis] = t
            shell.append(Box(tuple(c), tuple(h)))
    settings = PlannerSettings(max_iterations=1000, max_wall_s=30.0)
    res = plan_leg((-0.10, -0.10, 0.20), tuple(center), shell, LO, HI, settings, seed=2)
    assert res.status == "no_path" and res.path.shape == (0, 3)
    assert res.iterations == settings.max_iterations  # ended on the count, not the clock
    assert res.wall_s < 10.0


def test_wall_time_safety_net_is_a_failure_and_is_not_cached(tmp_path):
    cache = PlanCache(tmp_path)
    settings = PlannerSettings(max_wall_s=1e-9)
    res = plan_leg(START, GOAL, [WALL], LO, HI, settings, seed=1, cache=cache)
    assert res.status == "timeout" and res.path.shape == (0, 3)
    assert cache.writes == 0 and not any(tmp_path.rglob("*.npz"))


def test_unknown_planner_name_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="NoSuchPlanner.*RRTstar"):
        PlannerSettings(planner="NoSuchPlanner")
    with pytest.raises(ValueError, match="PRMstar.*not supported"):
        PlannerSettings(planner="PRMstar")


@pytest.mark.parametrize(
    "field, value",
    [("cost_factor", 0.5), ("max_iterations", 0), ("max_wall_s", -1.0), ("range", 0.0),
     ("clearance", -0.01), ("max_waypoints", 1), ("force_planner", "yes"), ("rewiring", "nearest")],
)
def test_settings_validation_names_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"^{field} = {value!r}"):
        PlannerSettings(**{field: value})


@pytest.mark.parametrize("name", ["RRTConnect", "BITstar", "InformedRRTstar"])
def test_other_planners_by_name(name):
    obstacles = [TABLE, WALL]
    res = plan_leg(START, GOAL, obstacles, LO, HI, PlannerSettings(planner=name, max_iterations=1500), seed=4)
    assert res.planner == name
    assert_valid_path(res, START, GOAL, obstacles)


def test_long_paths_are_simplified_or_rejected():
    obstacles = [TABLE, WALL]
    settings = PlannerSettings(planner="RRTConnect", range=0.01, max_waypoints=200)
    raw = plan_leg(START, GOAL, obstacles, LO, HI, settings, seed=5)
    assert_valid_path(raw, START, GOAL, obstacles)
    assert len(raw.path) > 20  # 1 cm steps over a > 0.4 m detour
    simplified = plan_leg(START, GOAL, obstacles, LO, HI, settings.replace(max_waypoints=8), seed=5)
    assert_valid_path(simplified, START, GOAL, obstacles)
    assert len(simplified.path) <= 8
    res = plan_leg(START, GOAL, obstacles, LO, HI, settings.replace(max_waypoints=2), seed=5)
    assert res.status == "too_many_waypoints"


# ---- deadlock escape --------------------------------------------------------------

AVOID = (0.0, 0.0, 0.20)  # the stopped arm
B = 0.06


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_retreat_leaves_the_volume_5mm_beyond_the_exit_and_reaches_the_goal(shape):
    start = (0.02, 0.01, 0.20)  # fast arm, inside the volume
    goal = (0.18, 0.10, 0.20)
    # A static wall between the retreat point and the goal, so OMPL must plan.
    blocker = Box((0.12, 0.06, 0.20), (0.005, 0.08, 0.08))
    volume = Box(AVOID, (B, B, B)) if shape == "box" else Sphere(AVOID, B)
    assert volume.contains(np.array(start))
    res = plan_escape(start, goal, AVOID, shape, B, "retreat", [TABLE, blocker], LO, HI, FAST, seed=9)
    assert res.ok, res.message
    assert res.tries >= 1 and res.planner == "RRTstar"
    path = res.path
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    # The retreat is straight away from the stopped arm...
    d = np.subtract(start, AVOID) / np.linalg.norm(np.subtract(start, AVOID))
    step = path[1] - path[0]
    assert np.allclose(step / np.linalg.norm(step), d, atol=1e-12)
    # ...to 5 mm beyond where that ray leaves the volume.
    exit_point = path[1] - 0.005 * d
    if shape == "box":
        assert np.max(np.abs(exit_point - AVOID)) == pytest.approx(B, abs=1e-12)
    else:
        assert np.linalg.norm(exit_point - AVOID) == pytest.approx(B, abs=1e-12)
    assert not volume.contains(path[1])
    assert segment_free(path[0], path[1], [TABLE, blocker])
    # After the retreat the path avoids the static obstacles and the volume.
    for a, b in zip(path[1:-1], path[2:]):
        assert segment_free(a, b, [TABLE, blocker, volume])


def test_retreat_from_the_centre_goes_up():
    res = plan_escape(AVOID, (0.15, 0.0, 0.30), AVOID, "box", B, "retreat", [TABLE], LO, HI, seed=1)
    assert res.ok
    assert np.allclose(res.path[1], np.add(AVOID, (0.0, 0.0, B + 0.005)), atol=1e-12)


def test_escape_none_from_inside_the_volume_fails():
    res = plan_escape((0.02, 0.01, 0.20), (0.18, 0.10, 0.20), AVOID, "box", B, "none", [TABLE], LO, HI, seed=1)
    assert res.status == "invalid_start" and res.path.shape == (0, 3)


def test_goal_inside_the_volume_is_goal_in_volume():
    res = plan_escape((0.02, 0.01, 0.20), (-0.03, 0.0, 0.22), AVOID, "sphere", B, "retreat", [TABLE], LO, HI)
    assert res.status == "goal_in_volume" and res.tries == 0


def test_retreat_into_a_static_obstacle_is_retreat_blocked(no_ompl):
    behind = Box((0.05, 0.0, 0.20), (0.005, 0.05, 0.05))  # across the retreat ray (+x)
    res = plan_escape((0.03, 0.0, 0.20), (0.0, 0.0, 0.35), AVOID, "box", B, "retreat", [behind], LO, HI)
    assert res.status == "retreat_blocked"


# An arm held just above the table beside a stopped arm above it (the default scene's bowl,
# the shape of the deadlocks `retreat` leaves unresolved: docs/model.md §6.11): straight away
# from the stopped arm heads into the table; `retreat_up` drops that downward component.
LOW_START, HIGH_AVOID, BOWL = (-0.007, -0.008, 0.043), (-0.026, -0.024, 0.059), (-0.1, 0.0, 0.08)


def test_retreat_towards_the_table_is_blocked_and_retreat_up_levels_it():
    blocked = plan_escape(LOW_START, BOWL, HIGH_AVOID, "box", B, "retreat", [TABLE], LO, HI, FAST, seed=3)
    assert blocked.status == "retreat_blocked"
    res = plan_escape(LOW_START, BOWL, HIGH_AVOID, "box", B, "retreat_up", [TABLE], LO, HI, FAST, seed=3)
    assert res.ok, res.message
    # by hand: away = (0.019, 0.016, -0.016) -> level (0.019, 0.016, 0) / 0.02484; the ray
    # leaves the box through x = -0.026 + 0.06 (t = 0.041 / 0.7649 = 0.0536 m; y's face is
    # 0.0683 m away), and the retreat point lies 5 mm beyond, at the start's height
    d = np.array([0.019, 0.016, 0.0]) / math.hypot(0.019, 0.016)
    t = (HIGH_AVOID[0] + B - LOW_START[0]) / d[0]
    np.testing.assert_allclose(res.path[1], np.add(LOW_START, (t + 0.005) * d), atol=1e-12)
    assert res.path[1][2] == LOW_START[2] and res.path[1][0] == pytest.approx(HIGH_AVOID[0] + B + 0.005 * d[0])
    assert np.array_equal(res.path[0], LOW_START) and np.array_equal(res.path[-1], BOWL)
    for a, b in zip(res.path[1:-1], res.path[2:]):
        assert segment_free(a, b, [TABLE, Box(HIGH_AVOID, (B, B, B))])


@pytest.mark.parametrize("start", [(0.03, 0.0, 0.25), (0.0, 0.0, 0.20)])
def test_retreat_up_is_retreat_where_away_is_not_downward(start):
    """Away from the stopped arm and upward (or level), or from its centre (straight up), the
    two escapes make the same retreat."""
    goal = (0.15, 0.0, 0.30)
    a = plan_escape(start, goal, AVOID, "box", B, "retreat", [TABLE], LO, HI, FAST, seed=1)
    b = plan_escape(start, goal, AVOID, "box", B, "retreat_up", [TABLE], LO, HI, FAST, seed=1)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.path, b.path)


def test_plan_around_done_arm_sphere():
    done_arm = (0.0, 0.0, 0.15)
    radius = 0.055  # δc + 5 mm
    start, goal = (-0.12, 0.0, 0.15), (0.12, 0.0, 0.15)
    res = plan_around_sphere(start, goal, done_arm, radius, [TABLE], LO, HI, FAST, seed=2)
    assert res.tries == 1 and res.planner == "RRTstar"
    assert_valid_path(res, start, goal, [TABLE, Sphere(done_arm, radius)])


# ---- cache and batches ------------------------------------------------------------


def test_cache_second_call_is_a_bit_identical_hit(tmp_path, monkeypatch):
    cache = PlanCache(tmp_path)
    first = plan_leg(START, GOAL, [WALL], LO, HI, FAST, seed=6, cache=cache)
    assert first.ok and not first.cache_hit and cache.writes == 1

    def boom(*args, **kwargs):
        raise AssertionError("OMPL was called on a cache hit")

    monkeypatch.setattr(ompl_backend, "plan_path", boom)
    second = plan_leg(START, GOAL, [WALL], LO, HI, FAST.replace(max_wall_s=99.0), seed=6, cache=PlanCache(tmp_path))
    assert second.cache_hit and second.status == "ok"
    assert second.path.tobytes() == first.path.tobytes()
    assert (second.iterations, second.motion_checks) == (first.iterations, first.motion_checks)
    # A different seed is a different key: a miss, so OMPL would be called.
    with pytest.raises(AssertionError, match="cache hit"):
        plan_leg(START, GOAL, [WALL], LO, HI, FAST, seed=7, cache=cache)


def test_cache_key_covers_inputs_but_not_wall_time_or_obstacle_order():
    key = PlanCache.key
    base = key(START, GOAL, [TABLE, WALL], LO, HI, FAST, 1)
    assert key(START, GOAL, [WALL, TABLE], LO, HI, FAST, 1) == base
    assert key(START, GOAL, [TABLE, WALL], LO, HI, FAST.replace(max_wall_s=1.0), 1) == base
    assert key(START, GOAL, [TABLE, WALL], LO, HI, FAST, 2) != base
    assert key(START, GOAL, [TABLE, WALL], LO, HI, FAST.replace(planner="BITstar"), 1) != base
    assert key(START, GOAL, [TABLE, WALL], LO, HI, FAST.replace(clearance=0.001), 1) != base
    assert key(START, GOAL, [TABLE, WALL], LO, HI, FAST.replace(rewiring="k_nearest"), 1) != base
    assert key(START, np.nextafter(GOAL, 1.0), [TABLE, WALL], LO, HI, FAST, 1) != base
    assert key(START, GOAL, [TABLE], LO, HI, FAST, 1) != base


def test_failures_are_cached(tmp_path, monkeypatch):
    cache = PlanCache(tmp_path)
    starved = PlannerSettings(max_iterations=50, range=0.001)  # 5 cm of tree: cannot get round the wall
    first = plan_leg(START, GOAL, [WALL], LO, HI, starved, seed=1, cache=cache)
    assert first.status == "no_path" and cache.writes == 1
    monkeypatch.setattr(ompl_backend, "plan_path", lambda *a, **k: pytest.fail("OMPL called"))
    again = plan_leg(START, GOAL, [WALL], LO, HI, starved, seed=1, cache=cache)
    assert again.status == "no_path" and again.cache_hit


def test_plan_batch_is_independent_of_worker_count(tmp_path):
    obstacles = [TABLE, WALL]
    requests = [
        (START, GOAL, obstacles, (LO, HI), 1),
        ((-0.1, 0.1, 0.2), (-0.05, -0.1, 0.1), obstacles, (LO, HI), 2),  # straight: no OMPL
        (START, GOAL, obstacles, (LO, HI), 2),
        ((-0.1, 0.05, 0.1), (0.1, -0.05, 0.1), obstacles, (LO, HI), 3),
        (START, GOAL, obstacles, (LO, HI), 1),  # duplicate of the first
        (START, (0.0, 0.0, 0.0), obstacles, (LO, HI), 4),  # goal inside the table
    ]
    one = plan_batch(requests, FAST, workers=1, progress=False)
    two = plan_batch(requests, FAST, workers=2, progress=False)
    assert [r.status for r in one] == ["ok", "ok", "ok", "ok", "ok", "invalid_goal"]
    assert one[1].planner == "straight" and one[0].planner == "RRTstar"
    assert all(a.same_answer(b) for a, b in zip(one, two))
    assert one[0].same_answer(one[4]) and not one[0].same_answer(one[2])
    for r, req in zip(one[:5], requests[:5]):
        assert_valid_path(r, req[0], req[1], obstacles)
    # The same batch again through a cache: every OMPL answer is a hit.
    cache = PlanCache(tmp_path)
    plan_batch(requests, FAST, workers=1, cache=cache, progress=False)
    again = plan_batch(requests, FAST, workers=1, cache=cache, progress=False)
    assert cache.writes == 3 and [r.cache_hit for r in again] == [True, False, True, True, True, False]
    assert all(a.same_answer(b) for a, b in zip(one, again))


# Run in a worker of the pool: the top-level names of the modules it has imported.
LOADED_PACKAGES = "sorted({m.split('.')[0] for m in __import__('sys').modules})"


def test_an_ompl_worker_process_plans_without_jax():
    """A worker of `plan_batch`'s pool plans a leg with OMPL and has imported the
    planners and `bivo_jax.scene`, but not JAX (so it neither starts JAX's threads nor
    pays its import)."""
    from planners.batch import PlanRequest, plan_job
    from planners.workers import spawn_pool

    job = (0, PlanRequest(START, GOAL, (TABLE, WALL), (LO, HI), 1), FAST)
    with spawn_pool(1) as pool:  # one process: the job and the look at its modules run in it
        [(index, result)] = pool.map(plan_job, [job])
        loaded = pool.apply(eval, (LOADED_PACKAGES,))
        scene_loaded = pool.apply(eval, ("'bivo_jax.scene' in __import__('sys').modules",))
    assert index == 0 and result.planner == "RRTstar"
    assert_valid_path(result, START, GOAL, [TABLE, WALL])
    assert {"planners", "bivo_jax", "ompl"} <= set(loaded) and scene_loaded
    assert "jax" not in loaded and "jaxlib" not in loaded


def test_planner_pool_is_kept_between_batches_and_ended_when_work_is_abandoned():
    """One pool per process serves every batch and replanner (a worker costs seconds to
    start); a replanner closed with answers still out terminates it, and the next user
    gets a fresh one."""
    from bivo_jax.api import HostReplanner
    from bivo_jax.replan import ReplanRequest
    from bivo_jax.params import Params
    from bivo_jax.scene import DEFAULT_SCENE
    from planners.batch import close_pools, planner_pool

    pool = planner_pool(2)
    assert planner_pool(2) is pool
    idle = HostReplanner(DEFAULT_SCENE, Params(), workers=2)
    idle.close()  # nothing in flight: the pool stays
    assert planner_pool(2) is pool
    busy = HostReplanner(DEFAULT_SCENE, Params(), workers=2)
    busy.submit([ReplanRequest(kind="deadlock", arm=0, start=np.array([0.0, -0.1, 0.15]),
                               goal=np.array([0.0, 0.1, 0.15]), center=np.array([0.0, 0.0, 0.15]), shape="box",
                               size=0.05, escape="retreat", seed_index=0)])
    busy.close()
    assert planner_pool(2) is not pool
    close_pools()


def test_public_api_is_exported():
    for name in ["PlannerSettings", "PlanResult", "plan_leg", "plan_path", "plan_batch", "plan_escape",
                 "plan_around_sphere", "segment_free", "PlanCache"]:
        assert name in planners.__all__ and hasattr(planners, name)
