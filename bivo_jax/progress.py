"""One progress bar for a whole job: its trials, what it is doing now, an overall ETA.

`bivo run` plans and simulates its trials in batches, and each batch plans legs
with OMPL, compiles (the first time) and simulates. A `Progress` is one tqdm bar
over all of the job's trials that every stage of every batch writes to: the
stage says its phase (`planning (OMPL) 12/60 legs`, `compiling`, `simulating`)
in the bar's description, the simulator counts finished trials, and tqdm's
remaining time is for the whole job. `bivo sweep` keeps its own bar over every
trial of every cell, counted part by part, and lends it to each part as a
`Progress` that shows phases only (`counts=False`).

Functions that take `progress` accept a `Progress` (write to it), True (a bar of
their own, for direct callers) or False.
"""

from __future__ import annotations

from typing import Optional


class Progress:
    """A shared tqdm bar. `phase(text)` shows what the job does now; `advance(n)` counts
    `n` more finished trials (ignored with `counts=False`, where the owner counts)."""

    def __init__(self, bar, *, prefix: str = "", counts: bool = True):
        self.bar = bar
        self.prefix = prefix
        self.counts = counts

    @classmethod
    def start(cls, total: int, desc: str, enabled: bool = True) -> "Progress":
        """A new bar over `total` trials, labelled `desc`."""
        from tqdm.auto import tqdm

        return cls(tqdm(total=total, desc=desc, unit="trial", disable=not enabled, dynamic_ncols=True,
                        smoothing=0.05), prefix=f"{desc}: ")

    def phase(self, text: str) -> None:
        text = f"{self.prefix}{text}"
        if text != self.bar.desc:
            self.bar.set_description_str(text, refresh=True)

    def advance(self, n: int) -> None:
        if self.counts and n:
            self.bar.update(n)

    def postfix(self, **values) -> None:
        """Extra figures shown after the bar (e.g. the simulator's tick)."""
        self.bar.set_postfix(**values)

    def close(self) -> None:
        self.bar.close()


def shared(progress) -> Optional[Progress]:
    """`progress` when it is a `Progress`, else None (True or False: the caller's own bar or none)."""
    return progress if isinstance(progress, Progress) else None
