"""Sweeps on a Ray cluster: `bivo sweep --ray [ADDRESS]`, or `[run] ray = "auto" | "<address>"`.

`RayExecutor` is an executor of `sweeps.runner.compute_cells`: each part of a cell (trials
[lo, hi) of one cell, `runner.compute_part`) is a Ray task, and the sweep's own process (Ray's
*driver*) writes each part as it comes back, with the local sweep's `runner.write_part`, in
whatever order the tasks finish. So the files are a local sweep's, a killed driver resumes from
the parts on disk, and the rows are those of a local run (rows depend on (spec, trial) only,
docs/model.md §11).

Tasks. A task asks for one GPU where the cluster has GPUs, else for one CPU (`task_options`).
The simulation runs in the task's process, and so does the part's OMPL planning, in one planner
process (`run_cell(workers=PLANNER_WORKERS)`). A task whose worker process dies is run again
(Ray's `max_retries`, `MAX_RETRIES`); an exception raised by run_cell is not retried (it would
be raised again) and fails its part, which `compute_cells` names with its cell. At most
`IN_FLIGHT` times as many tasks as the cluster can run at once are handed out, in the sweep's
order (the cluster's size is read again as parts finish, so nodes that join are used).

Each worker process turns JAX's persistent compilation cache on (`bivo_jax.xla_cache`, its
node's `$BIVO_XLA_CACHE_DIR`), so that only the first process of a node compiles a shape.
Ray is imported only here, and only by `check_reachable` or once a `RayExecutor` is entered:
a sweep without `--ray` never imports it.

Where Ray cannot be used (not installed, or nothing listens at the address within
`CONNECT_TIMEOUT_S`), `check_reachable` and `RayExecutor` raise `ClusterUnavailable`, which
`bivo sweep` prints as one line, `error: --ray: <why>`, with exit status 2, before it
computes anything.
"""

from __future__ import annotations

import functools
import socket
from typing import Any, Iterable, Iterator, Mapping

from sweeps import runner

MAX_RETRIES = 3
PLANNER_WORKERS = 1
IN_FLIGHT = 2
# Seconds to wait for the head's port to accept a connection before the sweep gives up on it.
CONNECT_TIMEOUT_S = 5.0
# Addresses that name no host (`ray.init`): the cluster this machine runs, or a new local one.
LOCAL_ADDRESSES = ("auto", "local")


class ClusterUnavailable(Exception):
    """Ray cannot run the sweep's parts: it is not installed, or no cluster answers at the address."""


