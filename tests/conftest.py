"""Shared test set-up."""

import os
import sys
import types

import jax
import numpy as np
import pytest

# The commands' persistent compilation cache (bivo_jax.xla_cache) stays off in tests:
# every test compiles what it runs. tests/test_cli.py turns it on in a directory of its own.
os.environ["BIVO_XLA_CACHE_DIR"] = "off"
# Two CPU devices at least (bivo_jax.cpu_devices; before JAX starts), so that batches of
# 128 trials and more are split over devices, as on a machine of two cores or more.
os.environ.setdefault("BIVO_CPU_DEVICES", str(max(2, len(os.sched_getaffinity(0)))))


# The longest test files first (on 2 cores, in the CI run: test_sim.py ~430 s,
# test_deadlock_resolution.py and test_oracle_agreement.py ~225 s each, test_hysteresis.py
# ~150 s, test_shortcuts.py ~160 s, test_fingerprints.py ~140 s, test_bench.py ~120 s), in
# the order that pytest-xdist's `--dist loadfile` hands them to two workers in turns (the
# first and third to one, the second and fourth to the other), the short ones after them: the
# run then ends about when the longest file does. Only the order of the files changes; each
# file's tests keep theirs.
LONGEST_FIRST = ("test_sim.py", "test_deadlock_resolution.py", "test_oracle_agreement.py", "test_hysteresis.py",
                 "test_shortcuts.py", "test_fingerprints.py", "test_bench.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order within a file and among the short files stays


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. One pytest process
    compiles hundreds of shapes and configurations; kept all together, their code
    mappings pile up in the process for no benefit (modules rarely share shapes)."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="module")
def trials64():
    """64 pick-and-place trials of straight legs (`simkit.straight_pick_and_place`)."""
    from simkit import straight_pick_and_place

    return [straight_pick_and_place(i) for i in range(64)]


@pytest.fixture
def fake_api(monkeypatch):
    """Install a fake `bivo_jax.api` whose runner records its calls and returns rows."""
    from bivo_jax import status as st
    from bivo_jax.results import to_dataframe

    calls = []  # (RunConfig, progress) of each call

    def run_pick_and_place(config, progress):
        calls.append((config, progress))
        n = config.n_trials
        trial = np.arange(n)
        final = {
            "status": np.where(trial % 5 == 4, st.UNRESOLVED_DEADLOCK, st.OK),
            "end_tick": 20_000 + 100 * trial,
            "min_separation_m": np.full(n, 0.031),
            "planning_time_s": np.full(n, 0.2),
        }
        for key in ["velocity_adjustments", "adjustment_updates", "emergency_stops",
                    "path_recalculations", "collisions_arm_arm", "collisions_arm_env"]:
            final[key] = trial % 3
        final["unresolved_deadlocks"] = (final["status"] == st.UNRESOLVED_DEADLOCK).astype(int)
        return to_dataframe(final, config.params, seed=config.seed, trial_index=trial, scene=config.scene.name)

    module = types.ModuleType("bivo_jax.api")
    module.run_pick_and_place = run_pick_and_place
    monkeypatch.setitem(sys.modules, "bivo_jax.api", module)
    return calls
