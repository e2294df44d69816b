"""Two or more versions of the simulator timed side by side, in one process.

    python -m sweeps.compare_sims 4c2d588 HEAD WORKTREE [--batch 10000] [--rounds 20] [--iters 100]

Each version is the `bivo_jax` package at a git revision (`WORKTREE`: as it is on disk),
loaded as a package of its own (`bivo_jax._v{i}`, without its `__init__`'s API imports),
so a version brings its own simulator, parameters and tasks: the one-file simulator
(`sim.py`) of older revisions, or the `core` and `batch` packages. Every version runs
the same default pick-and-place trials (`bench.build_trials`, repeated up to the batch
size): its `run_chunk` is compiled, warmed for `--warm` iterations, then timed in
`--rounds` rounds of `--iters` iterations from that same state, the versions taking
turns round by round, so that a slow spell of the machine falls on all of them.
Output: per version, the median and the smallest ms per iteration, and every round.

On the 2-core CPU, rounds of one executable spread widely when XLA runs it on both
cores (1.6–2.8 ms at B = 10^4 on 2026-12-17) and far less on one (`taskset -c 1
python -m sweeps.compare_sims ...`: 3.1–3.5 ms): compare medians of many rounds, and
prefer one core for changes of a few per cent.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import types

import jax
import jax.numpy as jnp

WORKTREE = "WORKTREE"


def load_version(rev: str, tmp: str, i: int) -> types.SimpleNamespace:
    """The simulator of `bivo_jax` at git revision `rev`, loaded as package `bivo_jax._v{i}`:
    its SimParams, Params, to_device_tasks, SimConfig, init_batch, place and run_chunk."""
    import bivo_jax

    root = os.path.dirname(os.path.dirname(os.path.abspath(bivo_jax.__file__)))
    dest = os.path.join(tmp, f"_v{i}")
    if rev == WORKTREE:
        shutil.copytree(os.path.join(root, "bivo_jax"), dest, ignore=shutil.ignore_patterns("__pycache__"))
    else:
        archive = os.path.join(tmp, f"_v{i}.tar")
        try:
            subprocess.run(["git", "archive", "-o", archive, rev, "bivo_jax"], cwd=root, check=True,
                           capture_output=True, text=True)
        except subprocess.CalledProcessError as e:
            raise SystemExit(f"revision {rev!r}: git archive failed: {e.stderr.strip()}") from None
        with tarfile.open(archive) as tar:
            tar.extractall(os.path.join(tmp, f"_x{i}"), filter="data")
        shutil.move(os.path.join(tmp, f"_x{i}", "bivo_jax"), dest)
    with open(os.path.join(dest, "__init__.py"), "w") as fh:
        fh.write("")  # the package's modules only: no device configuration, no API imports
    name = f"bivo_jax._v{i}"
    spec = importlib.util.spec_from_file_location(name, os.path.join(dest, "__init__.py"),
                                                  submodule_search_locations=[dest])
    sys.modules[name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sys.modules[name])
    if os.path.isdir(os.path.join(dest, "batch")):
        sim, data = importlib.import_module(f"{name}.batch"), importlib.import_module(f"{name}.core.types")
    else:
        sim = data = importlib.import_module(f"{name}.sim")
    return types.SimpleNamespace(SimParams=data.SimParams, Params=importlib.import_module(f"{name}.params").Params,
                                 **{k: getattr(sim, k) for k in ("to_device_tasks", "SimConfig", "init_batch", "place",
                                                                 "run_chunk")})


def prepare(version, arrs, b: int, dtype, iters: int, warm: int, devices: int = 1):
    """(compiled run_chunk, params, tasks, warm state) of one version on the batch of b rows,
    split over `devices` devices (`SimConfig.devices`, the version's `place`)."""
    import dataclasses

    from bivo_jax.scene import DEFAULT_SCENE, Box, Sphere

    obstacles = DEFAULT_SCENE.obstacles
    sp = version.SimParams.build(version.Params(), [o for o in obstacles if isinstance(o, Box)],
                                 [o for o in obstacles if isinstance(o, Sphere)], dtype)
    tasks = version.to_device_tasks(arrs, dtype, arrs.legs_pts.shape[2] + 2)
    cfg = dataclasses.replace(version.SimConfig(mode=arrs.mode), devices=devices)
    state = version.init_batch(tasks, sp, cfg.mode)
    idx = jnp.arange(b) % arrs.n_trials
    tasks = version.place(jax.tree.map(lambda x: x[idx], tasks), devices)
    state = version.place(jax.tree.map(lambda x: x[idx], state), devices)
    compiled = version.run_chunk.lower(cfg, sp, tasks, state, iters).compile()
    state = jax.block_until_ready(compiled(sp, tasks, state, warm))
    return compiled, sp, tasks, state


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sweeps.compare_sims", description=__doc__.splitlines()[0])
    parser.add_argument("revisions", nargs="+", help=f"git revisions of bivo_jax, or {WORKTREE}")
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--precision", choices=("float32", "float64"), default="float64")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--iters", type=int, default=100, help="iterations per round (default 100)")
    parser.add_argument("--warm", type=int, default=300, help="iterations before the rounds (default 300)")
    parser.add_argument("--unique", type=int, default=2000, help="distinct trials built (default 2000)")
    parser.add_argument("--devices", type=int, default=1,
                        help="devices the batch is split over (SimConfig.devices; default 1; on the CPU one per core)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.iters < 1:
        parser.error("--rounds and --iters must be positive")
    from bivo_jax import bench, cpu_devices

    cpu_devices.configure()  # the versions are loaded without `bivo_jax.runner`, which configures it

    with jax.enable_x64(args.precision == "float64"), tempfile.TemporaryDirectory() as tmp:
        _, arrs, _ = bench.build_trials(min(args.batch, args.unique))
        runs = [prepare(load_version(rev, tmp, i), arrs, args.batch, jnp.dtype(args.precision), args.iters, args.warm,
                        args.devices)
                for i, rev in enumerate(args.revisions)]
        times = [[] for _ in runs]
        for _ in range(args.rounds):
            for i, (compiled, sp, tasks, state) in enumerate(runs):
                start = jax.tree.map(lambda x: x.copy(), state)  # run_chunk donates its state
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(sp, tasks, start, args.iters))
                times[i].append((time.perf_counter() - t0) / args.iters * 1e3)
    print(f"device {jax.devices()[0].device_kind} x {args.devices}, B = {args.batch}, {args.precision}, {args.rounds} rounds of "
          f"{args.iters} iterations after {args.warm}")
    for rev, t in zip(args.revisions, times):
        print(f"{rev:12s} median {statistics.median(t):6.3f}  min {min(t):6.3f} ms/iteration   rounds "
              + " ".join(f"{x:.2f}" for x in t))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
