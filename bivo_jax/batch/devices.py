"""The device call: `run_chunk`, up to `chunk` loop iterations, and the batch split over
devices.

| name                | what it does                                                       |
|---------------------|--------------------------------------------------------------------|
| `run_chunk`         | the jitted loop (`loop.chunk_state`); split over `SimConfig.devices` |
| `run_chunk_counted` | the same, also returning the iterations it ran (benchmarks)        |
| `place`, `batch_sharding` | a batch-major tree split over (or gathered onto) devices     |
| `_SplitLoop`        | one executable per device, dispatched from a thread each            |
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .loop import chunk_counted, chunk_state
from .schedule import SimConfig


BATCH_AXIS = "trials"


@functools.lru_cache(maxsize=None)
def _mesh(devices: int) -> jax.sharding.Mesh:
    available = jax.devices()
    if not 1 <= devices <= len(available):
        raise ValueError(f"SimConfig.devices = {devices!r}: JAX's default backend has {len(available)} device(s)")
    return jax.sharding.Mesh(np.array(available[:devices]), (BATCH_AXIS,))


def batch_sharding(devices: int) -> Optional[jax.sharding.NamedSharding]:
    """Batch rows split evenly over the first `devices` devices (None for one device)."""
    if devices <= 1:
        return None
    return jax.sharding.NamedSharding(_mesh(devices), jax.sharding.PartitionSpec(BATCH_AXIS))


def place(tree, devices: int):
    """`tree` (batch-major arrays: a State or a Task) split over `devices` devices, as the
    loop wants it; for one device, gathered onto the first if it lies on several. The
    batch must be a multiple of `devices`."""
    sharding = batch_sharding(devices)
    if sharding is not None:
        return jax.device_put(tree, sharding)
    leaf = jax.tree.leaves(tree)[0]
    on = getattr(leaf, "sharding", None)
    return tree if on is None or len(on.device_set) <= 1 else jax.device_put(tree, jax.devices()[0])


def _shard_limits(max_suspended, devices: int):
    """Each device's share of the suspended-trial limit: `max_suspended` is None (no limit),
    one number for the whole batch (split evenly, rounded up) or one per device."""
    if max_suspended is None:
        return np.full(devices, np.iinfo(np.int32).max, np.int32)
    m = np.asarray(max_suspended, np.int32)  # on the host: the split reads one per device call
    if m.ndim == 0:
        return np.full(devices, -(-m // devices), np.int32)
    if m.shape != (devices,):
        raise ValueError(f"max_suspended has shape {m.shape}: give one number, or one per device ({devices})")
    return m


def _device_rows(tree, n: int) -> list:
    """Each of the n devices' rows of a batch-major tree split over them (`place`), as
    single-device arrays: views of the tree's buffers, no copy."""
    leaves, treedef = jax.tree.flatten(place(tree, n))
    per_leaf = [[s.data for s in sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)] for x in leaves]
    return [jax.tree.unflatten(treedef, [p[d] for p in per_leaf]) for d in range(n)]


def _whole(parts: list, n: int):
    """The inverse of `_device_rows`: one batch-major tree split over n devices, no copy."""
    sharding = batch_sharding(n)
    leaves = [jax.tree.leaves(p) for p in parts]
    out = [jax.make_array_from_single_device_arrays((sum(ls[i].shape[0] for ls in leaves),) + leaves[0][i].shape[1:],
                                                    sharding, [ls[i] for ls in leaves])
           for i in range(len(leaves[0]))]
    return jax.tree.unflatten(jax.tree.structure(parts[0]), out)


def _on_device(tree, d: int):
    """A replicated (small) tree, or its abstract form, committed to device d."""
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[d])
    if all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(tree)):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type, sharding=dev), tree)
    return jax.device_put(tree, dev)


def _abstract_rows(tree, n: int, d: int):
    """Device d's rows of a batch-major tree split over n devices, as ShapeDtypeStructs."""
    dev = jax.sharding.SingleDeviceSharding(jax.devices()[d])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((x.shape[0] // n,) + x.shape[1:], x.dtype,
                                                       weak_type=getattr(x, "weak_type", False), sharding=dev), tree)


_POOL: dict = {}


def _each_device(fn, n: int) -> list:
    """[fn(0), ..., fn(n-1)], each in a thread of its own (in this thread's precision), so that
    the devices' compiles run side by side and no device waits for another's dispatch."""
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOL.get(n)
    if pool is None:
        pool = _POOL[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="bivo-device")
    x64 = jax.config.jax_enable_x64  # a thread starts with the global value, not this context's

    def one(d):
        with jax.enable_x64(x64):
            return fn(d)

    return list(pool.map(one, range(n)))


