"""Shared test set-up."""

import os

import jax
import pytest

# The commands' persistent compilation cache (bivo_jax.xla_cache) stays off in tests:
# every test compiles what it runs. tests/test_cli.py turns it on in a directory of its own.
os.environ["BIVO_XLA_CACHE_DIR"] = "off"
# Two CPU devices at least (bivo_jax.cpu_devices; before JAX starts), so that batches of
# 128 trials and more are split over devices, as on a machine of two cores or more.
os.environ.setdefault("BIVO_CPU_DEVICES", str(max(2, len(os.sched_getaffinity(0)))))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. One pytest process
    compiles hundreds of shapes and configurations; kept all together, their code
    mappings pile up in the process for no benefit (modules rarely share shapes)."""
    yield
    jax.clear_caches()
