"""Coordination models (docs/model.md §7) as a registry: every model runs the same arm state
machines on the same legs; a model is one `CoordinationModel` in `MODELS`, the hooks
the stages call at its decision points, and its oracle counterpart.

| hook / flag           | where it acts                      | VO | Independent | HCSM | Sequential |
|-----------------------|------------------------------------|----|-------------|------|------------|
| `coordinates`         | predicts and responds (docs/model.md §5–§6) | ✓  |             |      |            |
| `ends_at_home`        | arriving home makes the arm DONE   | ✓  | ✓           | ✓    | (waits for its turn) |
| `on_arrival_home`     | an arm arrived home                |    |             |      | the turn passes |
| `on_drop_end`         | a drop at the bowl ends            |    |             | the bowl lock is released |  |
| `start_blocked`       | a leg start is held back           |    |             | bowl locked by the other | not its turn |
| `claimable`           | which objects an arm may claim     |    |             | its side of the median y |  |
| `claims_only_at_home` | after a drop it goes home first    |    |             |      | ✓          |
| `on_bowl_leg`         | a leg to the bowl starts           |    |             | the bowl lock is taken |   |

Every hook but `coordinates` acts in pick-and-place trials only (bookkeeping, docs/model.md §6
step (1)). A hook left None costs nothing: the stages test it at trace time.
`register_model` adds a model from anywhere; `oracle` is an object with the NumPy
oracle's counterparts (`OracleHooks`): `claimable(o, a, j)`, `may_begin(o, a, t,
dropped)` and `on_arrival_home(o, a)`, where o is the `oracle.Oracle`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from .registry import MODELS
from .state import is_row, other, partner
from .types import DONE, State


class OracleHooks:
    """The oracle's counterparts of a model's hooks; the defaults coordinate nothing."""

    def claimable(self, o, a: int, j: int) -> bool:
        return True

    def may_begin(self, o, a: int, t: int, dropped: bool) -> bool:
        """Whether arm a may start its next leg at its pause end (a drop ends now if `dropped`)."""
        return True

    def on_arrival_home(self, o, a: int) -> None:
        pass


@dataclasses.dataclass(frozen=True)
class CoordinationModel:
    """One coordination model (see the module docstring for its hooks).

    on_arrival_home(st_, a, where) -> st_; on_drop_end(st_, a, where) -> st_;
    on_bowl_leg(st_, a, where) -> st_: masked updates of the trial state, arm a (traced).
    start_blocked(st_) -> (arms,) bool: each arm's next leg start held back (only bookkeeping
    events change it). claimable(task, a) -> (N,) bool: the objects arm a may claim.
    """

    name: str
    coordinates: bool = False
    ends_at_home: bool = True
    claims_only_at_home: bool = False
    on_arrival_home: Optional[Callable] = None
    on_drop_end: Optional[Callable] = None
    start_blocked: Optional[Callable] = None
    claimable: Optional[Callable] = None
    on_bowl_leg: Optional[Callable] = None
    oracle: OracleHooks = OracleHooks()


def register_model(model: CoordinationModel) -> CoordinationModel:
    """Add `model` to `MODELS` under its name."""
    MODELS[model.name] = model
    return model


def start_blocked(model: CoordinationModel, st_: State) -> jax.Array:
    """Whether each arm's next leg start is held back by `model` (one per arm)."""
    return jnp.zeros(st_.arm.phase.shape, bool) if model.start_blocked is None else model.start_blocked(st_)


# ---- HCSM: one bowl, a lock on it, and each arm its own side of the objects ------------------


def _hcsm_blocked(st_: State) -> jax.Array:
    # the bowl lock: held from leaving for the bowl until the drop ends
    lock = st_.trial.bowl_lock
    return (st_.arm.carrying >= 0) & (lock >= 0) & ~is_row(st_.arm.carrying, lock)  # locked by another arm


def _hcsm_side(task, a) -> jax.Array:
    return task.side == a  # its own side of the median y


def _hcsm_release(st_: State, a, where) -> State:
    lock = st_.trial.bowl_lock
    return st_.replace(trial=st_.trial.replace(bowl_lock=jnp.where(where & (lock == a), -1, lock)))


def _hcsm_take(st_: State, a, where) -> State:
    return st_.replace(trial=st_.trial.replace(bowl_lock=jnp.where(where, a, st_.trial.bowl_lock)))


class _HcsmOracle(OracleHooks):
    def claimable(self, o, a, j):
        return o.side[j] == a  # only the objects on this arm's side of the median y

    def may_begin(self, o, a, t, dropped):
        if dropped and o.bowl_lock == a:
            o.bowl_lock = -1  # the drop is over: the bowl is free
        if o.arms[a].carrying >= 0:
            if o.bowl_lock == other(a):
                return False  # wait where it is until the other's drop ends
            o.bowl_lock = a
        return True


# ---- Sequential: whole home -> object -> bowl -> home cycles, one arm at a time --------------


def _sequential_blocked(st_: State) -> jax.Array:
    return (st_.arm.carrying < 0) & ~is_row(st_.arm.carrying, st_.trial.turn) & (partner(st_.arm.phase) != DONE)


def _sequential_pass(st_: State, a, where) -> State:
    # arriving home ends a cycle: the other arm's turn
    turn = st_.trial.turn
    return st_.replace(trial=st_.trial.replace(turn=jnp.where(where & (turn == a), other(a), turn)))


class _SequentialOracle(OracleHooks):
    def may_begin(self, o, a, t, dropped):
        return not (o.arms[a].carrying < 0 and o.turn != a and o.arms[other(a)].phase != DONE)

    def on_arrival_home(self, o, a):
        if o.turn == a:
            o.turn = other(a)  # a cycle ended at home: the other arm's turn


VO = register_model(CoordinationModel("vo", coordinates=True))
INDEPENDENT = register_model(CoordinationModel("independent"))
HCSM = register_model(CoordinationModel("hcsm", on_drop_end=_hcsm_release, start_blocked=_hcsm_blocked,
                                        claimable=_hcsm_side, on_bowl_leg=_hcsm_take,
                                        oracle=_HcsmOracle()))
SEQUENTIAL = register_model(CoordinationModel("sequential", ends_at_home=False, claims_only_at_home=True,
                                              on_arrival_home=_sequential_pass, start_blocked=_sequential_blocked,
                                              oracle=_SequentialOracle()))
