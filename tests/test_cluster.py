"""sweeps.cluster: a sweep on a Ray cluster gives the rows of a local sweep, also when a worker
process dies mid-sweep or the driver is killed and the sweep rerun (issue 39).

The cluster is started by this module (`ray.init(num_cpus=2)`: a head and two worker
processes, on loopback) and shared by its tests. The simulation is
`sweeps.synthetic.synthetic_run_cell` (rows per (spec, trial), no simulator), so that what is
tested is the distribution of the parts, not the simulator. Without `--ray` Ray is never
imported.
"""

from __future__ import annotations

import functools
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from sweeps import cluster, runner
from sweeps.synthetic import synthetic_run_cell
from sweepkit import sigkill_once

REPO = Path(__file__).resolve().parents[1]


def sweep_doc(out, trials=8, chunk=2):
    return {"sweep": {"name": "c", "trials": trials, "chunk": chunk, "out": str(out)},
            "grid": {"model": ["vo", "independent"], "scenario": "double_intersection"}}


def local_rows(tmp_path, **kw) -> pd.DataFrame:
    config = runner.sweep_from_mapping(sweep_doc(tmp_path / "local", **kw), check_names=False)
    runner.run_sweep(config, run_cell=synthetic_run_cell, progress=False)
    return runner.load_results(config.out)


def assert_parts_once(config):
    """Every part of every cell on disk, each cell consolidated from them exactly once."""
    for cell in config.cells:
        names = sorted(p.name for p in (config.out / cell.cell_id).glob("part-*.parquet"))
        assert names == sorted(f"part-{lo}-{hi}.parquet" for lo, hi in runner.part_ranges(config.trials,
                                                                                           config.chunk))
    rows = runner.load_results(config.out)
    assert len(rows) == config.trials * len(config.cells) and not rows.duplicated(["cell_id", "trial"]).any()
    return rows


@pytest.fixture(scope="module")
def ray_address():
    ray = pytest.importorskip("ray")
    context = ray.init(num_cpus=2, include_dashboard=False)
    yield context.address_info["gcs_address"]
    ray.shutdown()


# ---- without a cluster ------------------------------------------------------------------------------


def test_run_table_and_task_options():
    doc = sweep_doc("unused")
    assert runner.sweep_from_mapping(doc, check_names=False).ray is None
    assert runner.sweep_from_mapping({**doc, "run": {"ray": "10.0.0.1:6379"}}, check_names=False).ray == "10.0.0.1:6379"
    with pytest.raises(ValueError, match=r"t.toml: unknown key 'workers' in \[run\]"):
        runner.sweep_from_mapping({**doc, "run": {"workers": 2}}, where="t.toml", check_names=False)
    with pytest.raises(ValueError, match="t.toml: ray = 1"):
        runner.sweep_from_mapping({**doc, "run": {"ray": 1}}, where="t.toml", check_names=False)
    # a GPU per task where the cluster has GPUs, else a CPU; a dying worker's task is retried
    gpu = cluster.task_options({"CPU": 32.0, "GPU": 2.0})
    cpu = cluster.task_options({"CPU": 16.0})
    assert gpu["num_gpus"] == 1 and "num_gpus" not in cpu and cpu["num_cpus"] == 1
    assert gpu["max_retries"] >= 1 and not gpu["retry_exceptions"]
    assert (cluster.task_slots({"CPU": 32.0, "GPU": 2.0}, gpu), cluster.task_slots({"CPU": 16.0}, cpu)) == (2, 16)


def test_rows_do_not_depend_on_the_order_parts_finish_in(tmp_path):
    class Reversed(runner.LocalExecutor):
        """Computes every part first, then hands them back last first."""

        def map(self, parts):
            yield from reversed(list(super().map(parts)))

    config = runner.sweep_from_mapping(sweep_doc(tmp_path / "rev"), check_names=False)
    result = runner.run_sweep(config, executor=Reversed(synthetic_run_cell), progress=False)
    assert (result.computed, result.trials_computed) == (2, 16)
    pd.testing.assert_frame_equal(assert_parts_once(config), local_rows(tmp_path))


def test_a_local_sweep_never_imports_ray(tmp_path):
    toml = tmp_path / "s.toml"
    toml.write_text(f'[sweep]\nname = "l"\ntrials = 4\nchunk = 2\nout = "{tmp_path / "out"}"\n'
                    '[grid]\nscenario = "double_intersection"\n')
    script = textwrap.dedent(f"""
        import sys
        from sweeps.runner import sweep_main
        from sweeps.synthetic import synthetic_run_cell
        assert sweep_main([{str(toml)!r}, "--no-progress"], run_cell=synthetic_run_cell) == 0
        assert "ray" not in sys.modules, "a local sweep imported ray"
    """)
    subprocess.run([sys.executable, "-c", script], cwd=REPO, check=True, timeout=120)


