"""The contract between a suspended trial and the host planner (docs/model.md §6).

A trial that meets a deadlock, or a goal next to an arm that is DONE, suspends
itself and asks the host for a new path. Both simulators ask the same question
the same way: the oracle (`bivo_jax.oracle`) one `ReplanRequest` at a time, the
batched simulator (`bivo_jax.runner`) with the requests of one device call at
once, as a `ReplanBatch`.

A replanner is a callable, request -> (n, 3) path from the arm's position to its
goal, or None where no path was found (`Replanner`). One that also has
`plan_many(batch)` gets each device call's requests at once and returns one path
or None per request, or one (m, n, 3) array of paths (`bivo_jax.api.HostReplanner`
plans with OMPL).
"""

from __future__ import annotations

import collections.abc
import dataclasses
from typing import Callable, Optional

import numpy as np

from .params import Params


@dataclasses.dataclass
class ReplanRequest:
    """What the host is asked to plan when a trial is suspended.

    kind: "deadlock" (retreat around the temporary volume at the stopped arm)
    or "done_arm" (around a sphere at an arm that is DONE).
    arm, goal: the arm to replan and where to: at a deadlock the held arm to its goal,
    or by `deadlock_resolution` (docs/model.md §6.11) the stopped arm to its own (swap)
    or the held arm to the object it claimed instead (defer); the volume's centre is
    always the other arm's position.
    """

    kind: str
    arm: int
    start: np.ndarray
    goal: np.ndarray
    center: np.ndarray
    shape: str
    size: float
    escape: str
    seed_index: int  # how many replans this trial asked for before
    trial: int = 0  # the trial's index in its sweep (seeds the planner)


Replanner = Callable[[ReplanRequest], Optional[np.ndarray]]


@dataclasses.dataclass(frozen=True, eq=False)
class ReplanBatch(collections.abc.Sequence):
    """The requests of one device call's suspended trials, as arrays: a sequence of
    `ReplanRequest` (each built when it is indexed), whose fields a replanner's
    `plan_many` may read whole instead (`deadlock`, `arm`, `start`, `goal`, `center`,
    `size`, `seed_index`, `trial`; one row per request)."""

    deadlock: np.ndarray  # (m,) bool: a deadlock escape, else a detour around a DONE arm
    arm: np.ndarray  # (m,) int
    start: np.ndarray  # (m, 3) the arm's position
    goal: np.ndarray  # (m, 3) the arm's goal
    center: np.ndarray  # (m, 3) the volume's centre
    size: np.ndarray  # (m,) the DONE-arm sphere's radius (deadlocks use params.deadlock_box)
    seed_index: np.ndarray  # (m,) replans the trial asked for before
    trial: np.ndarray  # (m,) the trials' indices in their sweep
    params: Params

    def __len__(self) -> int:
        return len(self.arm)

    def __getitem__(self, j):
        if isinstance(j, slice):
            return [self[i] for i in range(*j.indices(len(self)))]
        j = range(len(self))[j]  # IndexError past the end; negative indices count from it
        deadlock, p = bool(self.deadlock[j]), self.params
        return ReplanRequest(
            kind="deadlock" if deadlock else "done_arm",
            arm=int(self.arm[j]),
            start=self.start[j],
            goal=self.goal[j],
            center=self.center[j],
            shape=p.deadlock_shape if deadlock else "sphere",
            size=p.deadlock_box if deadlock else float(self.size[j]),
            escape=p.deadlock_escape,
            seed_index=int(self.seed_index[j]),
            trial=int(self.trial[j]),
        )
