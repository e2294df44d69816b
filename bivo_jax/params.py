"""Algorithm parameters (docs/model.md §2): host-side, validated before anything compiles.

`Params` is a frozen dataclass that never enters `jit`. `Params.validate()`
raises a `ValueError` that names the field, the bad value and the allowed
range. The simulator turns a validated `Params` into tick counts and a small
pytree of dynamic arrays (see `bivo_jax.core.types.SimParams`).

| group      | fields                                                        |
|------------|---------------------------------------------------------------|
| motion     | v0, tau, step_speed, pause_time, max_time                     |
| prediction | detection_range, reset_point                                  |
| response   | velocity_function, slow_hysteresis, m, k_scale, safety_radius |
| deadlock   | deadlock_time, deadlock_box, deadlock_shape, max_replans,     |
|            | deadlock_escape, deadlock_resolution                          |
| metrics    | collision_distance                                            |
| task       | n_objects                                                     |
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

RESET_POINTS = ("first", "last")
SLOW_HYSTERESES = ("off", "encounter")  # docs/model.md §6.1
DEADLOCK_SHAPES = ("box", "sphere")
DEADLOCK_ESCAPES = ("retreat", "retreat_up", "none")  # docs/model.md §6.11
# docs/model.md §6.11: the thesis' rule, then those that resolve a goal inside the volume
DEADLOCK_RESOLUTIONS = ("thesis", "swap", "defer", "defer_swap")
SWAPPING_RESOLUTIONS = ("swap", "defer_swap")  # those in which a held arm may WAIT for a swapped leg


MAX_OBJECTS = 20  # n_objects at most (`Params.validate`)

# docs/model.md §6.13: named sets of Params values over the defaults (`bivo run --preset`).
# `thesis` is the thesis' rules (the defaults); `recommended` resolves the deadlocks they leave
# unresolved and ends the adjustment flip-flop (measured in docs/resolution.md).
PRESETS: dict[str, dict[str, Any]] = {
    "thesis": {},
    "recommended": {
        "deadlock_resolution": "defer_swap",
        "deadlock_shape": "sphere",
        "deadlock_box": 0.05,
        "deadlock_escape": "retreat_up",
        "slow_hysteresis": "encounter",
    },
}


def with_preset(values: Mapping[str, Any]) -> dict[str, Any]:
    """A [params] table with its `preset` key (a name of `PRESETS`, if any) replaced by the
    preset's values, under the table's own: a value given beside a preset wins."""
    values = dict(values)
    name = values.pop("preset", None)
    if name is None:
        return values
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"preset = {name!r}: must be one of {', '.join(PRESETS)}")
    return {**PRESETS[name], **values}

@dataclasses.dataclass(frozen=True)
class Params:
    """Every algorithm parameter of docs/model.md §2, SI units (m, s, m/s)."""

    v0: float = 0.32
    tau: float = 0.0005
    detection_range: float = 0.05
    safety_radius: float = 0.03
    pause_time: float = 0.5
    velocity_function: str = "natlog"
    reset_point: str = "first"
    slow_hysteresis: str = "off"
    m: float = 0.02
    k_scale: float = 1.0
    step_speed: float = 0.26
    deadlock_time: float = 0.125
    deadlock_box: float = 0.06
    deadlock_shape: str = "box"
    max_replans: int = 3
    deadlock_escape: str = "retreat"
    deadlock_resolution: str = "thesis"
    collision_distance: float = 0.02
    max_time: float = 120.0
    n_objects: int = 6

    # ---- derived quantities -------------------------------------------------
    @property
    def step_length(self) -> float:
        """S0 = v0 · τ (thesis eq. 3.5 writes V/τ; dimensionally it is V·τ)."""
        return self.v0 * self.tau

    @property
    def step_function_length(self) -> float:
        return self.step_speed * self.tau

    @property
    def pause_ticks(self) -> int:
        return int(round(self.pause_time / self.tau))

    @property
    def deadlock_ticks(self) -> int:
        return max(1, int(round(self.deadlock_time / self.tau)))

    @property
    def max_ticks(self) -> int:
        return int(round(self.max_time / self.tau))

    def replace(self, **changes: Any) -> "Params":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "Params":
        """Build from a mapping (a TOML table), rejecting unknown keys by name; integers
        given for float fields become floats (`coerce_value`)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {', '.join(unknown)}; "
                f"known parameters: {', '.join(sorted(known))}"
            )
        return cls(**{key: coerce_value(key, value) for key, value in values.items()}).validate()

    # ---- validation ---------------------------------------------------------
    def validate(self) -> "Params":
        """Check every field; return self so that calls can be chained."""

        def number(name: str, lo: float, hi: float, *, lo_open=True, hi_open=False):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} = {value!r}: must be a number")
            ok = math.isfinite(value)
            ok = ok and (value > lo if lo_open else value >= lo)
            ok = ok and (value < hi if hi_open else value <= hi)
            if not ok:
                left = "(" if lo_open else "["
                right = ")" if hi_open else "]"
                raise ValueError(f"{name} = {value!r}: allowed range is {left}{lo}, {hi}{right}")

        def integer(name: str, lo: int, hi: int):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} = {value!r}: must be an integer in [{lo}, {hi}]")
            if not lo <= value <= hi:
                raise ValueError(f"{name} = {value!r}: allowed range is [{lo}, {hi}]")

        def choice(name: str, options: tuple[str, ...]):
            value = getattr(self, name)
            if value not in options:
                raise ValueError(f"{name} = {value!r}: must be one of {', '.join(options)}")

        number("v0", 0.0, 10.0)
        number("tau", 0.0, 0.1)
        number("detection_range", 0.0, 1.0)
        number("safety_radius", 0.0, self.detection_range, hi_open=True)
        number("pause_time", 0.0, 60.0, lo_open=False)
        from .core.registry import VELOCITY_FUNCTIONS  # importing it registers the built-in ones (and loads JAX)

        choice("velocity_function", tuple(VELOCITY_FUNCTIONS))
        choice("reset_point", RESET_POINTS)
        choice("slow_hysteresis", SLOW_HYSTERESES)
        number("m", 0.0, 10.0)
        number("k_scale", 0.0, 100.0)
        if self.k_scale * (1.0 + self.m) <= 1.0:
            raise ValueError(
                f"k_scale = {self.k_scale!r}, m = {self.m!r}: k_scale * (1 + m) = "
                f"{self.k_scale * (1.0 + self.m)!r} must exceed 1 so that K > mu"
            )
        number("step_speed", 0.0, self.v0)
        number("deadlock_time", 0.0, 60.0)
        d = self.detection_range
        number("deadlock_box", d, d + 0.05, lo_open=False)
        choice("deadlock_shape", DEADLOCK_SHAPES)
        integer("max_replans", 1, 100)
        choice("deadlock_escape", DEADLOCK_ESCAPES)
        choice("deadlock_resolution", DEADLOCK_RESOLUTIONS)
        number("collision_distance", 0.0, 1.0, lo_open=False)
        number("max_time", 0.0, 3600.0)
        # 20: what the default table's object box holds 4 cm apart in every trial (0 of 3000 draws
        # fail to place 20; 2 of 200 fail for 22). A scene of its own is checked when a run starts
        # (`scene.check_placeable`).
        integer("n_objects", 1, MAX_OBJECTS)
        if self.max_ticks < 1:
            raise ValueError(f"max_time = {self.max_time!r}: shorter than one tick (tau = {self.tau!r})")
        return self


# Each field's kind as its annotation names it: "float", "int" or "str".
FIELD_KINDS = {f.name: f.type if isinstance(f.type, str) else f.type.__name__ for f in dataclasses.fields(Params)}


def coerce_value(name: str, value: Any) -> Any:
    """TOML writes 1 for 1.0: an integer given for a float field, as a float; any other
    value as it is (`Params.validate` judges it)."""
    if FIELD_KINDS.get(name) == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
