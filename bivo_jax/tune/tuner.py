"""Gradient tuning of natlog's gain (docs/tune.md): the parameterisation, the batch loss
and its gradient through the surrogate, and the optax loop.

| name                 | what it is                                                            |
|----------------------|-----------------------------------------------------------------------|
| `to_unconstrained`   | (m, k_scale) -> z = (log m, log(k_scale · (1 + m) − 1))                 |
| `from_unconstrained` | z -> (m, k_scale); every z is feasible: k_scale · (1 + m) = 1 + e^z₁ > 1 |
| `TrialBatch`         | one batch of trials on the device: parameters, tasks, initial states  |
| `Surrogate`          | the jitted loss, per-trial terms and gradient of a batch at z          |
| `Smoothing`          | the baseline: Gaussian smoothing of the exact objective, antithetic   |
| `make_optimizer`     | an optax optimizer by name, with its hyper-parameters                  |
| `descend`            | the optax loop: a fresh batch per step, the trajectory as rows         |

The gradient is forward mode (`jax.jvp`, one tangent per coordinate of z): with two
parameters it costs about twice a forward pass, keeps one state per trial whatever the
horizon, and compiles in half the time of reverse mode through the checkpointed scan
(docs/tune.md). `Surrogate(mode="reverse")` gives the same numbers by `jax.grad`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..core.structure import Structure
from ..core.types import SimParams, State, Task
from .surrogate import ESTIMATORS, TERMS, exact_terms, objective, surrogate_rollout, trial_terms

GRADIENT_MODES = ("forward", "reverse")


# ---- the parameterisation -----------------------------------------------------------------


def to_unconstrained(m: float, k_scale: float) -> np.ndarray:
    """z = (log m, log(K/μ − 1)), K/μ = k_scale · (1 + m) (docs/model.md §6); needs m > 0 and
    K/μ > 1."""
    gain = k_scale * (1.0 + m)
    if not (m > 0 and gain > 1):
        raise ValueError(f"m = {m!r}, k_scale = {k_scale!r}: needs m > 0 and k_scale * (1 + m) > 1")
    return np.array([math.log(m), math.log(gain - 1.0)])


def from_unconstrained(z):
    """(m, k_scale) of z (NumPy or traced): m = e^z₀, k_scale = (1 + e^z₁) / (1 + m)."""
    xp = jnp if isinstance(z, jax.Array) else np
    m = xp.exp(z[0])
    return m, (1 + xp.exp(z[1])) / (1 + m)


def gain_ratio(m, k_scale):
    """K/μ = k_scale · (1 + m): the only combination of m and k_scale natlog's law reads."""
    return k_scale * (1 + m)


# ---- one batch on the device ---------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrialBatch:
    """A batch of trials as the surrogate reads it: shared parameters, per-trial tasks and states."""

    sp: SimParams
    tasks: Task
    states: State


def prepare_batch(arrs, params, obstacles, dtype, waypoints: int = 32) -> TrialBatch:
    """A host batch (`tasks.TaskArrays`) on the device, as `runner.simulate` starts it."""
    from .. import batch
    from ..scene import Box, Sphere

    boxes = [o for o in obstacles if isinstance(o, Box)]
    spheres = [o for o in obstacles if isinstance(o, Sphere)]
    sp = SimParams.build(params, boxes, spheres, dtype)
    tasks = batch.to_device_tasks(arrs, dtype, waypoints)
    return TrialBatch(sp, tasks, batch.init_batch(tasks, sp, arrs.mode))


