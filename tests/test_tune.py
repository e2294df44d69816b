"""The tuning surrogate and `bivo tune` (docs/tune.md): the gradient is the surrogate's own
(central differences), the relaxed terms tend to the exact ones as the temperature goes
to 0, the optax loop lowers the objective, and bad input is one named error.

One compiled program serves the whole file (`Surrogate` returns the loss, its gradient and
every trial's exact and relaxed terms), on four short scripted trials."""


import jax
import numpy as np
import pytest

from bivo_jax.params import Params
from bivo_jax.tasks import scripted_task, stack_tasks
from bivo_jax.tune import Surrogate, TERMS, descend, from_unconstrained, make_optimizer, prepare_batch, to_unconstrained
from bivo_jax.tune.tuner import fixed, mean_objective

P = Params()
LAM = 1.0


def line(a, b):
    return np.array([a, b], dtype=float)


def _crossing(angle1, angle2, offset1, offset2):
    c, half = np.array([0, 0, 0.1]), 0.15
    d1, d2 = (np.array([np.cos(a), np.sin(a), 0]) for a in (angle1, angle2))
    return [[line(c - half * d1 + offset1 * d1, c + half * d1)], [line(c - half * d2 + offset2 * d2, c + half * d2)]]


SCENES = [
    [[line([-0.15, 0, 0.1], [0.20, 0, 0.1])], [line([0, -0.15, 0.1], [0, 0.10, 0.1])]],  # perpendicular crossing
    [[line([-0.15, 0.02, 0.1], [0.2, 0.02, 0.1])], [line([0.04, -0.15, 0.1], [0.04, 0.12, 0.1])]],  # off-centre
    _crossing(0.3, 2.6, 0.02, -0.03),  # a shallow crossing
    [[line([0, 0.2, 0.1], [0.3, 0.2, 0.1])], [line([0, -0.2, 0.1], [0.3, -0.2, 0.1])]],  # far apart
]
TICKS = 2400


@pytest.fixture(scope="module")
def setup():
    with jax.enable_x64(True):
        arrs = stack_tasks([scripted_task(s, P.tau) for s in SCENES], 8)
        batch = prepare_batch(arrs, P, (), jax.numpy.float64)
        from bivo_jax.batch import SimConfig

        surrogate = Surrogate(SimConfig(mode=arrs.mode), TICKS, P.tau)
        yield surrogate, batch


def test_the_parameterisation_is_feasible_everywhere_and_inverts():
    z = to_unconstrained(P.m, P.k_scale)
    np.testing.assert_allclose(from_unconstrained(z), (P.m, P.k_scale))
    for z in np.random.default_rng(0).normal(0, 5, (100, 2)):
        m, k = from_unconstrained(z)
        assert m > 0 and k * (1 + m) > 1
    with pytest.raises(ValueError, match="k_scale"):
        to_unconstrained(0.02, 0.5)


def test_the_gradient_matches_central_differences_of_the_surrogate(setup):
    surrogate, batch = setup
    temperature = 3e-3
    with jax.enable_x64(True):
        z = to_unconstrained(0.05, 1.0)
        _, grad, _ = surrogate(z, batch, LAM, temperature)
        h = 1e-5  # small enough that no discrete decision flips between z - h and z + h
        fd = []
        for i in range(2):
            e = np.eye(2)[i] * h
            up = mean_objective(surrogate(z + e, batch, LAM, temperature)[2], LAM, "relaxed")
            down = mean_objective(surrogate(z - e, batch, LAM, temperature)[2], LAM, "relaxed")
            fd.append((up - down) / (2 * h))
    fd = np.asarray(fd)
    assert abs(grad[1]) > 1e-3  # the slowed arms' natlog law sees the gain
    assert np.linalg.norm(grad - fd) <= 0.05 * np.linalg.norm(fd)
    # natlog reads m and k_scale only through K/mu: at a fixed gain, m changes nothing
    assert abs(grad[0]) <= 1e-9 * abs(grad[1])