class _Compiled:
    """`_SplitLoop.lower(...).compile()` where the batch is split: one executable per device,
    called as the single-device one is, `(sp, tasks, state, chunk, max_suspended=None)`."""

    def __init__(self, compiled: list, counted: bool):
        self.compiled, self.counted = compiled, counted

    def __call__(self, sp, tasks, state, chunk, max_suspended=None):
        n = len(self.compiled)
        return _split_call(lambda d, *a: self.compiled[d](*a), n, self.counted, sp, tasks, state, chunk, max_suspended)

    def cost_analysis(self):
        return self.compiled[0].cost_analysis()  # every device's program is the same


class _Lowered:
    def __init__(self, lowered: list, counted: bool):
        self.lowered, self.counted = lowered, counted

    def compile(self) -> _Compiled:
        return _Compiled(_each_device(lambda d: self.lowered[d].compile(), len(self.lowered)), self.counted)


def _split_call(call, n: int, counted: bool, sp, tasks, state, chunk, max_suspended):
    """One device call per device on its own rows, dispatched from a thread each; the rows
    come back as one batch split over the n devices."""
    limits = _shard_limits(max_suspended, n)
    tasks_d, state_d = _device_rows(tasks, n), _device_rows(state, n)
    outs = _each_device(lambda d: call(d, _on_device(sp, d), tasks_d[d], state_d[d], chunk, np.int32(limits[d])), n)
    if counted:
        return jnp.max(jnp.stack([jax.device_put(i, jax.devices()[0]) for i, _ in outs])), _whole([s for _, s in outs], n)
    return _whole(outs, n)


def _split_args(sp, tasks, state, chunk, max_suspended=None) -> tuple:
    return sp, tasks, state, chunk, max_suspended


class _SplitLoop:
    """The device call: up to `chunk` loop iterations. With `cfg.devices` = n > 1 the batch
    (placed by `place`) is split over n devices, and each device runs an executable of its
    own on its rows, all n dispatched at once: every device's loop has its own slots, stops
    on its own and never waits for another's trials, so no row depends on the split.

    One executable per device, not one program partitioned over them (`shard_map`): on
    the CPU, where each device is a core, XLA ran the partitioned program's iteration about
    1.35 x slower than the same rows as one executable per device (docs/benchmarks.md).
    The price is a compile per device: compiled side by side, but an XLA compile already
    keeps about 1.5 cores busy, so on 2 cores the pair takes about 1.7 x one compile."""

    def __init__(self, fun, counted: bool):
        self.jitted = jax.jit(fun, static_argnames=("cfg",), donate_argnames=("state",))
        self.counted = counted
        functools.update_wrapper(self, fun)

    def __call__(self, cfg: SimConfig, *args):
        """(cfg, sp, tasks, state, chunk, max_suspended=None)."""
        n = cfg.devices
        if n <= 1:
            return self.jitted(cfg, *args)  # as given: an omitted max_suspended is another program
        one = dataclasses.replace(cfg, devices=1)
        return _split_call(lambda d, *a: self.jitted(one, *a), n, self.counted, *_split_args(*args))

    def lower(self, cfg: SimConfig, *args):
        """As `jax.jit(...).lower`; with the batch split, one lowering per device (of its rows),
        whose `compile()` compiles them side by side."""
        n = cfg.devices
        if n <= 1:
            return self.jitted.lower(cfg, *args)
        sp, tasks, state, chunk, _ = _split_args(*args)
        one = dataclasses.replace(cfg, devices=1)
        return _Lowered([self.jitted.lower(one, _on_device(sp, d), _abstract_rows(tasks, n, d),
                                           _abstract_rows(state, n, d), chunk, np.int32(0)) for d in range(n)],
                        self.counted)

    def _cache_size(self) -> int:
        return self.jitted._cache_size()


run_chunk = _SplitLoop(chunk_state, counted=False)
run_chunk.__doc__ = """run_chunk(cfg, sp, tasks, state, chunk, max_suspended=None) -> State

Up to `chunk` iterations (traced: any length, one compile); stops once no trial runs,
or once `max_suspended` trials (traced; default: no limit) wait for the host.

With `cfg.devices` > 1 the batch is split over that many devices (`place` it so),
each running its own loop (`_SplitLoop`); `max_suspended` is then one limit per device,
or one for the batch that each device takes an even share of.

A suspended trial's clock stands still, so where a call stops changes no row. The
state is donated."""

run_chunk_counted = _SplitLoop(chunk_counted, counted=True)
run_chunk_counted.__doc__ = """`run_chunk` that also returns the number of iterations it ran (for benchmarks;
split over devices: the most any device ran)."""