# ---- the loss -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Surrogate:
    """The tuning loss of a batch at z: the mean objective of its trials' surrogate terms.

    structure: the trials' static structure; ticks: the fixed horizon; tau: the tick, s.
    estimator: `surrogate.ESTIMATORS`; mode: `GRADIENT_MODES`. Changing a field recompiles;
    z, the batch, λ and the temperature are traced.

    `__call__(z, batch, lam, temperature)` returns (loss, grad, terms): terms holds each
    trial's exact terms (`exact.<term>`) and relaxed terms (`relaxed.<term>`), so one compiled
    program serves the loss, its gradient and their checks.
    """

    structure: Structure
    ticks: int
    tau: float
    estimator: str = "straight_through"
    mode: str = "forward"
    checkpoint_every: int = 256

    def __post_init__(self):
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator = {self.estimator!r}: must be one of {', '.join(ESTIMATORS)}")
        if self.mode not in GRADIENT_MODES:
            raise ValueError(f"mode = {self.mode!r}: must be one of {', '.join(GRADIENT_MODES)}")

    def loss(self, z, batch: TrialBatch, lam, temperature):
        """(mean objective, per-trial terms) of the batch at z."""
        m, k_scale = from_unconstrained(z)
        sp = dataclasses.replace(batch.sp, m=m.astype(batch.sp.m.dtype), k_scale=k_scale.astype(batch.sp.m.dtype))

        def one(task, state):
            final, tally = surrogate_rollout(self.structure, sp, task, state, self.ticks, temperature,
                                             self.checkpoint_every)
            chosen = trial_terms(sp, final, tally, self.tau, temperature, self.estimator)
            relaxed = trial_terms(sp, final, tally, self.tau, temperature, "relaxed")
            exact = exact_terms(sp, final, self.tau)
            return chosen, {**{f"exact.{k}": exact[k] for k in TERMS}, **{f"relaxed.{k}": relaxed[k] for k in TERMS}}

        chosen, terms = jax.vmap(one)(batch.tasks, batch.states)
        return jnp.mean(objective(chosen, lam)), terms

    @functools.cached_property
    def _compiled(self) -> Callable:
        if self.mode == "reverse":
            return jax.jit(lambda z, b, lam, t: _reorder(jax.value_and_grad(self.loss, has_aux=True)(z, b, lam, t)))

        def forward(z, b, lam, t):
            f = lambda z_: self.loss(z_, b, lam, t)
            basis = jnp.eye(z.shape[0], dtype=z.dtype)
            (loss, terms), (dloss, _) = jax.vmap(lambda v: jax.jvp(f, (z,), (v,)), out_axes=(None, 0))(basis)
            return loss, dloss, terms

        return jax.jit(forward)

    @functools.cached_property
    def _values(self) -> Callable:
        return jax.jit(lambda z, b, lam, t: self.loss(z, b, lam, t))

    def values(self, z, batch: TrialBatch, lam, temperature):
        """(loss, terms) without the gradient: a forward pass only (its own compiled program)."""
        z = jnp.asarray(z, batch.sp.m.dtype)
        loss, terms = self._values(z, batch, jnp.asarray(lam, z.dtype), jnp.asarray(temperature, z.dtype))
        return float(loss), {k: np.asarray(v) for k, v in terms.items()}

    def __call__(self, z, batch: TrialBatch, lam, temperature):
        z = jnp.asarray(z, batch.sp.m.dtype)
        loss, grad, terms = self._compiled(z, batch, jnp.asarray(lam, z.dtype), jnp.asarray(temperature, z.dtype))
        return float(loss), np.asarray(grad), {k: np.asarray(v) for k, v in terms.items()}


@dataclasses.dataclass(frozen=True)
class Smoothing:
    """Gaussian smoothing of the exact objective (the baseline of docs/tune.md): the gradient
    of E[J(z + σ ε)], ε ~ N(0, I), estimated from `pairs` antithetic pairs on the same trials,
    g = Σ (J(z + σ ε) − J(z − σ ε)) / (2 σ) ε / pairs. It needs no relaxation and costs
    2 · pairs forward passes of `surrogate` (its exact terms). Called as a `Surrogate` is."""

    surrogate: Surrogate
    sigma: float = 0.25
    pairs: int = 2
    seed: int = 0

    def __call__(self, z, batch: TrialBatch, lam, temperature, step: int = 0):
        z = np.asarray(z, float)
        loss, terms = self.surrogate.values(z, batch, lam, temperature)
        exact = lambda z_: mean_objective(self.surrogate.values(z_, batch, lam, temperature)[1], lam, "exact")
        eps = np.random.default_rng([self.seed, step]).normal(size=(self.pairs, z.size))
        grad = np.mean([(exact(z + self.sigma * e) - exact(z - self.sigma * e)) / (2 * self.sigma) * e for e in eps],
                       axis=0)
        return mean_objective(terms, lam, "exact"), grad, terms


