"""The differentiable path (`core.rollout`): the rows of `runner.simulate`, and gradients
with respect to the natlog parameters that run, are finite, and see the slow-down."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bivo_jax import runner
from bivo_jax import status as st
from bivo_jax.core import rollout
from bivo_jax.core.types import COUNTERS
from bivo_jax.params import Params
from bivo_jax.tasks import scripted_task, stack_tasks

P = Params()


def line(a, b):
    return np.array([a, b], dtype=float)


SCENES = [
    [[line([-0.15, 0, 0.1], [0.20, 0, 0.1])], [line([0, -0.15, 0.1], [0, 0.10, 0.1])]],  # perpendicular crossing
    [[line([0, 0.2, 0.1], [0.3, 0.2, 0.1])], [line([0, -0.2, 0.1], [0.3, -0.2, 0.1])]],  # far apart
    [[line([-0.15, 0.02, 0.1], [0.2, 0.02, 0.1])], [line([0.04, -0.15, 0.1], [0.04, 0.12, 0.1])]],  # off-centre
]


def _prepared(scenes):
    arrs = stack_tasks([scripted_task(s, P.tau) for s in scenes], 8)
    return arrs, runner._prepare(arrs, P, (), jnp.float64, None)


def test_rollout_gives_the_rows_of_simulate():
    with jax.enable_x64(True):
        arrs, (sp, tasks, cfg, state) = _prepared(SCENES)
        rows = runner.simulate(arrs, P, precision="float64")
        assert np.all(rows["status"] == st.OK)  # no replans: the rollout serves none
        ticks = int(rows["end_tick"].max()) + 1
        final = jax.jit(jax.vmap(lambda t, s: rollout(cfg, sp, t, s, ticks)))(tasks, state)
        got = runner.final_metrics(final)
        for key in ("status", "end_tick", *COUNTERS):
            np.testing.assert_array_equal(got[key], rows[key], err_msg=key)
        np.testing.assert_array_equal(got["min_separation_m"], rows["min_separation_m"])


def test_gradient_of_the_arcs_travelled_wrt_m_and_k_scale_is_finite_and_sees_the_slow_down():
    with jax.enable_x64(True):
        _, (sp, tasks, cfg, state) = _prepared(SCENES[:2])

        def travelled(m, k_scale, task, s0):
            sp_ = dataclasses.replace(sp, m=m, k_scale=k_scale)
            return jnp.sum(rollout(cfg, sp_, task, s0, 300, checkpoint_every=50).arm.s)

        grad = jax.jit(jax.vmap(jax.grad(travelled, argnums=(0, 1)), in_axes=(None, None, 0, 0)))
        g_m, g_k = (np.asarray(g) for g in grad(sp.m, sp.k_scale, tasks, state))
    assert np.all(np.isfinite(g_m)) and np.all(np.isfinite(g_k))
    # the crossing's slowed arm moves on the natlog law, which a larger K makes faster
    assert g_m[0] > 0 and g_k[0] > 0
    assert g_m[1] == 0 and g_k[1] == 0  # far apart: both arms at v0
