"""The `bivo` command, with bivo_jax.api replaced by a fake runner."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bivo_jax import cli
from bivo_jax.config import RunConfig
from bivo_jax.results import COLUMNS


def test_run_writes_files_and_prints_summary(tmp_path, fake_api, capsys):
    out = tmp_path / "out"
    code = cli.main(["run", "--trials", "10", "--seed", "4", "--velocity-function", "quadratic",
                     "--reset-point", "last", "--deadlock-resolution", "defer", "--objects", "2", "--out", str(out),
                     "--no-progress"])
    assert code == 0
    (config, progress), = fake_api
    assert progress is False
    assert (config.n_trials, config.seed, config.out) == (10, 4, out)
    assert (config.params.velocity_function, config.params.reset_point, config.params.deadlock_resolution,
            config.params.n_objects) == ("quadratic", "last", "defer", 2)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["status_counts.csv", "summary.csv", "trials.csv", "trials.parquet"]
    df = pd.read_parquet(out / "trials.parquet")
    assert len(df) == 10 and list(df.columns[: len(COLUMNS)]) == list(COLUMNS)
    assert (df["velocity_function"] == "quadratic").all() and (df["seed"] == 4).all()
    summary = pd.read_csv(out / "summary.csv")
    row = summary.set_index("metric").loc["completion_time_s"]
    assert row["n"] == 10 and row["mean"] == pytest.approx(10.0 + 0.05 * 4.5)
    counts = pd.read_csv(out / "status_counts.csv")
    assert counts.loc[0, "ok"] == 8 and counts.loc[0, "unresolved_deadlock"] == 2 and counts.loc[0, "timeout"] == 0
    text = capsys.readouterr().out
    for word in ["completion_time_s", "95% CI", "unresolved_deadlock", "trials.parquet", "wall time"]:
        assert word in text


def test_config_file_and_option_precedence(tmp_path, fake_api, monkeypatch):
    path = tmp_path / "c.toml"
    path.write_text('[params]\nvelocity_function = "step"\n[run]\nn_trials = 3\nseed = 9\n')
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "--config", str(path), "--trials", "6"]) == 0
    (config, progress), = fake_api
    assert progress is True
    assert config.n_trials == 6  # the option beats the file
    assert config.seed == 9 and config.params.velocity_function == "step"  # the file beats the defaults
    assert config.out == Path("runs/latest")
    assert (tmp_path / "runs" / "latest" / "trials.csv").exists()


def test_preset_lies_under_the_file_and_the_options(tmp_path, fake_api, monkeypatch):
    """--preset recommended gives PRESETS["recommended"]; the config file's [params] and the
    options given beat it, field by field (docs/model.md §6.13)."""
    from bivo_jax.params import PRESETS, Params

    path = tmp_path / "c.toml"
    path.write_text('[params]\nslow_hysteresis = "off"\n')
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "--preset", "recommended", "--no-progress", "--trials", "2"]) == 0
    assert cli.main(["run", "--preset", "recommended", "--config", str(path), "--no-progress", "--trials", "2",
                     "--deadlock-resolution", "swap"]) == 0
    (plain, _), (mixed, _) = fake_api
    assert plain.params == Params(**PRESETS["recommended"]) != Params()
    assert mixed.params == Params(**{**PRESETS["recommended"], "slow_hysteresis": "off",
                                     "deadlock_resolution": "swap"})


@pytest.mark.parametrize(
    "text, args, field",
    [
        ("[params]\nsafety_radius = 0.07\n", [], "safety_radius"),
        ("[params]\ndeadlock_box = 0.3\n", [], "deadlock_box"),
        ("[params]\ndeadlock_resolution = \"nudge\"\n", [], "deadlock_resolution"),
        ("[params]\npreset = \"nudge\"\n", [], "preset = 'nudge'"),
        ("[run]\nbogus = 1\n", [], "bogus"),
        ("", ["--objects", "0"], "n_objects"),
        ("", ["--trials", "0"], "n_trials"),
        ("[run]\ndevices = 0\n", [], "devices"),
        ("", ["--devices", "999"], "devices = 999"),
    ],
)
def test_bad_config_exits_2_with_one_line(tmp_path, fake_api, capsys, text, args, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code = cli.main(["run", "--config", str(path), "--out", str(tmp_path / "o"), *args])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert field in err and "Traceback" not in err
    assert not fake_api and not (tmp_path / "o").exists()


def test_console_entry_point_exit_code(tmp_path):
    """The installed `python -m bivo_jax.cli` path: exit status 2 and no traceback."""
    path = tmp_path / "bad.toml"
    path.write_text("[params]\nv0 = -1\n")
    proc = subprocess.run([sys.executable, "-m", "bivo_jax.cli", "run", "--config", str(path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and "v0" in proc.stderr and "Traceback" not in proc.stderr


def test_no_command_prints_help_and_exits_2(capsys):
    assert cli.main([]) == 2
    assert "run" in capsys.readouterr().err


def test_bad_choice_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "--velocity-function", "cubic"])
    assert info.value.code == 2
    assert "cubic" in capsys.readouterr().err


def run_script(script: str, env: dict, *args: str) -> dict:
    """Run `script` in a fresh Python process from the repository root; its last stdout line, as JSON."""
    import json

    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


CACHE_SCRIPT = """
import json, sys
import jax
import numpy as np
from bivo_jax import runner, xla_cache
from bivo_jax.params import Params
from sweeps.gpu_throughput import retreat_straight, vector_trials

