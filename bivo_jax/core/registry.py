"""The registries of the simulator's variants, by name (this module imports nothing, so host
code reads the names without a cycle; the entries are registered by the modules that
define them when `bivo_jax.core` is imported).

| registry             | entries                                  | registered by                        |
|----------------------|------------------------------------------|--------------------------------------|
| `VELOCITY_FUNCTIONS` | `velocity.VelocityFunction`, in order    | `velocity.register_velocity_function` |
| `MODELS`             | `coordination.CoordinationModel`         | `coordination.register_model`        |
"""

VELOCITY_FUNCTIONS: dict = {}  # the order is the index `SimParams.velocity_function` holds
MODELS: dict = {}
