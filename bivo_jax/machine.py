"""The name a machine's results are filed under: "CPU (2 cores)", "GPU (H100)", ...

`bivo bench` files its figures in the docs section of that name, and a sweep cell's
manifest says with it (and the simulator's precision there) where the cell was computed.
"""

from __future__ import annotations

import os
import re
from typing import Optional


def machine_label(device_kind: Optional[str] = None, backend: Optional[str] = None,
                  cpu_count: Optional[int] = None) -> str:
    """"CPU (<cpu_count> cores)" on the CPU backend, else "GPU (<model>)" with the model read
    from the device kind ("NVIDIA H100 80GB HBM3" -> H100). Arguments left out are this
    process's: JAX's default device and backend, and `os.cpu_count()`."""
    if device_kind is None or backend is None:
        import jax

        device_kind = jax.devices()[0].device_kind if device_kind is None else device_kind
        backend = jax.default_backend() if backend is None else backend
    if backend == "cpu":
        return f"CPU ({cpu_count if cpu_count is not None else os.cpu_count() or 1} cores)"
    m = re.search(r"\b([A-Z]\d{2,4}[A-Za-z]?)\b", device_kind or "")
    return f"GPU ({m.group(1) if m else device_kind})"