assert str(xla_cache.enable()) == sys.argv[1]
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
arrs, scene = vector_trials(8, Params().n_objects, seed=4)
fin = runner.simulate(arrs, Params(), obstacles=scene.obstacles, replanner=retreat_straight, precision="float32")
print(json.dumps({"hits": events.count("/jax/compilation_cache/cache_hits"), "cpu_devices": jax.device_count("cpu"),
                  "rows": {k: np.asarray(v).tolist() for k, v in fin.items()}}))
"""


def test_compiled_simulator_comes_from_the_cache_in_a_second_process(tmp_path):
    """`xla_cache.enable()` (what `bivo run` and `bivo sweep` call): a second process
    loads the simulator's executables from the directory the first wrote, and its rows
    are the first's. The simulator gave the CPU the devices $BIVO_CPU_DEVICES asks for,
    though the script imported JAX first (JAX starts with the first operation)."""
    import os

    directory = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    env.update(BIVO_XLA_CACHE_DIR=str(directory), BIVO_CPU_DEVICES="3")

    def run():
        return run_script(CACHE_SCRIPT, env, str(directory))

    first = run()
    assert first["hits"] == 0 and any(directory.iterdir()) and first["cpu_devices"] == 3
    second = run()
    assert second["hits"] >= 1
    assert second["rows"] == first["rows"]


@pytest.mark.parametrize("value,expected", [("off", None), ("", None), ("OFF", None), ("/x/y", "/x/y")])
def test_cache_directory_follows_the_environment(monkeypatch, value, expected):
    from bivo_jax import xla_cache

    monkeypatch.setenv(xla_cache.ENV, value)
    assert (None if xla_cache.cache_dir() is None else str(xla_cache.cache_dir())) == expected
    monkeypatch.delenv(xla_cache.ENV)
    assert xla_cache.cache_dir() == Path.home() / ".cache" / "bivo_jax" / "xla"


@pytest.mark.parametrize("env, expected", [
    ({}, "cores"),
    ({"BIVO_CPU_DEVICES": "3"}, 3),
    ({"BIVO_CPU_DEVICES": "3", "JAX_NUM_CPU_DEVICES": "1"}, None),  # JAX's own setting wins
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}, None),
])
def test_cpu_device_count_follows_the_environment(monkeypatch, env, expected):
    import jax

    from bivo_jax import cpu_devices

    n = jax.device_count()  # JAX runs in this process from here on

    for key in ("BIVO_CPU_DEVICES", "JAX_NUM_CPU_DEVICES", "XLA_FLAGS"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert cpu_devices.wanted() == (cpu_devices.cores() if expected == "cores" else expected)
    assert cpu_devices.configure() in (None, n) and jax.device_count() == n  # JAX already runs: its devices stay


def test_vector_width_flag_only_on_avx512_and_never_over_the_users(monkeypatch, tmp_path):
    from bivo_jax import cpu_devices

    with_avx512, without = tmp_path / "a", tmp_path / "b"
    with_avx512.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512bw\n")
    without.write_text("processor\t: 0\nflags\t\t: fpu sse avx2 avx512_vnni\n")
    assert cpu_devices.host_has_avx512(str(with_avx512)) and not cpu_devices.host_has_avx512(str(without))
    assert not cpu_devices.host_has_avx512(str(tmp_path / "missing"))
    monkeypatch.setattr(cpu_devices, "host_has_avx512", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    assert cpu_devices.vector_width_flag() == "--xla_cpu_prefer_vector_width=512"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    assert cpu_devices.vector_width_flag() is None  # the user's width stays
    monkeypatch.setattr(cpu_devices, "host_has_avx512", lambda: False)
    monkeypatch.delenv("XLA_FLAGS")
    assert cpu_devices.vector_width_flag() is None


WIDTH_SCRIPT = """
import json, os
import numpy as np
from bivo_jax import runner
from bivo_jax.params import Params
from sweeps.gpu_throughput import retreat_straight, vector_trials

arrs, scene = vector_trials(203, Params().n_objects, seed=11)
fin = runner.simulate(arrs, Params(), obstacles=scene.obstacles, replanner=retreat_straight, precision="float64")
print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""),
                  "rows": {k: np.asarray(v).tolist() for k, v in fin.items()}}))