def free_port() -> int:
    """A loopback port nobody listens on (bound, then let go)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_file_sweep(tmp_path, run_table: str = "") -> Path:
    toml = tmp_path / "s.toml"
    toml.write_text(f'[sweep]\nname = "l"\ntrials = 4\nchunk = 2\nout = "{tmp_path / "out"}"\n'
                    f'[grid]\nscenario = "double_intersection"\n{run_table}')
    return toml


def test_an_address_nobody_listens_on_is_one_error_line(tmp_path, capsys, monkeypatch):
    """`--ray HOST:PORT` where no cluster answers: `error: --ray: <why>`, exit status 2, within
    `CONNECT_TIMEOUT_S`, and nothing computed; `[run] ray` is named with its file."""
    import time

    pytest.importorskip("ray")
    toml = one_file_sweep(tmp_path)
    for address, timeout in ((f"127.0.0.1:{free_port()}", 0.5), ("nowhere", 0.5)):
        monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", timeout)
        t0 = time.perf_counter()
        status = runner.sweep_main([str(toml), "--ray", address, "--no-progress"], run_cell=synthetic_run_cell)
        assert status == 2 and time.perf_counter() - t0 < timeout + 5.0
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and err.startswith("error: --ray: ") and "Traceback" not in err, err
        assert (address if address != "nowhere" else "'nowhere'") in err and out == "", (out, err)
        assert not (tmp_path / "out").exists()  # no output directory made either
    port = free_port()
    toml = one_file_sweep(tmp_path, f'[run]\nray = "127.0.0.1:{port}"\n')
    assert runner.sweep_main([str(toml), "--no-progress"], run_cell=synthetic_run_cell) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {toml}: [run] ray: no Ray cluster answers at 127.0.0.1:{port}"), err
    with pytest.raises(cluster.ClusterUnavailable, match="no Ray cluster answers"):
        with cluster.RayExecutor(f"127.0.0.1:{port}"):
            pass


def test_ray_not_installed_is_one_error_line(tmp_path):
    """`--ray` in a Python without Ray: `error: --ray: Ray is not installed …`, exit status 2,
    no traceback, nothing computed (Ray made unimportable in a process of its own)."""
    toml = one_file_sweep(tmp_path)
    script = textwrap.dedent(f"""
        import sys
        sys.modules["ray"] = None  # `import ray` raises ImportError
        from sweeps.runner import sweep_main
        from sweeps.synthetic import synthetic_run_cell
        sys.exit(sweep_main([{str(toml)!r}, "--ray", "--no-progress"], run_cell=synthetic_run_cell))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == ["error: --ray: Ray is not installed in this Python "
                                        "(pip install 'bivo_jax[ray]')"], proc.stderr
    assert proc.stdout == "" and not (tmp_path / "out").exists()


# ---- on the cluster ---------------------------------------------------------------------------------


def test_cluster_sweep_gives_the_local_rows(ray_address, tmp_path):
    config = runner.sweep_from_mapping(sweep_doc(tmp_path / "ray"), check_names=False)
    with cluster.RayExecutor(ray_address, run_cell=synthetic_run_cell) as executor:
        result = runner.run_sweep(config, executor=executor, progress=False)
    assert (result.computed, result.trials_computed, result.failed) == (2, 16, [])
    pd.testing.assert_frame_equal(assert_parts_once(config), local_rows(tmp_path))
    assert runner._read_json(runner.sweep_manifest_path(config.out, "c"))["runs"][-1]["complete"]


def test_a_failing_part_is_named_with_its_cell_and_trials(ray_address, tmp_path):
    doc = sweep_doc(tmp_path / "ray", trials=2)
    doc["grid"]["model"] = ["vo"]
    config = runner.sweep_from_mapping(doc, check_names=False)
    failing = functools.partial(synthetic_run_cell, delay_s=-1.0)  # time.sleep raises ValueError
    with cluster.RayExecutor(ray_address, run_cell=failing) as executor:
        with pytest.raises(runner.SweepError, match=rf"^{config.cells[0].cell_id}, trials \[0, 2\): ValueError"):
            runner.run_sweep(config, executor=executor, progress=False)
    assert not list(config.out.rglob("*.parquet"))


def test_a_worker_that_dies_has_its_task_retried(ray_address, tmp_path):
    marker = tmp_path / "crashed"
    config = runner.sweep_from_mapping(sweep_doc(tmp_path / "ray"), check_names=False)
    dying = functools.partial(synthetic_run_cell, crash_once=str(marker))  # the first task ends its process
    with cluster.RayExecutor(ray_address, run_cell=dying) as executor:
        result = runner.run_sweep(config, executor=executor, progress=False)
    assert marker.exists() and (result.computed, result.failed) == (2, [])
    pd.testing.assert_frame_equal(assert_parts_once(config), local_rows(tmp_path))


KILLED_DRIVER = textwrap.dedent(
    """
    import functools, sys
    from sweeps.runner import sweep_main
    from sweeps.synthetic import synthetic_run_cell
    sys.exit(sweep_main(sys.argv[1:], run_cell=functools.partial(synthetic_run_cell, delay_s=0.5)))
    """
)


def test_a_killed_driver_resumes_from_its_parts(ray_address, tmp_path):
    trials = 16
    out = tmp_path / "ray"
    toml = tmp_path / "c.toml"
    toml.write_text(f'[sweep]\nname = "c"\ntrials = {trials}\nchunk = 2\nout = "{out}"\n'
                    '[grid]\nmodel = ["vo", "independent"]\nscenario = "double_intersection"\n')
    config = runner.load_sweep(toml, check_names=False)
    # the driver: `bivo sweep FILE --ray ADDRESS` in a process of its own, killed once parts are written
    proc = subprocess.Popen([sys.executable, "-c", KILLED_DRIVER, str(toml), "--ray", ray_address, "--no-progress"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    sigkill_once(proc, lambda: list(out.glob("*/part-*.parquet")))
    written = {p: p.stat().st_mtime_ns for p in out.glob("*/part-*.parquet")}
    assert 1 <= len(written) < 2 * trials // 2 and runner.load_results(out).empty

    with cluster.RayExecutor(ray_address, run_cell=synthetic_run_cell) as executor:
        result = runner.run_sweep(config, executor=executor, progress=False)
    assert result.trials_computed == 2 * trials - 2 * len(written)  # the parts on disk are not computed again
    assert all(p.stat().st_mtime_ns == t for p, t in written.items())
    pd.testing.assert_frame_equal(assert_parts_once(config), local_rows(tmp_path, trials=trials))