def test_the_relaxed_terms_tend_to_the_exact_ones_as_the_temperature_goes_to_0(setup):
    surrogate, batch = setup
    errors = []
    with jax.enable_x64(True):
        for temperature in (1e-2, 1e-4, 1e-6):
            _, _, terms = surrogate(to_unconstrained(P.m, P.k_scale), batch, LAM, temperature)
            errors.append({k: np.max(np.abs(terms[f"relaxed.{k}"] - terms[f"exact.{k}"])) for k in TERMS})
    assert np.sum(terms["exact.emergency_stops"]) >= 1  # the shallow crossing's e-stop is counted
    # an e-stop leaves the arms just inside r_s (within a step): it counts once T is well below a step
    assert errors[-1]["emergency_stops"] < 1e-6
    # T-softplus(x) is within T log 2 of max(0, x)
    assert errors[-1]["separation_short"] <= 1e-6 * np.log(2) / P.safety_radius * (1 + 1e-9)
    for k in ("emergency_stops", "separation_short"):
        assert errors[0][k] > 100 * errors[-1][k], k
    # the continuous arrival is within one tick of the discrete one on the last leg
    assert errors[-1]["time_s"] <= P.tau
    assert errors[-1]["deadlock"] == 0


def test_adam_lowers_the_objective_on_a_fixed_batch(setup):
    surrogate, batch = setup
    # λ = 0: the completion time alone, which a larger gain shortens on these crossings
    with jax.enable_x64(True):
        rows = descend(surrogate, fixed(batch), to_unconstrained(P.m, P.k_scale), 4,
                       make_optimizer("adam", {"learning_rate": 0.5}), 0.0, 3e-3)
    assert rows[-2]["objective_relaxed"] < rows[0]["objective_relaxed"]
    assert rows[-2]["objective_exact"] < rows[0]["objective_exact"]
    assert rows[-1]["gain_ratio"] > rows[0]["gain_ratio"]


def test_make_optimizer_names_a_bad_name_or_hyper_parameter():
    with pytest.raises(ValueError, match="optimizer = 'adamm'"):
        make_optimizer("adamm")
    with pytest.raises(ValueError, match="optimizer = 'apply_updates'"):
        make_optimizer("apply_updates")
    with pytest.raises(ValueError, match="bad hyper-parameters"):
        make_optimizer("adam", {"learning_rate": 0.1, "momentum": 0.9})


@pytest.mark.parametrize("args, toml, field", [
    (["--optimizer", "adamm"], None, "optimizer = 'adamm'"),
    (["--safety-weight", "-1"], None, "safety_weight = -1.0"),
    ([], "[tune]\nstart_k_scale = 0.5\n", "start_k_scale = 0.5"),
    ([], "[params]\nk_scale = 0.5\n", "k_scale = 0.5"),
    ([], "[tune]\noptimizer = 'sgd'\n[tune.hyper]\nlearning_rate = 0.1\nbeta = 3\n", "optimizer = 'sgd'"),
    ([], "[tune]\nlambda = 3\n", "unknown key 'lambda' in [tune]"),
    ([], "[tune]\neval_seed = 0\n", "eval_seed = 0"),
    ([], "[tune]\nestimator = 'smoothing'\nsmoothing_sigma = 0\n", "smoothing_sigma = 0"),
    ([], "[tune]\nestimator = 'finite_differences'\n", "estimator = 'finite_differences'"),
])
def test_bivo_tune_rejects_bad_input_with_one_line_naming_the_field(args, toml, field, tmp_path, capsys):
    from bivo_jax import cli

    if toml is not None:
        (tmp_path / "tune.toml").write_text(toml)
        args = [*args, "--config", str(tmp_path / "tune.toml")]
    assert cli.main(["tune", *args, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and field in err[0], err
    assert not (tmp_path / "out").exists()  # nothing was computed
