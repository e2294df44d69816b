"""Variants are registry entries: a velocity function and a coordination model defined here,
outside the package, run end to end through `runner.simulate` and through the NumPy oracle,
and the two agree trial by trial (no core or batch file knows them)."""

import jax.numpy as jnp
import numpy as np
import pytest
from simkit import retreat_straight, straight_pick_and_place

from bivo_jax.batch import SimConfig
from bivo_jax.core import coordination, velocity
from bivo_jax.oracle import simulate_trial
from bivo_jax.params import Params
from bivo_jax.runner import simulate
from bivo_jax.scene import DEFAULT_SCENE
from bivo_jax.tasks import stack_tasks

FIELDS = ("status", "end_tick", "velocity_adjustments", "adjustment_updates", "emergency_stops",
          "path_recalculations", "unresolved_deadlocks", "collisions_arm_arm", "collisions_arm_env", "predictions",
          "collisions_detected")

# half speed until the collision point: d(x) = min(mu, S0 x / 2)
HALF = velocity.VelocityFunction(
    "half_speed", distance=lambda x, mu, aux, sp: jnp.minimum(mu, 0.5 * sp.s0 * x), max_speed=0.5,
    oracle=lambda x, mu, p: min(mu, 0.5 * p.step_length * x))
# VO, but an arm that has dropped an object goes home (and waits there no time) before it
# claims the next one
HOME_FIRST = coordination.CoordinationModel("vo_home_first", coordinates=True, ends_at_home=False,
                                          claims_only_at_home=True)


@pytest.fixture
def registered(monkeypatch):
    """The two entries registered for one test (the registries restored after it)."""
    monkeypatch.setitem(velocity.VELOCITY_FUNCTIONS, HALF.name, HALF)
    monkeypatch.setitem(coordination.MODELS, HOME_FIRST.name, HOME_FIRST)


def test_a_registered_velocity_function_and_model_run_through_the_simulator_and_the_oracle(registered):
    p = Params(velocity_function=HALF.name)
    tasks = [straight_pick_and_place(i) for i in range(3)]
    fin = simulate(stack_tasks(tasks, 8), p, obstacles=DEFAULT_SCENE.obstacles, replanner=retreat_straight,
                   cfg=SimConfig(model=coordination.MODELS[HOME_FIRST.name]), precision="float64")
    assert np.all(fin["velocity_adjustments"] > 0)  # the new function was used
    for i, task in enumerate(tasks):
        o = simulate_trial(task, p, retreat_straight, trial=i, model=HOME_FIRST.name)
        assert [int(fin[f][i]) for f in FIELDS] == [int(getattr(o, f)) for f in FIELDS], f"trial {i}"
        assert fin["min_separation_m"][i] == pytest.approx(o.min_separation_m, abs=1e-9)


def test_params_accept_exactly_the_registered_velocity_functions(monkeypatch):
    with pytest.raises(ValueError, match="velocity_function"):
        Params(velocity_function=HALF.name).validate()
    monkeypatch.setitem(velocity.VELOCITY_FUNCTIONS, HALF.name, HALF)
    assert Params(velocity_function=HALF.name).validate().velocity_function == HALF.name
