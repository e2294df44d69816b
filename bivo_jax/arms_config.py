"""The `[arms]` table of a config: which arm model the trials run with (docs/arms.md).

| key            | values                        | default                         |
|----------------|-------------------------------|---------------------------------|
| `model`        | `"point"` or `"mjx"`          | `"point"` (docs/model.md)       |
| `file`         | an MJCF file (model `mjx`)    | the shipped `assets/psm_pair.xml` |
| `ports`        | `[[x, y, z], [x, y, z]]`, m   | the file's port bodies          |
| `prediction`   | `"point"` or `"capsule"`      | `"point"`                       |
| `sample_every` | ticks between MJX samples     | `core.mjx_arms.DEFAULT_SAMPLE_EVERY` |

Host-side and light: validating a table imports neither JAX nor MuJoCo; `ArmsConfig.build()`
loads the model (and its own errors name the file). `point` arms add nothing to a row;
`mjx` arms add the volumetric columns and `arm_model`, `prediction`, `sample_every`,
`arms_file`, `arms_ports`.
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

    def __post_init__(self):
        self.validate()

    def validate(self) -> "ArmsConfig":
        if self.model not in ARM_MODELS:
            raise ValueError(f"model = {self.model!r}: must be one of {', '.join(ARM_MODELS)}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction = {self.prediction!r}: must be one of {', '.join(PREDICTIONS)}")
        if self.model == "point" and (self.prediction != "point" or self.file is not None or self.ports is not None):
            bad = "prediction" if self.prediction != "point" else "file" if self.file is not None else "ports"
            raise ValueError(f"{bad} = {getattr(self, bad)!r}: needs model = \"mjx\" (point arms have no shafts)")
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
        return self

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "ArmsConfig":
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; known keys: {', '.join(known)}")
        return cls(**values)

    def build(self):
        """The arm model (`core.arms.PointArms` or `core.mjx_arms.MjxArms`); loads JAX and MuJoCo."""
        if self.model == "point":
            from .core.arms import PointArms

            return PointArms()
        from .core.mjx_arms import MjxArms

        return MjxArms.load(self.file, self.ports, prediction=self.prediction, sample_every=self.sample_every)

    def columns(self) -> dict:
        """The row columns that say which arm model ran (none for point arms: their rows are
        the point model's, docs/model.md §8)."""
        if self.model == "point":
            return {}
        return {"arm_model": self.model, "prediction": self.prediction, "sample_every": self.sample_every,
                "arms_file": str(self.file) if self.file is not None else "psm_pair.xml",
                "arms_ports": str([list(p) for p in self.ports]) if self.ports is not None else "file"}
