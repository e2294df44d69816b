"""One JAX CPU device per core, so that a CPU batch is split over the cores.

JAX's CPU backend has one device by default, and XLA runs most of one device's
simulator loop on one core. With one device per core, `runner.simulate` splits
the batch over them (`batch.batch_sharding`), each core running its own loop on
its own rows; no row depends on the split (docs/model.md §11).

`bivo_jax.runner`, the module every simulator run goes through, calls
`configure()` on import, before any JAX operation; the host-side modules
(`scene`, `params`, `io`, ...) leave JAX unimported. It sets JAX's
`jax_num_cpu_devices` to `$BIVO_CPU_DEVICES`, else to the cores this process may
run on. It leaves JAX alone where the count is already chosen
(`$JAX_NUM_CPU_DEVICES`, or `--xla_force_host_platform_device_count` in
`$XLA_FLAGS`) or where JAX's backends are already running (JAX was used before
`bivo_jax.runner` was imported): the CPU then has the devices JAX gave it. GPU
and TPU backends are not affected.

On a host with AVX-512, `configure()` also adds `--xla_cpu_prefer_vector_width=512` to
`$XLA_FLAGS` (XLA's CPU compiler otherwise keeps to 256-bit vectors), unless `$XLA_FLAGS`
already sets that width: the simulator's loop is elementwise over the trials, and on the
2-core AVX-512 machine it ran faster with 512-bit vectors in every round measured
(`docs/benchmarks.md`, the optimisation log). The width changes no row
(`tests/test_cli.py`, and the whole suite runs with it). It has an effect only where
XLA has not read its flags yet, i.e. before JAX compiles anything.
"""

from __future__ import annotations

import os
from typing import Optional

ENV = "BIVO_CPU_DEVICES"
VECTOR_WIDTH_FLAG = "--xla_cpu_prefer_vector_width=512"


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def wanted() -> Optional[int]:
    """The CPU device count `configure` would set, or None where it leaves JAX's choice."""
    if "JAX_NUM_CPU_DEVICES" in os.environ or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    value = os.environ.get(ENV, "").strip()
    if not value:
        return cores()
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"${ENV} = {value!r}: must be a positive whole number of CPU devices")
    return n


def host_has_avx512(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True where the host's processor reports AVX-512 (the `avx512f` flag; False where unknown)."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def vector_width_flag() -> Optional[str]:
    """The XLA flag `configure` adds to `$XLA_FLAGS`: 512-bit vectors on an AVX-512 host,
    None where the host lacks AVX-512 or `$XLA_FLAGS` already sets the width."""
    if "xla_cpu_prefer_vector_width" in os.environ.get("XLA_FLAGS", ""):
        return None
    return VECTOR_WIDTH_FLAG if host_has_avx512() else None


def configure() -> Optional[int]:
    """Give JAX's CPU backend `wanted()` devices if it has not started; returns that count, or None
    where JAX keeps its own (a running backend keeps its devices; asking it for the count
    it already has is not an error)."""
    import jax

    flag = vector_width_flag()
    if flag is not None:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
    n = wanted()
    if n is None:
        return None
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # JAX's backends already run: keep the devices they have
        return None
    return n
