"""The volumetric arm model (`core.mjx_arms`, docs/arms.md): the RCM inverse kinematics against
MuJoCo's forward kinematics, MJX's distances against the C engine's, a hand-built scene
where the shafts cross while the tool tips stay apart, and the position-actuated joints
(`actuated`) lagging the plan.

Small on purpose (the CI budget): each jitted function compiles once in this file, on a few
configurations and one trial.
"""

import functools
import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bivo_jax import runner
from bivo_jax import status as st
from bivo_jax.arms_config import ArmsConfig
from bivo_jax.core import step
from bivo_jax.core.geometry import norm
from bivo_jax.core.mjx_arms import DEFAULT_MJCF, MjxArms
from bivo_jax.core.rcm import rcm_fk, segment_distance
from bivo_jax.params import Params
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import scripted_task, stack_tasks

P = Params()
TOL = 1e-5  # m: MJX's distances against the C engine's (MJX computes in float32)
# the planning volume below the ports (the default scene's bounds: x ±0.25, y ±0.30, z up to 0.40)
LOW, HIGH = np.array([-0.25, -0.30, 0.0]), np.array([0.25, 0.30, 0.40])


@pytest.fixture(scope="module")
def arms():
    return MjxArms.load()


@pytest.fixture(scope="module")
def c_engine():
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_MJCF))
    return m, mujoco.MjData(m)


def _c_kinematics(arms, m, d, q):
    d.qpos[:] = 0
    d.qpos[np.asarray(arms.qpos_adr).reshape(-1)] = np.asarray(q, float).reshape(-1)
    mujoco.mj_kinematics(m, d)


def test_ik_round_trips_through_mujoco_forward_kinematics(arms, c_engine):
    m, d = c_engine
    rng = np.random.default_rng(0)
    tips = rng.uniform(LOW, HIGH, size=(200, 2, 3))
    with jax.enable_x64(True):
        q, ok = jax.jit(jax.vmap(arms.joints))(jnp.asarray(tips))
        q, ok = np.asarray(q), np.asarray(ok)
        # the closed form and its forward formula agree everywhere, reachable or not
        fk = np.asarray(jax.vmap(jax.vmap(rcm_fk))(jnp.broadcast_to(jnp.asarray(arms.ports), tips.shape), q))
    np.testing.assert_allclose(fk, tips, atol=1e-12)
    assert ok.mean() > 0.9  # the ports see nearly all of the planning volume
    for i in np.nonzero(ok.all(axis=1))[0]:
        _c_kinematics(arms, m, d, q[i])
        for a in range(2):
            np.testing.assert_allclose(d.site(f"psm{a + 1}_tip").xpos, tips[i, a], atol=1e-9)
            # the shaft's axis passes through the port (the remote centre of motion)
            g = d.geom(f"psm{a + 1}_shaft")
            axis = g.xmat.reshape(3, 3)[:, 2]
            off = np.asarray(arms.ports[a]) - tips[i, a]
            assert np.linalg.norm(off - np.dot(off, axis) * axis) < 1e-9


def test_every_task_point_is_reachable_and_an_unreachable_tip_is_named(arms):
    sc = DEFAULT_SCENE
    lo, hi = np.asarray(sc.object_low), np.asarray(sc.object_high)
    corners = [[x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])]
    points = np.array([*sc.homes, sc.bowl, *corners])
    arms.solve_ik(np.stack([points, points], axis=1))  # each arm at each task point: no error
    above = np.array([[[0.0, 0.20, 0.60], [0.0, -0.10, 0.20]]])  # arm 1's tip above its port
    with pytest.raises(ValueError, match=r"arm 1 is unreachable: pitch|arm 1 is unreachable: yaw"):
        arms.solve_ik(above)
    far = np.array([[[0.0, 0.10, 0.20], [0.0, 0.50, -0.30]]])  # arm 2: beyond its insertion range
    with pytest.raises(ValueError, match="arm 2 is unreachable: insertion"):
        arms.solve_ik(far)


def test_mjx_distances_match_the_c_engine(arms, c_engine):
    """MJX's shaft-shaft and shaft-environment distances are the C engine's (`mj_geomDistance`)
    within TOL (the shipped model's environment is a plane and a sphere, which MJX collides
    with a capsule in closed form, apart or touching)."""
    m, d = c_engine
    rng = np.random.default_rng(1)
    # tips near the table, the bowl and each other: every kind of contact occurs
    tips = rng.uniform([-0.16, -0.12, -0.01], [0.12, 0.12, 0.08], size=(160, 2, 3))
    shaft, env, _ = (np.asarray(x) for x in jax.jit(jax.vmap(arms.distances))(jnp.asarray(tips, jnp.float32)))
    q = np.asarray(jax.vmap(arms.joints)(jnp.asarray(tips))[0])
    shafts = [m.geom(f"psm{a}_shaft").id for a in (1, 2)]
    env_geoms = [g for g in range(m.ngeom) if g not in shafts]
    touching = []
    for i in range(len(tips)):
        _c_kinematics(arms, m, d, q[i])
        ref = mujoco.mj_geomDistance(m, d, shafts[0], shafts[1], 1.0, np.zeros(6))
        assert abs(shaft[i] - ref) <= TOL, (i, shaft[i], ref)
        for a in range(2):
            ref_env = min(mujoco.mj_geomDistance(m, d, shafts[a], g, 1.0, np.zeros(6)) for g in env_geoms)
            assert abs(env[i, a] - ref_env) <= TOL, (i, a, env[i, a], ref_env)
            touching.append(ref_env < 0)
    assert 0.2 < np.mean(touching) < 0.8  # both verdicts were checked
    assert np.any(shaft < 0) and np.any(shaft > 0)


