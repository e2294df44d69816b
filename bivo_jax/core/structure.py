"""A trial's static structure (`Structure`): what the stages branch on at trace time."""

from __future__ import annotations

import dataclasses

from ..tasks import PICK_AND_PLACE
from .coordination import VO, CoordinationModel


@dataclasses.dataclass(frozen=True)
class Structure:
    """A trial's static structure: changing any field recompiles.

    mode: the task mode (`tasks.PICK_AND_PLACE` or scripted legs).
    model: the coordination model (docs/model.md §7), an entry of `coordination.MODELS`.
    replan_done_arm: replan an arm whose collision run is with a DONE arm (docs/model.md §6).
    """

    mode: int = PICK_AND_PLACE
    model: CoordinationModel = VO
    replan_done_arm: bool = True