def _reorder(out):
    (loss, terms), grad = out
    return loss, grad, terms


def mean_objective(terms: dict, lam: float, kind: str) -> float:
    """The batch's mean objective from `Surrogate`'s terms of one kind ("exact" or "relaxed")."""
    t = {k: terms[f"{kind}.{k}"] for k in TERMS}
    return float(np.mean(t["time_s"] + lam * (t["emergency_stops"] + t["deadlock"] + t["separation_short"])))


# ---- the optimiser --------------------------------------------------------------------------


def make_optimizer(name: str, hyper: Optional[dict] = None):
    """`optax.<name>(**hyper)`, checked: an unknown name or hyper-parameter raises a ValueError
    naming it."""
    import optax

    hyper = dict(hyper or {})
    factory = getattr(optax, name, None) if isinstance(name, str) and not name.startswith("_") else None
    if not callable(factory):
        raise ValueError(f"optimizer = {name!r}: not an optax optimizer (e.g. adam, sgd, adamw, lion, rmsprop)")
    try:
        opt = factory(**hyper)
    except TypeError as exc:
        raise ValueError(f"optimizer = {name!r}: bad hyper-parameters {sorted(hyper)}: {exc}") from None
    if not isinstance(opt, optax.GradientTransformation):
        raise ValueError(f"optimizer = {name!r}: optax.{name} is not an optimizer (it returns no GradientTransformation)")
    return opt


def descend(surrogate: Surrogate, batches: Callable[[int], TrialBatch], z0, steps: int, optimizer,
            lam: float, temperature: float, progress: Optional[Callable] = None) -> list[dict]:
    """`steps` optax steps from z0, batch `batches(i)` at step i; one row per step (the state
    before the update, and the parameters after the last step as a final row)."""
    import optax

    z = jnp.asarray(z0, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    opt_state = optimizer.init(z)
    rows = []
    for i in range(steps):
        kw = {"step": i} if isinstance(surrogate, Smoothing) else {}
        loss, grad, terms = surrogate(z, batches(i), lam, temperature, **kw)
        rows.append(_row(i, z, loss, grad, terms, lam))
        updates, opt_state = optimizer.update(jnp.asarray(grad, z.dtype), opt_state, z)
        z = optax.apply_updates(z, updates)
        if progress is not None:
            progress(rows[-1])
    m, k = from_unconstrained(np.asarray(z))
    rows.append(dict(step=steps, m=float(m), k_scale=float(k), gain_ratio=float(gain_ratio(m, k)),
                     z_log_m=float(z[0]), z_log_gain_excess=float(z[1])))
    return rows


def _row(i: int, z, loss: float, grad: np.ndarray, terms: dict, lam: float) -> dict:
    m, k = from_unconstrained(np.asarray(z))
    row = dict(step=i, m=float(m), k_scale=float(k), gain_ratio=float(gain_ratio(m, k)), z_log_m=float(z[0]),
               z_log_gain_excess=float(z[1]), loss=loss, grad_log_m=float(grad[0]),
               grad_log_gain_excess=float(grad[1]), objective_exact=mean_objective(terms, lam, "exact"),
               objective_relaxed=mean_objective(terms, lam, "relaxed"))
    row.update({f"mean_{k}": float(np.mean(terms[f"exact.{k}"])) for k in TERMS})
    return row


def fixed(batch: TrialBatch) -> Callable[[int], TrialBatch]:
    """A batch source that returns `batch` at every step."""
    return lambda i: batch