def test_segment_distance_is_the_closest_pair_and_gradient_safe():
    rng = np.random.default_rng(2)
    segs = rng.normal(size=(50, 4, 3))
    segs[0, 2:] = segs[0, :2] + [0.0, 0.0, 1.0]  # parallel
    segs[1, 2] = segs[1, 0]  # touching at an end
    with jax.enable_x64(True):
        got = np.asarray(jax.vmap(lambda s: segment_distance(s[0], s[1], s[2], s[3]))(jnp.asarray(segs)))
    u = np.linspace(0, 1, 201)
    for s, g in zip(segs, got):
        a = s[0] + u[:, None] * (s[1] - s[0])
        b = s[2] + u[:, None] * (s[3] - s[2])
        brute = np.min(np.linalg.norm(a[:, None] - b[None], axis=-1))
        assert g <= brute + 1e-9 and brute - g < 2e-2 * np.linalg.norm(s[1] - s[0]) + 1e-6
    grad = jax.vmap(jax.grad(lambda s: segment_distance(s[0], s[1], s[2], s[3])))(jnp.asarray(segs))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_an_arms_table_builds_the_model_it_names():
    built = ArmsConfig(model="mjx", prediction="capsule", ports=[[0, 0.21, 0.45], [0, -0.21, 0.45]]).build(P.tau)
    assert built.prediction == "capsule" and not built.point_tips
    assert built.ports == ((0.0, 0.21, 0.45), (0.0, -0.21, 0.45))


# Arm 1 reaches across the midline (its shaft with it) while arm 2's tip passes below:
# the tips never come within 9 cm, the shafts meet at v0.
def _line(a, b):
    return np.array([a, b], float)


CROSSING = [[_line([0, 0.10, 0.25], [0, -0.05, 0.10])], [_line([-0.15, 0.05, 0.06], [0.15, 0.05, 0.06])]]


@functools.cache
def _run_crossing(prediction: str, actuated: bool = False, ticks: int = 2500) -> dict:
    """The crossing scene with the VO framework on MJX arms, `ticks` ticks of `core.step`."""
    with jax.enable_x64(True):
        model = MjxArms.load(prediction=prediction, actuated=actuated)
        arrs = stack_tasks([scripted_task(CROSSING, P.tau)], 8)
        sp, tasks, cfg, state = runner._prepare(arrs, P, (), jnp.float64, None, 8, model)
        one = lambda tree: jax.tree.map(lambda x: x[0], tree)
        run = jax.jit(lambda t, s: jax.lax.fori_loop(0, ticks, lambda _, s_: step(cfg, sp, t, s_), s))
        final = run(one(tasks), one(state))
        return runner.final_metrics(jax.tree.map(lambda x: x[None], final))


def test_shafts_that_cross_with_tips_apart_collide_under_point_prediction_and_capsule_prediction_avoids_it():
    point = _run_crossing("point")
    assert point["status"][0] == st.OK
    assert point["min_separation_m"][0] > 0.05 and point["collisions_arm_arm"][0] == 0  # the tips stay apart
    assert point["velocity_adjustments"][0] == 0  # the point prediction sees nothing
    assert point["shaft_collisions"][0] >= 1 and point["min_shaft_separation_m"][0] < 0
    capsule = _run_crossing("capsule")
    assert capsule["status"][0] == st.OK
    assert capsule["velocity_adjustments"][0] >= 1  # the shafts' prediction slows an arm
    assert capsule["shaft_collisions"][0] == 0 and capsule["min_shaft_separation_m"][0] > 0
    assert capsule["unreachable_samples"][0] == 0 and point["unreachable_samples"][0] == 0


# ---- position-actuated joints (`actuated`) ----------------------------------------------------

SPEED = 0.32  # m/s: v0, the plan's top speed
LAG_S = 14.6 / 460  # kv / kp of the shipped hinges (the slide's, 12.6 / 395, is within 0.5 %)


