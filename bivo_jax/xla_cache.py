"""JAX's persistent compilation cache, for the commands that simulate.

`bivo run` and `bivo sweep` call `enable()` before they compile anything, so
that a later run of the same shapes loads the compiled simulator from disk
instead of compiling it again (on the 2-core CPU, ~15 s per batch shape against
under 2 s). A cached executable is the one XLA compiled for the same program,
shapes and backend, so no row depends on it. `bivo bench` leaves the cache off:
its compile times are meant to be cold.

Directory: `$BIVO_XLA_CACHE_DIR`, else `~/.cache/bivo_jax/xla`; set
`BIVO_XLA_CACHE_DIR=off` to compile every time. Entries that took under
`MIN_COMPILE_S` to compile are not stored. The directory is not pruned (an
entry is about 0.5 MB, one per batch shape and configuration); delete it at
will.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

ENV = "BIVO_XLA_CACHE_DIR"
OFF = ("off", "0", "none", "false")
MIN_COMPILE_S = 1.0


def cache_dir() -> Optional[Path]:
    """The cache directory `enable` would use, or None when `$BIVO_XLA_CACHE_DIR` turns it off."""
    value = os.environ.get(ENV)
    if value is not None and value.strip().lower() in OFF + ("",):
        return None
    return Path(value).expanduser() if value else Path.home() / ".cache" / "bivo_jax" / "xla"


def enable() -> Optional[Path]:
    """Point JAX's persistent compilation cache at `cache_dir()`; returns it (None: off)."""
    import jax

    directory = cache_dir()
    if directory is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return directory