"""


def test_vector_width_changes_no_row():
    """The simulator's float64 rows are bit for bit the same with XLA's 256-bit vectors and
    with the 512-bit ones `bivo_jax` asks for on an AVX-512 host (203 trials: vector tails)."""
    import os

    from bivo_jax import cpu_devices

    if not cpu_devices.host_has_avx512():
        pytest.skip("the host lacks AVX-512: bivo_jax keeps XLA's vector width")

    def run(xla_flags):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        if xla_flags:
            env["XLA_FLAGS"] = xla_flags
        return run_script(WIDTH_SCRIPT, env)

    wide, narrow = run(None), run("--xla_cpu_prefer_vector_width=256")
    assert wide["flags"] == cpu_devices.VECTOR_WIDTH_FLAG and narrow["flags"] == "--xla_cpu_prefer_vector_width=256"
    rows = wide["rows"]
    assert set(rows["status"]) <= {1, 2, 3, 4, 5} and sum(rows["path_recalculations"]) > 0  # ended, with escapes
    assert wide["rows"] == narrow["rows"]


@pytest.mark.parametrize("value", ["0", "two", "-2"])
def test_bad_cpu_device_count_names_the_variable(monkeypatch, value):
    from bivo_jax import cpu_devices

    monkeypatch.delenv("JAX_NUM_CPU_DEVICES", raising=False)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setenv("BIVO_CPU_DEVICES", value)
    with pytest.raises(ValueError, match=r"\$BIVO_CPU_DEVICES"):
        cpu_devices.wanted()


def test_run_simulates_batches_of_one_size(monkeypatch):
    """`bivo run` splits its trials into the fewest batches of at most batch_size, and pads
    them all to the largest one's rows (one compiled program for the whole run)."""
    from bivo_jax import api

    calls, chunks = [], []

    def fake_cell(spec, *, trial_range, rows, chunk_ticks, **kw):
        calls.append((trial_range, rows))
        chunks.append(chunk_ticks)
        lo, hi = trial_range
        return pd.DataFrame({"trial": np.arange(lo, hi)})

    monkeypatch.setattr(api, "run_cell", fake_cell)
    df = api.run_pick_and_place(RunConfig(n_trials=10, batch_size=4, chunk_ticks=777), progress=False)
    assert calls == [((0, 3), 4), ((3, 6), 4), ((6, 10), 4)] and chunks == [777] * 3
    assert df["trial"].tolist() == list(range(10))
    calls.clear()
    api.run_pick_and_place(RunConfig(n_trials=9000), progress=False)
    assert calls == [((0, 3000), 3000), ((3000, 6000), 3000), ((6000, 9000), 3000)]


def test_run_default_batch_is_the_backends(monkeypatch):
    """Without batch_size, `bivo run` batches 4096 trials on the CPU and 131 072 per device
    on an accelerator, where a batch of 4096 would leave the device launch-bound."""
    import jax

    from bivo_jax import api

    assert api.default_batch("cpu") == api.default_batch("cpu", devices=1) == 4096
    monkeypatch.setattr(jax, "device_count", lambda backend=None: 4)  # an accelerator: per device it uses
    assert api.default_batch("gpu") == 4 * 131_072 and api.default_batch("gpu", devices=2) == 2 * 131_072
    monkeypatch.setattr(jax, "device_count", lambda backend=None: 1)
    assert api.default_batch("gpu") == api.default_batch("tpu") == 131_072
    calls = []

    def fake_cell(spec, *, trial_range, rows, **kw):
        calls.append((trial_range, rows))
        return pd.DataFrame({"trial": np.arange(*trial_range)})

    monkeypatch.setattr(api, "run_cell", fake_cell)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    api.run_pick_and_place(RunConfig(n_trials=200_000), progress=False)
    assert calls == [((0, 100_000), 100_000), ((100_000, 200_000), 100_000)]
    calls.clear()
    api.run_pick_and_place(RunConfig(n_trials=200_000, batch_size=4096), progress=False)
    assert len(calls) == 49 and {rows for _, rows in calls} == {4082}


@pytest.mark.parametrize("ticks, per_iteration, expected", [(None, 1, None), (777, 1, 777), (777, 4, 195), (1, 4, 1)])
def test_chunk_ticks_become_the_device_calls_iterations(monkeypatch, ticks, per_iteration, expected):
    from bivo_jax import api, batch, runner

    class Stop(Exception):
        pass

    seen = {}

    def fake_simulate(*args, chunk=None, rows=None, **kw):
        seen.update(chunk=chunk, rows=rows)
        raise Stop

    monkeypatch.setattr(runner, "simulate", fake_simulate)
    monkeypatch.setattr(batch.SimConfig, "motion_ticks", lambda self: per_iteration)
    with pytest.raises(Stop):
        api.run_cell({"scenario": "double_intersection"}, trial_range=(0, 3), rows=5, chunk_ticks=ticks)
    assert seen == {"chunk": expected, "rows": 5}