def _stiff_mjcf(tmp_path, factor: float):
    """The shipped model with every servo's natural frequency `factor` times higher (kp × factor²,
    kv × factor: still critically damped, the lag kv / kp divided by factor)."""
    def scale(match):
        kp, kv = float(match[1]), float(match[2])
        return f'kp="{kp * factor ** 2:g}" kv="{kv * factor:g}"'

    path = tmp_path / "stiff.xml"
    path.write_text(re.sub(r'kp="([\d.]+)" kv="([\d.]+)"', scale, DEFAULT_MJCF.read_text()))
    return path


@jax.jit
def _track(arms, tips):
    """The samples of `arms` along tips (n, 2, 3), one a sample period apart: the last samples
    and each sample's distance (n, 2) between the simulated tips and the planned ones, m."""
    def one(samples, x):
        pos, t = x
        samples = arms.sample(samples, pos, t)
        q = samples["_qpos"][np.asarray(arms.qpos_adr)]
        return samples, norm(jax.vmap(rcm_fk)(jnp.asarray(arms.ports), q) - pos)

    ticks = jnp.arange(tips.shape[0], dtype=jnp.int32) * arms.sample_every
    return jax.lax.scan(one, arms.init_samples(tips.dtype), (tips, ticks))


def _ramp_then_hold(arms):
    """Arm 1's tip along y at v0 for 0.25 s, then held 0.25 s; arm 2's held (float64)."""
    dt = arms.sample_every * P.tau
    t = np.arange(int(0.5 / dt)) * dt
    tips = np.zeros((len(t), 2, 3))
    tips[:, 0] = np.stack([np.zeros_like(t), 0.10 - SPEED * np.minimum(t, 0.25), np.full_like(t, 0.10)], axis=1)
    tips[:, 1] = [0.05, -0.10, 0.10]
    return jnp.asarray(tips), int(0.25 / dt)


def test_actuated_tips_lag_the_plan_by_speed_times_kv_over_kp_converge_when_held_and_lag_less_when_stiff(tmp_path):
    # float32 models in a float64 simulation, as `bivo run` builds them
    soft = MjxArms.load(actuated=True)
    stiff = MjxArms.load(_stiff_mjcf(tmp_path, 10.0), actuated=True)
    with jax.enable_x64(True):
        tips, stop = _ramp_then_hold(soft)
        rows = {}
        for name, arms in (("soft", soft), ("stiff", stiff)):
            samples, err = _track(arms, tips)  # one compilation: the two models differ only in data
            rows[name] = {k: float(samples[k]) for k in ("tip_lag_max_m", "tip_lag_mean_m")}, np.asarray(err)
    (lag, err), (stiff_lag, stiff_err) = rows["soft"], rows["stiff"]
    steady = SPEED * LAG_S  # 10.2 mm: a critically damped servo behind a target at constant speed
    assert err[0].max() < 1e-6  # the first sample puts the joints at rest on their targets
    assert 0.95 * steady < err[stop - 1, 0] < 1.05 * steady  # settled behind the moving tip
    assert lag["tip_lag_max_m"] == pytest.approx(err.max()) and lag["tip_lag_max_m"] < 1.05 * steady
    assert lag["tip_lag_mean_m"] == pytest.approx(err.mean())
    assert err[-1].max() < 1e-6 and err[:, 1].max() < 1e-6  # converged on the held targets (float32 joints)
    assert 0.08 * steady < stiff_lag["tip_lag_max_m"] < 0.11 * steady  # ten times the frequency: a tenth
    assert stiff_err[-1].max() < 1e-6


def test_actuated_arms_in_the_loop_measure_the_simulated_shafts_and_leave_the_plan_alone():
    kinematic, actuated = _run_crossing("point"), _run_crossing("point", actuated=True)
    for k in ("status", "end_tick", "min_separation_m", "velocity_adjustments", "unreachable_samples"):
        assert actuated[k][0] == kinematic[k][0], k  # the rules see the plan
    assert "tip_lag_max_m" not in kinematic
    lag_max, lag_mean = actuated["tip_lag_max_m"][0], actuated["tip_lag_mean_m"][0]
    assert 0.5 * SPEED * LAG_S < lag_max < 1.1 * SPEED * LAG_S and 0 < lag_mean < lag_max
    # the shafts measured are the lagging ones
    assert actuated["min_shaft_separation_m"][0] != kinematic["min_shaft_separation_m"][0]


def test_actuated_needs_a_position_servo_on_every_joint_and_a_stable_step(tmp_path):
    bare = tmp_path / "bare.xml"
    bare.write_text(re.sub(r"<actuator>.*</actuator>", "", DEFAULT_MJCF.read_text(), flags=re.S))
    with pytest.raises(ValueError, match=r"actuated = true: .* 0 position actuators on joint 'psm1_yaw'"):
        MjxArms.load(bare, actuated=True)
    with pytest.raises(ValueError, match=r"substeps = 1: .* diverge at mjx.step's timestep 5 ms"):
        MjxArms.load(_stiff_mjcf(tmp_path, 10.0), actuated=True, substeps=1)
    with pytest.raises(ValueError, match="substeps = 2: needs actuated = true"):
        MjxArms.load(substeps=2)
