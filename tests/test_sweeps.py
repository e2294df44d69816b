"""sweeps: grids of cells, atomic parts, resuming, a sweep killed with SIGKILL, the thesis sweep files.

The simulation is `sweeps.synthetic.synthetic_run_cell` (deterministic rows per
(spec, trial), no simulator), wrapped to record what it was asked.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

import sweeps
from sweeps import runner
from sweeps.synthetic import synthetic_run_cell
from sweepkit import sigkill_once

REPO = Path(__file__).resolve().parents[1]


class Recorder:
    """A run_cell that records (cell model, trial range) and delegates to the synthetic one."""

    def __init__(self, fail_on=None):
        self.calls: list[tuple[str, tuple[int, int]]] = []
        self.fail_on = fail_on

    def __call__(self, spec, *, trial_range, progress):
        self.calls.append((spec["model"], tuple(trial_range)))
        if self.fail_on is not None and self.fail_on(spec, trial_range):
            raise RuntimeError("simulated failure")
        return synthetic_run_cell(spec, trial_range=trial_range, progress=progress)


def grid_config(out, trials=10, chunk=4, **grid):
    doc = {
        "sweep": {"name": "t", "trials": trials, "chunk": chunk, "out": str(out)},
        "grid": grid or {"model": ["vo", "independent"], "velocity_function": ["step", "natlog"]},
    }
    return runner.sweep_from_mapping(doc, where="test.toml")


def sorted_rows(df: pd.DataFrame) -> pd.DataFrame:
    return df.sort_values(["cell_id", "trial"], kind="mergesort").reset_index(drop=True)


# ---- cells and sweep files ----------------------------------------------------------------------


def test_grid_cross_product_and_cell_ids():
    config = grid_config("unused")
    assert len(config.cells) == 4
    combos = [(c.spec["model"], c.spec["params"]["velocity_function"]) for c in config.cells]
    assert combos == [("vo", "step"), ("vo", "natlog"), ("independent", "step"), ("independent", "natlog")]
    ids = [c.cell_id for c in config.cells]
    assert len(set(ids)) == 4
    # The id is a readable slug of the non-default values plus a hash; the spec has every Params field.
    assert ids[0].startswith("pick_and_place-vo-s0-velocity_function=step-")
    assert ids[1].startswith("pick_and_place-vo-s0-") and "velocity_function" not in ids[1]  # natlog is the default
    assert set(config.cells[0].spec["params"]) == set(runner.PARAM_FIELDS)
    assert config.cells[0].key["params"] == {"velocity_function": "step"}
    # Stable: the same grid point gives the same id; an explicit default is the same cell as an implicit one;
    # 1 and 1.0 for a float field are the same cell; another value is another cell.
    assert grid_config("x").cells[0].cell_id == ids[0]
    implicit = runner.make_cell("vo", "pick_and_place", 0, {}, {})
    explicit = runner.make_cell("vo", "pick_and_place", 0, {"velocity_function": "natlog", "v0": 0.32}, {})
    assert implicit.cell_id == explicit.cell_id == ids[1]
    assert runner.make_cell("vo", "deadlock", 0, {"max_time": 100}, {}).cell_id == \
        runner.make_cell("vo", "deadlock", 0, {"max_time": 100.0}, {}).cell_id
    assert runner.make_cell("vo", "pick_and_place", 1, {}, {}).cell_id != ids[1]
    assert runner.make_cell("vo", "pick_and_place", 0, {}, {"max_iterations": 10}).cell_id != ids[1]


def test_cell_id_hashes_every_planner_setting_with_its_default():
    """The id hashes the resolved PlannerSettings, so a planner default that changes gives new ids
    (old rows are never mixed with new), while an explicit default is the same cell as none."""
    from planners import PlannerSettings

    default = runner.make_cell("vo", "pick_and_place", 0, {}, {})
    assert set(default.spec["planner"]) == {f.name for f in dataclasses.fields(PlannerSettings)}
    assert default.spec["planner"]["rewiring"] == PlannerSettings().rewiring and default.key["planner"] == {}
    explicit = runner.make_cell("vo", "pick_and_place", 0, {}, {"rewiring": PlannerSettings().rewiring,
                                                                 "cost_factor": PlannerSettings().cost_factor})
    assert explicit.cell_id == default.cell_id and "planner" not in default.cell_id
    other = "k_nearest" if PlannerSettings().rewiring == "radius" else "radius"
    changed = runner.make_cell("vo", "pick_and_place", 0, {}, {"rewiring": other})
    assert changed.cell_id != default.cell_id and changed.key["planner"] == {"rewiring": other}
    assert "-planner-" in changed.cell_id
    # 2 and 2.0 for a float field are one cell (also for range, whose default is None);
    # inf is a valid cost_factor and hashes.
    for field in ("cost_factor", "range"):
        assert runner.make_cell("vo", "pick_and_place", 0, {}, {field: 2}).cell_id == \
            runner.make_cell("vo", "pick_and_place", 0, {}, {field: 2.0}).cell_id
    assert runner.make_cell("vo", "pick_and_place", 0, {}, {"cost_factor": float("inf")}).cell_id != default.cell_id
    # What runs is what was hashed: run_cell rebuilds the same settings from the spec.
    assert PlannerSettings(**changed.spec["planner"]).rewiring == other


def test_part_ranges():
    assert runner.part_ranges(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert runner.part_ranges(8, 4) == [(0, 4), (4, 8)]
    assert runner.part_ranges(3, 1000) == [(0, 3)]


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"grid": {"velocty_function": ["step"]}}, "unknown key 'velocty_function'"),
        ({"grid": {"n_objects": [2]}, "params": {"n_objects": 6}}, "both in \\[grid\\] and in \\[params\\]"),
        ({"grid": {"reset_point": ["first", "first"]}}, "repeated value"),
        ({"grid": {"safety_radius": [0.06]}}, "safety_radius = 0.06"),
        ({"grid": {"seed": [-1]}}, "seed = -1"),
        ({"sweep": {"trials": 0}}, "trials = 0"),
        ({"sweep": {"chunks": 5}}, "unknown key 'chunks' in \\[sweep\\]"),
        ({"params": {"model": "vo"}}, "belongs in \\[grid\\]"),
        ({"scene": {}}, "unknown table 'scene'"),
        ({"grid": {"max_time": [60, 60.0]}}, "repeated value"),  # TOML's 1 for 1.0 is the same value
        ({"planner": {"iterations": 3}}, "unknown key 'iterations' in \\[planner\\]"),
        ({"planner": {"max_iterations": 0}}, "\\[planner\\] max_iterations = 0"),
        ({"params": {"preset": "fast"}}, "\\[params\\] preset = 'fast': must be one of thesis, recommended"),
    ],
)
def test_bad_sweep_files_name_the_problem(doc, message):
    with pytest.raises(ValueError, match=message) as info:
        runner.sweep_from_mapping(doc, where="bad.toml")
    assert str(info.value).startswith("bad.toml")


def test_thesis_sweep_files():
    from bivo_jax.params import PRESETS

    files = {p.stem: p for p in sweeps.experiment_files()}
    assert set(files) >= {"table_4_2_4", "table_4_4_1", "double_intersection", "common_goal", "deadlock",
                          "sensitivity"}
    configs = {name: runner.load_sweep(path) for name, path in files.items()}
    t424 = configs["table_4_2_4"]
    assert t424.trials >= 10_000 and len(t424.cells) == 6
    assert {(c.spec["params"]["velocity_function"], c.spec["params"]["reset_point"]) for c in t424.cells} == \
        {(v, r) for v in ("step", "quadratic", "natlog") for r in ("first", "last")}
    t441 = configs["table_4_4_1"]
    assert t441.trials >= 10_000
    assert [c.model for c in t441.cells] == ["vo", "independent", "hcsm", "sequential"]
    for name in ("double_intersection", "common_goal", "deadlock"):
        assert configs[name].trials >= 2000 and [c.scenario for c in configs[name].cells] == [name]
    di = configs["double_intersection"].cells[0].spec["params"]
    assert (di["detection_range"], di["safety_radius"], di["deadlock_box"]) == (0.1, 0.03, 0.1)  # docs/model.md §9
    sens = configs["sensitivity"]
    assert {(c.spec["params"]["n_objects"], c.spec["params"]["collision_distance"]) for c in sens.cells} == \
        {(n, d) for n in (2, 6) for d in (0.01, 0.02, 0.03)}
    # The VO natlog/first cell is one cell in three sweeps (computed once when they share `out`).
    vo = t441.cells[0].cell_id
    assert vo in {c.cell_id for c in t424.cells} and vo in {c.cell_id for c in sens.cells}
    assert len({c.out for c in configs.values()}) == 1
    # Beyond the thesis (docs/model.md §6.11, §6.13): the resolution cells share the thesis' cells
    # of table 4.4.1 and 4.3.6, and the recommended cells are the preset's values, each cell the
    # one its values name
    resolution = {c.cell_id for c in configs["deadlock_resolution"].cells}
    assert vo in resolution and configs["deadlock"].cells[0].cell_id in \
        {c.cell_id for c in configs["deadlock_resolution_scenario"].cells}
    recommended = configs["recommended"].cells
    assert [c.scenario for c in recommended] == ["pick_and_place", "deadlock"]
    for cell in recommended:
        assert {k: cell.spec["params"][k] for k in PRESETS["recommended"]} == PRESETS["recommended"]
        assert cell.cell_id == runner.make_cell("vo", cell.scenario, 0, PRESETS["recommended"], {}).cell_id


# ---- running, files, resuming ---------------------------------------------------------------------


def test_run_writes_atomic_parts_and_consolidated_cells(tmp_path):
    config = grid_config(tmp_path)
    rec = Recorder()
    result = runner.run_sweep(config, run_cell=rec, progress=False)
    assert (result.computed, result.finished_before, result.trials_computed) == (4, 0, 40)
    assert sorted(rec.calls) == sorted((m, r) for m in ("vo", "independent") for r in [(0, 4), (4, 8), (8, 10)]
                                       for _ in range(2))
    for cell in config.cells:
        parts = sorted(p.name for p in (tmp_path / cell.cell_id).glob("part-*.parquet"))
        assert parts == ["part-0-4.parquet", "part-4-8.parquet", "part-8-10.parquet"]
        assert runner.part_metadata(tmp_path / cell.cell_id / "part-4-8.parquet")["lo"] == 4
        df = pd.read_parquet(tmp_path / f"{cell.cell_id}.parquet")
        assert df["trial"].tolist() == list(range(10))
        assert (df["cell_id"] == cell.cell_id).all()
        manifest = runner._read_json(tmp_path / f"{cell.cell_id}.json")
        assert manifest["trials"] == 10 and manifest["rows"] == 10 and manifest["spec"] == cell.spec
        assert manifest["compute_wall_s"] >= 0 and len(manifest["parts"]) == 3
    assert not list(tmp_path.rglob("*.tmp"))  # every temporary file was renamed into place
    sweep = runner._read_json(tmp_path / "sweeps" / "t.json")
    assert sweep["cells"] == [c.cell_id for c in config.cells] and sweep["runs"][-1]["complete"]

    rows = runner.load_results(tmp_path)
    assert len(rows) == 40 and rows["cell_id"].nunique() == 4
    assert set(rows["scenario"]) == {"pick_and_place"} and set(rows["model"]) == {"vo", "independent"}
    assert pd.api.types.is_string_dtype(rows["status"]) and not isinstance(rows["status"].dtype, pd.CategoricalDtype)
    assert [c["cell_id"] for c in runner.load_cells(tmp_path)] == sorted(c.cell_id for c in config.cells)


def test_rerun_skips_finished_cells(tmp_path):
    config = grid_config(tmp_path)
    runner.run_sweep(config, run_cell=Recorder(), progress=False)
    before = sorted_rows(runner.load_results(tmp_path))
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.parquet")}
    rec = Recorder()
    result = runner.run_sweep(config, run_cell=rec, progress=False)
    assert rec.calls == [] and (result.computed, result.finished_before) == (0, 4)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.parquet")} == mtimes
    pd.testing.assert_frame_equal(sorted_rows(runner.load_results(tmp_path)), before)
    assert len(runner._read_json(tmp_path / "sweeps" / "t.json")["runs"]) == 2


def test_interrupted_cell_resumes_from_its_parts(tmp_path):
    config = grid_config(tmp_path)
    runner.run_sweep(config, run_cell=Recorder(), progress=False)
    full = sorted_rows(runner.load_results(tmp_path))
    cell = config.cells[2]
    # Undo the end of that cell: its consolidation and its middle part.
    (tmp_path / f"{cell.cell_id}.json").unlink()
    (tmp_path / f"{cell.cell_id}.parquet").unlink()
    (tmp_path / cell.cell_id / "part-4-8.parquet").unlink()
    assert len(runner.load_results(tmp_path)) == 30  # an unfinished cell is not read
    assert runner.cell_progress(tmp_path, cell, 10, 4) == (6, 10)
    rec = Recorder()
    runner.run_sweep(config, run_cell=rec, progress=False)
    assert rec.calls == [("independent", (4, 8))]
    pd.testing.assert_frame_equal(sorted_rows(runner.load_results(tmp_path)), full)


def test_more_trials_extend_a_cell_and_fewer_never_shrink_it(tmp_path):
    config = grid_config(tmp_path, trials=8, model=["vo"])
    runner.run_sweep(config, run_cell=Recorder(), progress=False)
    rec = Recorder()
    runner.run_sweep(grid_config(tmp_path, trials=12, model=["vo"]), run_cell=rec, progress=False)
    assert rec.calls == [("vo", (8, 12))]
    rows = runner.load_results(tmp_path)
    assert rows["trial"].tolist() == list(range(12))
    # Same rows as one 12-trial run from scratch.
    runner.run_sweep(grid_config(tmp_path / "fresh", trials=12, model=["vo"]), run_cell=Recorder(), progress=False)
    pd.testing.assert_frame_equal(rows, runner.load_results(tmp_path / "fresh"))
    rec = Recorder()
    runner.run_sweep(grid_config(tmp_path, trials=5, model=["vo"]), run_cell=rec, progress=False)
    assert rec.calls == [] and len(runner.load_results(tmp_path)) == 12


def test_wrong_rows_are_refused_and_nothing_is_written(tmp_path):
    config = grid_config(tmp_path, model=["vo"], velocity_function=["natlog"])

    def off_by_one(spec, *, trial_range, progress):
        lo, hi = trial_range
        return synthetic_run_cell(spec, trial_range=(lo, hi + 1), progress=progress)

    with pytest.raises(runner.SweepError, match="expected each of 0 … 3 once"):
        runner.run_sweep(config, run_cell=off_by_one, progress=False)
    assert not list(tmp_path.rglob("*.parquet")) and not list(tmp_path.rglob("*.tmp"))


def test_failed_write_leaves_no_part(tmp_path):
    config = grid_config(tmp_path, model=["vo"], velocity_function=["natlog"])

    def unwritable(spec, *, trial_range, progress):
        df = synthetic_run_cell(spec, trial_range=trial_range, progress=progress)
        df["bad"] = [object()] * len(df)  # pyarrow cannot store this
        return df

    with pytest.raises(Exception):
        runner.run_sweep(config, run_cell=unwritable, progress=False)
    assert not list(tmp_path.rglob("*.parquet")) and not list(tmp_path.rglob("*.tmp"))


def test_keep_going_records_failures_and_finishes_the_rest(tmp_path):
    config = grid_config(tmp_path)
    rec = Recorder(fail_on=lambda spec, r: spec["model"] == "independent" and r == (4, 8))
    result = runner.run_sweep(config, run_cell=rec, progress=False, keep_going=True)
    assert result.computed == 2 and [cid for cid, _ in result.failed] == [c.cell_id for c in config.cells[2:]]
    assert "simulated failure" in result.failed[0][1]
    assert runner.load_results(tmp_path)["cell_id"].nunique() == 2
    # Without keep_going the error propagates; the parts written so far stay.
    with pytest.raises(RuntimeError, match="simulated failure"):
        runner.run_sweep(config, run_cell=rec, progress=False)
    assert (tmp_path / config.cells[2].cell_id / "part-0-4.parquet").exists()


def test_one_sweep_process_per_directory(tmp_path):
    config = grid_config(tmp_path)
    with runner._sweep_lock(tmp_path):
        with pytest.raises(runner.SweepError, match="another sweep"):
            runner.run_sweep(config, run_cell=Recorder(), progress=False)


# ---- SIGKILL mid-cell ------------------------------------------------------------------------------------

KILLED_SWEEP = textwrap.dedent(
    """
    import functools, sys
    from sweeps.runner import run_sweep, sweep_from_mapping
    from sweeps.synthetic import synthetic_run_cell
    doc = {"sweep": {"name": "k", "trials": 12, "chunk": 3, "out": sys.argv[1]},
           "grid": {"model": ["vo", "hcsm"]}}
    run_sweep(sweep_from_mapping(doc, check_names=False),
              run_cell=functools.partial(synthetic_run_cell, delay_s=float(sys.argv[2])), progress=False)
    """
)


def test_sweep_killed_mid_cell_resumes_to_exactly_the_uninterrupted_rows(tmp_path):
    doc = {"sweep": {"name": "k", "trials": 12, "chunk": 3}, "grid": {"model": ["vo", "hcsm"]}}
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    script = tmp_path / "sweep.py"
    script.write_text(KILLED_SWEEP)
    proc = subprocess.Popen([sys.executable, str(script), str(killed), "0.4"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = killed / runner.sweep_from_mapping(doc, out=killed, check_names=False).cells[0].cell_id
    sigkill_once(proc, lambda: list(first.glob("part-*.parquet")), timeout_s=60)
    parts = sorted(p.name for p in first.glob("part-*.parquet"))
    assert 1 <= len(parts) < 4  # killed mid-cell: some parts, no consolidated cell
    assert not list(killed.glob("*.json")) and runner.load_results(killed).empty

    config = runner.sweep_from_mapping(doc, out=killed, check_names=False)
    rec = Recorder()
    runner.run_sweep(config, run_cell=rec, progress=False)
    done = {tuple(map(int, p[len("part-"):-len(".parquet")].split("-"))) for p in parts}
    assert sorted(rec.calls) == sorted([("vo", r) for r in runner.part_ranges(12, 3) if r not in done]
                                       + [("hcsm", r) for r in runner.part_ranges(12, 3)])
    runner.run_sweep(runner.sweep_from_mapping(doc, out=clean, check_names=False), run_cell=Recorder(),
                     progress=False)
    resumed, uninterrupted = sorted_rows(runner.load_results(killed)), sorted_rows(runner.load_results(clean))
    assert len(resumed) == 24 and not resumed.duplicated(["cell_id", "trial"]).any()
    pd.testing.assert_frame_equal(resumed, uninterrupted)


# ---- command line --------------------------------------------------------------------------------------


def test_sweep_main(tmp_path, monkeypatch, capsys):
    import bivo_jax.api

    rec = Recorder()
    monkeypatch.setattr(bivo_jax.api, "run_cell", rec, raising=False)
    toml = tmp_path / "s.toml"
    toml.write_text('[sweep]\nname = "cli"\ntrials = 100\n[grid]\nmodel = ["vo", "hcsm"]\nseed = [0, 1]\n')
    out = tmp_path / "out"
    assert runner.sweep_main([str(toml), "--trials", "5", "--chunk", "2", "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "cli: 4 cells × 5 trials" in text and text.count("0/5") == 4 and rec.calls == []

    assert runner.sweep_main([str(toml), "--trials", "5", "--chunk", "2", "--out", str(out), "--no-progress"]) == 0
    assert len(rec.calls) == 12  # 4 cells × parts (0,2), (2,4), (4,5)
    assert "4 cells computed, 0 already finished, 0 failed; 20 trials" in capsys.readouterr().out
    rows = runner.load_results(out)
    assert sorted(set(zip(rows["model"], rows["seed"]))) == [("hcsm", 0), ("hcsm", 1), ("vo", 0), ("vo", 1)]
    assert runner.sweep_main([str(toml), "--trials", "5", "--out", str(out), "--dry-run"]) == 0
    assert capsys.readouterr().out.count("finished") == 4

    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nvelocity_function = ['warp']\n")
    assert runner.sweep_main([str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "bad.toml" in err and "warp" in err
    assert runner.sweep_main([str(tmp_path / "missing.toml")]) == 2


def test_an_arms_table_enters_the_specs_and_ids_of_its_cells_only():
    doc = {"grid": {"model": ["vo", "independent"]}}
    point = runner.sweep_from_mapping(doc, out="unused", check_names=False)
    also_point = runner.sweep_from_mapping({**doc, "arms": {"model": "point"}}, out="unused", check_names=False)
    mjx = runner.sweep_from_mapping({**doc, "arms": {"model": "mjx", "prediction": "capsule"}}, out="unused",
                                    check_names=False)
    assert [c.cell_id for c in point.cells] == [c.cell_id for c in also_point.cells]
    assert all("arms" not in c.spec for c in point.cells)
    assert all(c.spec["arms"] == {"model": "mjx", "prediction": "capsule", "sample_every": 10} for c in mjx.cells)
    assert not {c.cell_id for c in mjx.cells} & {c.cell_id for c in point.cells}
    actuated = runner.sweep_from_mapping({**doc, "arms": {"model": "mjx", "prediction": "capsule", "actuated": True}},
                                         out="unused", check_names=False)
    assert all(c.spec["arms"] == {"model": "mjx", "prediction": "capsule", "sample_every": 10, "actuated": True}
               for c in actuated.cells)
    assert not {c.cell_id for c in actuated.cells} & {c.cell_id for c in mjx.cells}
    with pytest.raises(ValueError, match=r"\[arms\] prediction = 'capsul'"):
        runner.sweep_from_mapping({**doc, "arms": {"model": "mjx", "prediction": "capsul"}}, out="unused",
                                  check_names=False)