def _host_port(address: str) -> tuple[str, int]:
    """(host, port) of "HOST:PORT", "[IPV6]:PORT" or "ray://HOST:PORT"."""
    rest = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ClusterUnavailable(f"{address!r} is not a Ray cluster's address (HOST:PORT, or \"auto\")")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float | None = None) -> None:
    """Raise `ClusterUnavailable` unless Ray imports and, for an address with a host, its port
    accepts a TCP connection within `timeout_s` (None: `CONNECT_TIMEOUT_S`). Quick, where
    `ray.init` would wait much longer for an absent cluster."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ClusterUnavailable("Ray is not installed in this Python (pip install 'bivo_jax[ray]')") from None
    except Exception as exc:  # noqa: BLE001 - a broken installation: say what broke
        raise ClusterUnavailable(f"Ray does not import: {type(exc).__name__}: {exc}") from None
    if address in LOCAL_ADDRESSES:
        return
    host, port = _host_port(address)
    timeout_s = CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except socket.timeout:
        raise ClusterUnavailable(f"no Ray cluster answers at {address} (no connection within {timeout_s:g} s)") from None
    except OSError as exc:
        raise ClusterUnavailable(f"no Ray cluster answers at {address} ({exc.strerror or exc})") from None


@functools.cache
def _machine() -> str:
    return runner.computed_on()


def run_part(run_cell: runner.RunCell | None, cell: runner.Cell, lo: int, hi: int) -> tuple[Any, float, str | None]:
    """A task: trials [lo, hi) of `cell` in this (worker) process, as (rows, wall_s, machine):
    the machine and precision the simulator ran with here (None for a given run_cell: the cell
    manifest then names the driver's, as a local sweep does)."""
    if run_cell is not None:
        return (*runner.compute_part(run_cell, cell, lo, hi), None)
    from bivo_jax import api, xla_cache

    xla_cache.enable()
    run_cell = functools.partial(api.run_cell, workers=PLANNER_WORKERS)
    return (*runner.compute_part(run_cell, cell, lo, hi), _machine())


def task_options(resources: Mapping[str, float]) -> dict[str, Any]:
    """The Ray options of a part's task on a cluster of `resources` (`ray.cluster_resources()`)."""
    need = {"num_gpus": 1, "num_cpus": 1} if resources.get("GPU", 0) >= 1 else {"num_cpus": 1}
    return {**need, "max_retries": MAX_RETRIES, "retry_exceptions": False}


def task_slots(resources: Mapping[str, float], options: Mapping[str, Any]) -> int:
    """How many tasks of `options` the cluster runs at once (at least 1)."""
    kind = "GPU" if options.get("num_gpus") else "CPU"
    return max(1, int(resources.get(kind, 0) // (options.get("num_gpus") or options["num_cpus"])))


def describe(resources: Mapping[str, float], nodes: int) -> str:
    """One line on a cluster and its tasks, e.g. "1 node, 2 CPUs, 0 GPUs: 2 tasks of 1 CPU at once"."""
    options = task_options(resources)
    what = "1 GPU" if options.get("num_gpus") else "1 CPU"
    return (f"{nodes} node{'s' * (nodes != 1)}, {int(resources.get('CPU', 0))} CPUs, "
            f"{int(resources.get('GPU', 0))} GPUs: {task_slots(resources, options)} tasks of {what} at once")


class RayExecutor:
    """Parts as Ray tasks on the cluster at `address` ("auto": the one this machine runs, else a
    new local one; `ray.init`). A context manager: it connects on entry (unless this process
    is already connected) and disconnects on exit. run_cell: the simulation the tasks run,
    `bivo_jax.api.run_cell` unless given (it must be importable or picklable on the workers).
    """

    def __init__(self, address: str = "auto", *, run_cell: runner.RunCell | None = None):
        self.address, self.run_cell = address, run_cell
        self._connected = False

    def __enter__(self) -> RayExecutor:
        """Connect (raising `ClusterUnavailable` where Ray cannot be used) and print the cluster."""
        check_reachable(self.address)
        import ray

        if not ray.is_initialized():
            try:
                ray.init(address=None if self.address == "auto" else self.address)
            except Exception as exc:  # noqa: BLE001 - Ray's errors for a cluster it cannot join vary
                raise ClusterUnavailable(f"cannot join the Ray cluster at {self.address}: "
                                         f"{type(exc).__name__}: {' '.join(str(exc).split())}") from None
            self._connected = True
        self._task = ray.remote(run_part)
        nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
        print(f"ray {self.address}: {describe(ray.cluster_resources(), nodes)}", flush=True)
        return self

    def __exit__(self, *exc_info) -> None:
        if self._connected:
            import ray

            ray.shutdown()
            self._connected = False

    def map(self, parts: Iterable[runner.Part]) -> Iterator[tuple[runner.Part, Any]]:
        """Each part with its outcome (`runner.Outcome`), as the tasks finish. Closing the
        iterator cancels the tasks still running."""
        import ray

        parts = iter(parts)
        pending: dict[Any, runner.Part] = {}
        try:
            while True:
                resources = ray.cluster_resources()
                options = task_options(resources)
                while len(pending) < IN_FLIGHT * task_slots(resources, options):
                    part = next(parts, None)
                    if part is None:
                        break
                    pending[self._task.options(**options).remote(self.run_cell, *part)] = part
                if not pending:
                    return
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                part = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:  # run_cell raised: its exception
                    outcome = exc.cause if isinstance(exc.cause, Exception) else exc
                except ray.exceptions.RayError as exc:  # e.g. its worker died MAX_RETRIES + 1 times
                    outcome = exc
                yield part, outcome
        finally:
            for ref in pending:
                ray.cancel(ref)
