"""The batch layer's schedule: `SimConfig` and the backend-dependent defaults.

| name            | what it holds                                                         |
|-----------------|-----------------------------------------------------------------------|
| `SimConfig`     | the core's `Structure` plus slots, tiers, motion ticks, fast-forward, devices |
| `AUTO_SCHEDULE` | the schedule SimConfig leaves automatic, per backend kind             |
| `backend_kind`, `auto_schedule` | "cpu" or "accelerator", and its schedule              |
| `FAST_FORWARD`  | a `SimConfig.max_skip` that fast-forwards (what the tests use)        |
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax

from ..core.structure import Structure

FAST_FORWARD = 512  # a SimConfig.max_skip that fast-forwards (what the tests use)


# The loop's schedule where SimConfig leaves it automatic, per JAX backend: prediction slots
# per iteration (B / slot_divisor), quick-prediction slots (B / quick_divisor), motion ticks
# per iteration, the share of suspended trials that ends a device call and the most iterations of
# one call (`chunk`; `runner.simulate`). None of them changes a row (docs/model.md §11); each is the fastest
# full run measured on that backend (docs/benchmarks.md, "Schedules" and the optimisation log),
# except the accelerators' quick_divisor (B / 8, as their prediction slots) and chunk (4096, the
# length every call had before the CPU's was measured), not measured on a GPU yet.
AUTO_SCHEDULE = {
    "cpu": dict(slot_divisor=64, quick_divisor=16, chunk=512, ticks_per_iteration=1, suspend_share=16,
                straggler_max_skip=1, tail_lanes=1, precompile_stragglers=False, skip_idle_slots=True),
    "accelerator": dict(slot_divisor=8, quick_divisor=8, chunk=4096, ticks_per_iteration=4, suspend_share=64,
                        straggler_max_skip=FAST_FORWARD, tail_lanes=1024, precompile_stragglers=True,
                        skip_idle_slots=False),
}


def backend_kind(backend: Optional[str] = None) -> str:
    """"cpu" or "accelerator": the kind of `backend` (default: JAX's default backend) that the
    backend-dependent defaults (`AUTO_SCHEDULE`, `api.DEFAULT_BATCH`, `runner`'s automatic
    precision) are keyed by."""
    return "cpu" if (backend or jax.default_backend()) == "cpu" else "accelerator"


def auto_schedule(backend: Optional[str] = None) -> dict:
    """The automatic schedule of `backend` (default: JAX's default backend)."""
    return AUTO_SCHEDULE[backend_kind(backend)]


@dataclasses.dataclass(frozen=True)
class SimConfig(Structure):
    """Static configuration: the core's `Structure` (mode, model, replan_done_arm) and the
    batch layer's schedule. Changing any field recompiles; no schedule field changes a row."""

    predict_slots: int = 0  # trials booked/predicted per iteration; 0: automatic (ceil(B / slot_divisor), at least 1)
    slot_divisor: int = 0  # the automatic slot count's share of the batch; 0: the backend's (`AUTO_SCHEDULE`)
    quick_divisor: int = 0  # slots for predictions whose run starts at once: B / quick_divisor; 0: the
    # backend's (`AUTO_SCHEDULE`); -1: none (every prediction in the prediction slots; the rows are the same)
    # multiples of slots(B) an iteration may use when more trials are due (`_gathered`): each
    # iteration takes the smallest that serves every due trial, else the largest (capped at B)
    slot_tiers: tuple = (1,)
    ticks_per_iteration: int = 0  # motion steps a trial may take per loop iteration; 0: the backend's
    max_skip: int = 1  # ticks a quiet trial may advance in one motion step (`quiet_ticks`); 1: tick by tick.
    # Rows do not depend on it (tests/test_shortcuts.py). On the CPU the bounds cost more than the ticks they
    # save (docs/benchmarks.md); on accelerators it is not measured yet.
    devices: int = 1  # devices the batch is split over (`batch_sharding`; the first `devices` of JAX's
    # default backend): each runs the loop on its own rows with its own slots. Rows do not depend on it.
    sample_share: int = 2  # slots per iteration for the arm model's samples: ceil(sample_share · B /
    # sample_every) (`loop._sample`; a trial due for one waits for a slot). Rows do not depend on it.
    skip_idle_slots: int = 0  # 1: an iteration in which no trial is due for a slot skips the slots' work
    # (a `lax.cond`); -1: every iteration runs it; 0: the backend's (`AUTO_SCHEDULE`). Rows do not depend on it.

    def quick_slots(self, b: int) -> int:
        """Slots per iteration for the predictions whose run starts at once (`_quick_predictions`)."""
        d = self.quick_divisor or auto_schedule()["quick_divisor"]
        return min(b, max(1, -(-b // d))) if d > 0 else 0

    def sample_slots(self, b: int, every: int) -> int:
        """Slots per iteration for the arm model's samples, which each trial is due for once
        every `every` ticks."""
        return min(b, max(1, -(-self.sample_share * b // max(1, every))))

    def divisor(self) -> int:
        return self.slot_divisor or auto_schedule()["slot_divisor"]

    def skips_idle_slots(self) -> bool:
        return self.skip_idle_slots > 0 if self.skip_idle_slots else auto_schedule()["skip_idle_slots"]

    def motion_ticks(self) -> int:
        return self.ticks_per_iteration or auto_schedule()["ticks_per_iteration"]

    def slots(self, b: int) -> int:
        k = self.predict_slots or max(1, -(-b // self.divisor()))
        return min(k, b)

    def tiers(self, b: int) -> tuple:
        """The slot counts an iteration chooses from, ascending."""
        k = self.slots(b)
        return tuple(sorted({min(b, k * int(m)) for m in self.slot_tiers} | {k}))
