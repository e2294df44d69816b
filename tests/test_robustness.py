"""Bad input, lost output, corrupt files, orphaned workers, progress: what a user or a crash does.

Every bad input is refused before anything is computed, with one `error:` line that
names the file or option and the field (exit status 2); rows already computed are
never lost; a corrupt part, cell or plan-cache entry is named and computed again;
planner workers end with the process that started them.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bivo_jax import cli
from bivo_jax.config import load_config
from sweeps import runner
from sweeps.synthetic import synthetic_run_cell

REPO = Path(__file__).resolve().parents[1]


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


# ---- bad configs and options: refused before computing ----------------------------------------------

BAD_CONFIGS = [
    ("[scene]\nobstacles = [1, 2]\n", "obstacles"),
    ("[scene]\nboxes = [{ half_extents = [0.1, 0.1, 0.1] }]\n", "boxes[0]"),
    ("[scene]\nboxes = [{ center = [0, 0, 0], half_extents = [-0.1, 0.1, 0.1] }]\n", "boxes[0].half_extents"),
    ("[scene]\nspheres = [{ center = [0.1, 0, 0.3], radius = nan }]\n", "spheres[0].radius"),
    ("[scene]\nspheres = [{ center = [0.1, 0, 0.3], radius = -0.02 }]\n", "spheres[0].radius"),
    ("[scene]\nhomes = 3\n", "homes"),
    ("[scene]\nhomes = \"ab\"\n", "homes"),
    ("[scene]\nhomes = [[0.0, 0.1, 0.2], [0.0, 0.1, 0.2]]\n", "homes"),
    ("[scene]\nobject_spacing = \"x\"\n", "object_spacing"),
    ("[scene]\nobject_spacing = inf\n", "object_spacing"),
    ("[scene]\nname = 42\n", "name"),
    ("[scene]\nbowl = [1.0, 0.0, 0.1]\n", "bowl"),
    ("[scene]\nhomes = [[0.0, 0.1, 0.9], [0.0, -0.1, 0.2]]\n", "homes[0]"),
    ("[scene]\nobject_high = [0.1, 0.5, 0.033]\n", "object_high"),
    ("[scene]\nobject_low = [-0.05, -0.15, 0.0]\nobject_high = [0.10, 0.15, 0.0]\n", "n_objects"),  # in the table
    ("[scene]\nobject_low = [0.0, 0.0, 0.1]\nobject_high = [0.02, 0.02, 0.1]\n", "n_objects"),  # too small
]


@pytest.mark.parametrize("text, field", BAD_CONFIGS)
def test_bad_scene_is_refused_before_computing(tmp_path, fake_api, capsys, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert cli.main(["run", "--config", str(path), "--trials", "2", "--out", str(tmp_path / "o")]) == 2
    err = one_error_line(capsys)
    assert err.startswith(f"error: {path}: ") and f" {field}" in err
    assert not fake_api


def test_binary_config_names_the_file(tmp_path, fake_api, capsys):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00[params]\n")
    assert cli.main(["run", "--config", str(path)]) == 2
    assert one_error_line(capsys).startswith(f"error: {path}: not UTF-8") and not fake_api


def test_more_objects_than_the_table_holds_is_refused(tmp_path, fake_api, capsys):
    assert cli.main(["run", "--objects", "32", "--out", str(tmp_path / "o")]) == 2
    assert "n_objects = 32" in one_error_line(capsys) and not fake_api


def test_empty_boxes_list_replaces_the_table(tmp_path):
    path = tmp_path / "open.toml"
    path.write_text("[scene]\nboxes = []\n")
    assert load_config(path).scene.obstacles == ()
    path.write_text("[scene]\nspheres = [{ center = [0.1, 0.0, 0.3], radius = 0.02 }]\n")
    assert [type(o).__name__ for o in load_config(path).scene.obstacles] == ["Sphere"]


@pytest.mark.parametrize("kind", ["file", "unwritable"])
def test_run_output_is_checked_before_computing(tmp_path, fake_api, capsys, kind):
    out = tmp_path / "taken"
    if kind == "file":
        out.write_text("not a directory")
    else:
        out = Path("/proc/bivo-out")  # no directory can be made there, even by root
    assert cli.main(["run", "--trials", "2", "--out", str(out), "--no-progress"]) == 2
    assert one_error_line(capsys).startswith(f"error: --out: out = {out}: ") and not fake_api


def test_sweep_output_is_checked_before_computing(tmp_path, capsys):
    out = tmp_path / "taken"
    out.write_text("not a directory")
    toml = tmp_path / "s.toml"
    toml.write_text(f'[sweep]\nname = "s"\ntrials = 2\nout = "{out}"\n')
    assert runner.sweep_main([str(toml), "--no-progress"], run_cell=synthetic_run_cell) == 2
    assert one_error_line(capsys).startswith(f"error: {toml}: out = {out}: is an existing file")
    assert runner.sweep_main([str(toml), "--out", str(out)], run_cell=synthetic_run_cell) == 2
    assert one_error_line(capsys).startswith(f"error: --out: out = {out}: ")


def test_rows_survive_a_write_that_fails_after_computing(tmp_path, monkeypatch, fake_api, capsys):
    """Should the output directory go (here: become a file) while the trials run, the rows
    computed are written to a temporary directory that the error names."""
    fake = sys.modules["bivo_jax.api"]
    out = tmp_path / "out"
    compute = fake.run_pick_and_place

    def run_then_lose_the_directory(config, progress):
        df = compute(config, progress)
        out.rmdir()
        out.write_text("in the way")
        return df

    monkeypatch.setattr(fake, "run_pick_and_place", run_then_lose_the_directory)
    assert cli.main(["run", "--trials", "5", "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    saved = Path(re.search(r"they are in (\S+) instead", err).group(1))
    assert err.startswith(f"error: {out}: cannot write the results")
    rows = pd.read_parquet(saved / "trials.parquet")
    assert rows["trial"].tolist() == list(range(5)) and (saved / "summary.csv").exists()


# ---- corrupt sweep files and plan-cache entries ------------------------------------------------------


def sweep_doc(out, trials=6, chunk=3):
    return {"sweep": {"name": "c", "trials": trials, "chunk": chunk, "out": str(out)},
            "grid": {"model": ["vo", "independent"]}}


class Counting:
    """synthetic_run_cell, counting the (model, trial range) of each call."""

    def __init__(self):
        self.calls = []

    def __call__(self, spec, *, trial_range, progress=False):
        self.calls.append((spec["model"], tuple(trial_range)))
        return synthetic_run_cell(spec, trial_range=trial_range)


def rows_of(out) -> pd.DataFrame:
    return runner.load_results(out).sort_values(["cell_id", "trial"]).reset_index(drop=True)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_corrupt_part_is_shown_named_and_recomputed(tmp_path, capsys, damage):
    clean, out = tmp_path / "clean", tmp_path / "out"
    config = runner.sweep_from_mapping(sweep_doc(out), check_names=False)
    runner.run_sweep(runner.sweep_from_mapping(sweep_doc(clean), check_names=False), run_cell=Counting(),
                     progress=False)
    first = config.cells[0]
    # half a cell: its first part written, then (as a crash or a bad disk would) damaged
    runner.compute_cells(out, [first], 3, 3, executor=runner.LocalExecutor(Counting()))
    part = runner.part_path(out, first, 0, 3)
    data = bytearray(part.read_bytes())
    if damage == "truncate":
        del data[len(data) // 2:]
    else:  # the last byte of a column's data page: only the page's checksum can tell
        import pyarrow.parquet as pq

        group = pq.ParquetFile(part).metadata.row_group(0)
        column = next(group.column(i) for i in range(group.num_columns)
                      if group.column(i).path_in_schema == "min_separation_m")
        start = column.dictionary_page_offset if column.has_dictionary_page else column.data_page_offset
        data[start + column.total_compressed_size - 1] ^= 0xFF
    part.write_bytes(bytes(data))
    (out / f"{first.cell_id}.json").unlink()  # the cell is unfinished
    assert runner.cell_progress(out, first, 6, 3) == (0, 6)
    toml = tmp_path / "c.toml"
    toml.write_text(f'[sweep]\nname = "c"\ntrials = 6\nchunk = 3\n[grid]\nmodel = ["vo", "independent"]\n')
    assert runner.sweep_main([str(toml), "--out", str(out), "--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert f"0/6  {first.cell_id}" in listing and f"corrupt  {part}" in listing

    rec = Counting()
    runner.run_sweep(config, run_cell=rec, progress=False)
    assert f"warning: {part}: " in capsys.readouterr().err
    assert ("vo", (0, 3)) in rec.calls
    pd.testing.assert_frame_equal(rows_of(out), rows_of(clean))


def test_corrupt_finished_cell_is_refused_by_name_and_recomputed(tmp_path, capsys):
    out = tmp_path / "out"
    config = runner.sweep_from_mapping(sweep_doc(out), check_names=False)
    runner.run_sweep(config, run_cell=Counting(), progress=False)
    before = rows_of(out)
    cell = config.cells[1]
    parquet = out / f"{cell.cell_id}.parquet"
    parquet.write_bytes(parquet.read_bytes()[:-200])
    assert not runner.cell_finished(out, cell, 6)

    from bivo_jax import report

    assert report.report_main([str(out), "--out", str(tmp_path / "r"), "--resamples", "10"]) == 2
    assert one_error_line(capsys).startswith(f"error: {parquet}: ")

    rec = Counting()
    runner.run_sweep(config, run_cell=rec, progress=False)
    assert f"warning: {parquet}: " in capsys.readouterr().err
    assert rec.calls == []  # its parts are sound: the cell is joined again from them
    pd.testing.assert_frame_equal(rows_of(out), before)


def test_corrupt_plan_cache_entry_is_named_and_planned_again(tmp_path):
    from planners import PlanCache, plan_batch
    from bivo_jax.scene import Box

    wall = (Box((0.0, 0.0, 0.1), (0.02, 0.2, 0.1)),)
    request = ((-0.1, 0.0, 0.1), (0.1, 0.0, 0.1), wall, ((-0.3, -0.3, 0.0), (0.3, 0.3, 0.4)), 7)
    cache = PlanCache(tmp_path)
    (first,) = plan_batch([request], workers=1, cache=cache, progress=False)
    (entry,) = tmp_path.rglob("*.npz")
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0xFF
    entry.write_bytes(bytes(data))
    cache = PlanCache(tmp_path)
    with pytest.warns(RuntimeWarning, match=re.escape(str(entry))):
        (again,) = plan_batch([request], workers=1, cache=cache, progress=False)
    assert cache.corrupt == 1 and cache.writes == 1 and not again.cache_hit
    np.testing.assert_array_equal(again.path, first.path)
    fresh = PlanCache(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # stored again, sound
        (third,) = plan_batch([request], workers=1, cache=fresh, progress=False)
    assert third.cache_hit and fresh.hits == 1
    np.testing.assert_array_equal(third.path, first.path)


# ---- bivo report ----------------------------------------------------------------------------------------


def test_report_writes_a_new_directory_by_default(tmp_path, monkeypatch, capsys):
    results = tmp_path / "results"
    runner.run_sweep(runner.sweep_from_mapping(sweep_doc(results), check_names=False), run_cell=Counting(),
                     progress=False)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs" / "report").mkdir(parents=True)
    from bivo_jax import report

    assert report.report_main([str(results), "--resamples", "10"]) == 0
    (made,) = (tmp_path / "runs" / "reports").iterdir()
    assert (made / "report.md").exists() and not list((tmp_path / "docs" / "report").iterdir())


# ---- workers end with their parent ------------------------------------------------------------------------

PARENT = textwrap.dedent(
    """
    from bivo_jax.scene import Box
    from planners import plan_batch
    wall = (Box((0.0, 0.0, 0.1), (0.02, 0.2, 0.1)),)  # legs behind a wall: OMPL, in a pool of two
    plan_batch([((-0.1, 0.0, 0.1), (0.1, 0.0, 0.1), wall, ((-0.3, -0.3, 0.0), (0.3, 0.3, 0.4)), seed)
                for seed in range(2000)], workers=2, progress=False)
    """
)


def children(pid: int) -> set[int]:
    """The live processes whose parent is `pid` (Linux /proc)."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(stat.parent.name))
    return out


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def test_workers_end_when_their_parent_is_killed():
    """A parent planning legs in a pool of two workers, killed: both workers end. (The
    replanner's executor gets the same `planners.workers.end_with_parent`.)"""
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=REPO, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        workers: set[int] = set()

        def two_workers():
            workers.update(p for p in children(parent.pid) if b"spawn_main" in cmdline(p))
            return len(workers) >= 2 and all(alive(p) for p in workers)

        wait_until(two_workers, 120, "the pool's workers did not start")
        time.sleep(1.0)  # the pool's at work
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    wait_until(lambda: not any(alive(p) for p in workers), 60, f"workers {workers} outlived their parent")
