"""Planner process pools whose workers end when the process that started them dies.

A pool's workers are `spawn`ed (safe in a parent that already runs JAX threads;
`fork` is not). Each starts a daemon thread that watches its parent's pid: when
the parent is gone (killed with SIGKILL included, when no clean-up code runs)
the worker is reparented, `os.getppid()` changes, and the worker exits within
`WATCH_S` seconds of finishing the plan it is in. Without this a killed sweep
leaves its planner processes running.

| name           | what it starts                                                  |
|----------------|-----------------------------------------------------------------|
| `spawn_pool`   | a `multiprocessing.Pool` (`planners.batch.planner_pool`: legs and replans) |
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time

WATCH_S = 0.5  # how often a worker looks at its parent


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(WATCH_S)
    os._exit(1)  # the parent is gone: nobody wants the answers


def end_with_parent(parent: int) -> None:
    """Pool initializer: exit when the process `parent` (the pool's owner) is gone."""
    if os.getppid() != parent:  # it died while this worker was starting
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="bivo-parent-watch", daemon=True).start()


def spawn_pool(processes: int) -> multiprocessing.pool.Pool:
    """A `spawn` `multiprocessing.Pool` of `processes` workers that end with this process."""
    ctx = multiprocessing.get_context("spawn")
    return ctx.Pool(processes=processes, initializer=end_with_parent, initargs=(os.getpid(),))
