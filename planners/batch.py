"""Plan many legs: shortcuts in-process, OMPL work in a process pool (docs/model.md §4).

A trial's legs are known before it runs (homes, bowl, objects), so a sweep
plans them all up front. Most legs are a free straight segment and never
reach OMPL; `plan_batch` resolves those (and invalid endpoints) in the
calling process, then looks the rest up in the `PlanCache`, plans each
distinct remaining request once, and shares the answer between duplicates.

Each OMPL plan re-seeds OMPL from its own request seed, so an answer depends
on its request only: not on the worker count, the order in which workers pick
requests up, or what a worker planned before. Workers are started with the
`spawn` method, which is safe in a parent that already runs JAX threads
(`fork` is not), and end when their parent dies (`planners.workers`).
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing.pool
import os
from typing import NamedTuple, Sequence

from bivo_jax.progress import shared
from planners.cache import PlanCache, plan_key
from planners.legs import quick_codes, quick_result
from planners.settings import PlannerSettings, PlanResult
from planners.workers import spawn_pool


class PlanRequest(NamedTuple):
    """One leg to plan. bounds = (bounds_low, bounds_high); seed: integer >= 0."""

    start: Sequence[float]
    goal: Sequence[float]
    obstacles: Sequence
    bounds: tuple[Sequence[float], Sequence[float]]
    seed: int


def _as_request(i: int, req) -> PlanRequest:
    try:
        start, goal, obstacles, bounds, seed = req
        low, high = bounds
    except (TypeError, ValueError):
        raise ValueError(
            f"requests[{i}] = {req!r}: must be (start, goal, obstacles, (bounds_low, bounds_high), seed)"
        ) from None
    return PlanRequest(start, goal, tuple(obstacles), (low, high), seed)


def _by_scene(reqs: Sequence[PlanRequest]) -> dict[tuple, list[int]]:
    """Request indices grouped by the obstacles (the objects themselves) and bounds they share, in order."""
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(reqs):
        key = (tuple(map(id, r.obstacles)), tuple(map(float, r.bounds[0])), tuple(map(float, r.bounds[1])))
        groups.setdefault(key, []).append(i)
    return groups


def plan_job(job: tuple) -> tuple[int, PlanResult]:
    """One job of the pool, (index, request, settings) -> (index, result); module level so
    that `spawn` children can import it."""
    from planners.ompl_backend import plan_path

    index, req, settings = job
    return index, plan_path(req.start, req.goal, req.obstacles, req.bounds[0], req.bounds[1], settings, req.seed)


def plan_batch(
    requests: Sequence,
    settings: PlannerSettings | None = None,
    workers: int | None = None,
    cache: PlanCache | None = None,
    progress=True,
) -> list[PlanResult]:
    """Plan every request; results in request order.

    Args:
      requests: `PlanRequest`s or tuples (start, goal, obstacles, (bounds_low, bounds_high), seed).
      settings: one `PlannerSettings` for all requests (defaults if None).
      workers: OMPL processes (default os.cpu_count()); 1 plans in this process.
      cache: optional `PlanCache`; OMPL answers are read from and written to it.
      progress: True: a tqdm bar while OMPL works (never for shortcut-only batches); a
        `bivo_jax.progress.Progress`: the count of legs planned shown as its phase.
    """
    settings = settings if settings is not None else PlannerSettings()
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers = {workers!r}: must be None or an integer >= 1")
    reqs = [_as_request(i, r) for i, r in enumerate(requests)]
    results: list[PlanResult | None] = [None] * len(reqs)

    # 1. No OMPL needed: straight shortcuts and invalid endpoints, decided per scene at once.
    todo: dict[str, list[int]] = {}  # request key -> indices of identical requests
    for idx in _by_scene(reqs).values():
        first = reqs[idx[0]]
        codes = quick_codes([reqs[i].start for i in idx], [reqs[i].goal for i in idx], first.obstacles,
                            first.bounds[0], first.bounds[1], settings)
        for i, code in zip(idx, codes.tolist()):
            r = reqs[i]
            quick = quick_result(code, r.start, r.goal)
            if quick is not None:
                results[i] = quick
            else:
                key = plan_key(r.start, r.goal, r.obstacles, r.bounds[0], r.bounds[1], settings, r.seed)
                todo.setdefault(key, []).append(i)

    # 2. Cache hits.  3. Each distinct remaining request is planned once.
    pending: list[tuple[str, list[int]]] = []
    for key, idx in todo.items():
        hit = cache.get(key) if cache is not None else None
        if hit is None:
            pending.append((key, idx))
        else:
            for j in idx:
                results[j] = hit

    if pending:
        jobs = [(n, reqs[idx[0]], settings) for n, (_, idx) in enumerate(pending)]
        n_workers = min(workers or os.cpu_count() or 1, len(jobs))
        job_bar, bar = shared(progress), None
        if job_bar is None and progress:
            from tqdm import tqdm

            bar = tqdm(total=len(jobs), desc="planning (OMPL)", unit="leg")

        def planned(n: int) -> None:
            if job_bar is not None:
                job_bar.phase(f"planning (OMPL) {n}/{len(jobs)} legs")
            elif bar is not None:
                bar.update(1)

        planned(0)
        try:
            if n_workers == 1:
                for done, (n, res) in enumerate(map(plan_job, jobs), 1):
                    _deliver(n, res, pending, results, cache)
                    planned(done)
            else:
                with pool_use(n_workers) as pool:
                    for done, (n, res) in enumerate(pool.imap_unordered(plan_job, jobs, chunksize=1), 1):
                        _deliver(n, res, pending, results, cache)
                        planned(done)
        finally:
            if bar is not None:
                bar.close()
    return results  # type: ignore[return-value]


_POOLS: dict[int, multiprocessing.pool.Pool] = {}  # worker count -> this process's planner pool


def planner_pool(workers: int) -> multiprocessing.pool.Pool:
    """This process's pool of `workers` planner processes (`spawn`), started on first use and kept.

    A worker costs seconds to start (a fresh interpreter and its imports), and an orderly
    shutdown waits for every worker to finish starting and then to tear its interpreter
    down, so one pool serves every later batch and replanner of the process (`plan_batch`,
    `bivo_jax.api.HostReplanner`) and is never joined: `close_pools` terminates it, as
    `multiprocessing` does at exit.
    """
    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = spawn_pool(workers)
    return pool


@contextlib.contextmanager
def pool_use(workers: int):
    """`planner_pool(workers)` for one batch of work; terminated if the work is abandoned
    (an exception, an interrupt), so that no stale job keeps a worker of the next batch busy."""
    try:
        yield planner_pool(workers)
    except BaseException:
        close_pools()
        raise


def close_pools() -> None:
    """Terminate every planner pool (their work collected or abandoned); later calls start new ones."""
    while _POOLS:
        _POOLS.popitem()[1].terminate()


atexit.register(close_pools)  # at exit, before the interpreter tears down what Pool.__del__ needs


def _deliver(n: int, res: PlanResult, pending, results, cache: PlanCache | None) -> None:
    key, idx = pending[n]
    if cache is not None:
        cache.put(key, res)
    for j in idx:
        results[j] = res
