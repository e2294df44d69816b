"""Shared test set-up."""

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. One pytest process
    compiles hundreds of shapes and configurations; kept all together, their code
    mappings pile up in the process for no benefit (modules rarely share shapes)."""
    yield
    jax.clear_caches()
