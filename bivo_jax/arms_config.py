"""The `[arms]` table of a config: which arm model the trials run with (docs/arms.md).

| key            | values                        | default                         |
|----------------|-------------------------------|---------------------------------|
| `model`        | `"point"` or `"mjx"`          | `"point"` (docs/model.md)       |
| `file`         | an MJCF file (model `mjx`)    | the shipped `assets/psm_pair.xml` |
| `ports`        | `[[x, y, z], [x, y, z]]`, m   | the file's port bodies          |
| `prediction`   | `"point"` or `"capsule"`      | `"point"`                       |
| `sample_every` | ticks between MJX samples     | `core.mjx_arms.DEFAULT_SAMPLE_EVERY` |
| `actuated`     | `true`: position servos stepped by `mjx.step` (model `mjx`) | `false`  |
| `substeps`     | `mjx.step` calls a sample (`actuated`) | `sample_every` (one a tick) |

Host-side and light: validating a table imports neither JAX nor MuJoCo; `ArmsConfig.build(tick)`
loads the model (and its own errors name the file). `point` arms add nothing to a row;
`mjx` arms add the volumetric columns and `arm_model`, `prediction`, `sample_every`,
`arms_file`, `arms_ports`; actuated ones also the tip-lag columns, `actuated` and `substeps`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, Optional

ARM_MODELS = ("point", "mjx")
PREDICTIONS = ("point", "capsule")
SAMPLE_EVERY = 10  # = core.mjx_arms.DEFAULT_SAMPLE_EVERY (not imported: that module loads JAX)


@dataclasses.dataclass(frozen=True)
class ArmsConfig:
    """A validated `[arms]` table (host-side; `build()` gives the `core.arms.ArmModel`)."""

    model: str = "point"
    file: Optional[str] = None
    ports: Optional[tuple] = None
    prediction: str = "point"
    sample_every: int = SAMPLE_EVERY
    actuated: bool = False
    substeps: Optional[int] = None

    def __post_init__(self):
        self.validate()

    def validate(self) -> "ArmsConfig":
        if self.model not in ARM_MODELS:
            raise ValueError(f"model = {self.model!r}: must be one of {', '.join(ARM_MODELS)}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction = {self.prediction!r}: must be one of {', '.join(PREDICTIONS)}")
        if not isinstance(self.actuated, bool):
            raise ValueError(f"actuated = {self.actuated!r}: must be true or false")
        if self.model == "point":
            bad = [k for k, v in (("prediction", self.prediction != "point"), ("file", self.file is not None),
                                  ("ports", self.ports is not None), ("actuated", self.actuated)) if v]
            if bad:
                raise ValueError(f"{bad[0]} = {getattr(self, bad[0])!r}: needs model = \"mjx\" (point arms have no shafts)")
        if self.file is not None and (not isinstance(self.file, (str, Path)) or not Path(self.file).is_file()):
            raise ValueError(f"file = {self.file!r}: must be an existing MJCF file")
        if self.ports is not None:
            ok = (isinstance(self.ports, (list, tuple)) and len(self.ports) == 2
                  and all(isinstance(p, (list, tuple)) and len(p) == 3 for p in self.ports)
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                          for p in self.ports for v in p))
            if not ok:
                raise ValueError(f"ports = {self.ports!r}: must be two points [[x, y, z], [x, y, z]] in metres")
            object.__setattr__(self, "ports", tuple(tuple(float(v) for v in p) for p in self.ports))
        every = self.sample_every
        if isinstance(every, bool) or not isinstance(every, int) or not 1 <= every <= 100_000:
            raise ValueError(f"sample_every = {every!r}: must be an integer in [1, 100000] (ticks)")
        if self.substeps is not None:
            if not self.actuated:
                raise ValueError(f"substeps = {self.substeps!r}: needs actuated = true (only servos are stepped)")
            if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or not 1 <= self.substeps <= 100_000:
                raise ValueError(f"substeps = {self.substeps!r}: must be an integer in [1, 100000] (mjx.step calls a sample)")
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "ArmsConfig":
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; known keys: {', '.join(known)}")
        return cls(**values)

    def spec(self) -> dict:
        """The table as a sweep cell's spec holds it: every key set, and `actuated` only where
        true (so that the cells of kinematic MJX arms keep their ids)."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if v is not None and not (k == "actuated" and not v)}

    def build(self, tick: float):
        """The arm model (`core.arms.PointArms` or `core.mjx_arms.MjxArms`) for a simulator
        tick of `tick` s (the servos' time, where actuated); loads JAX and MuJoCo."""
        if self.model == "point":
            from .core.arms import PointArms

            return PointArms()
        from .core.mjx_arms import MjxArms

        return MjxArms.load(self.file, self.ports, prediction=self.prediction, sample_every=self.sample_every,
                            actuated=self.actuated, substeps=self.substeps, tick=tick)

    def columns(self) -> dict:
        """The row columns that say which arm model ran (none for point arms: their rows are
        the point model's, docs/model.md §8)."""
        if self.model == "point":
            return {}
        columns = {"arm_model": self.model, "prediction": self.prediction, "sample_every": self.sample_every,
                   "arms_file": str(self.file) if self.file is not None else "psm_pair.xml",
                   "arms_ports": str([list(p) for p in self.ports]) if self.ports is not None else "file"}
        if self.actuated:
            columns.update({"actuated": True, "substeps": self.substeps or self.sample_every})
        return columns
