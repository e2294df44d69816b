"""The batch layer: the trial batch around the core's stages, and everything that exists
only for speed (no rule lives here: every row is the core's).

| module         | owns                                                                 |
|----------------|----------------------------------------------------------------------|
| `schedule`     | `SimConfig` (the core's `Structure` plus the schedule), `AUTO_SCHEDULE` |
| `loop`         | the batched iteration and loop, `init_batch`, `booking_due`, `trace_chunk` |
| `slots`        | gathering due trials into slots; the search's lanes (`search_slots`)  |
| `quick`        | predictions settled without the search, in slots of their own         |
| `fast_forward` | quiet stretches advanced at once (`quiet_ticks`)                      |
| `devices`      | `run_chunk`: the jitted device call, the batch split over devices     |
| `host`         | `to_device_tasks`: a host batch into the device form                  |
"""

from .devices import batch_sharding, place, run_chunk, run_chunk_counted
from .host import to_device_tasks
from .loop import init_batch, trace_chunk
from .schedule import AUTO_SCHEDULE, FAST_FORWARD, SimConfig, auto_schedule, backend_kind

__all__ = ["AUTO_SCHEDULE", "FAST_FORWARD", "SimConfig", "auto_schedule", "backend_kind", "batch_sharding",
           "init_batch", "place", "run_chunk", "run_chunk_counted", "to_device_tasks", "trace_chunk"]
