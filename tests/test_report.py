"""bivo report: a small synthetic results directory -> report.md, report.html and PNG figures."""

from __future__ import annotations

import base64
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bivo_jax import report
from sweeps import runner
from sweeps.synthetic import synthetic_run_cell

PNG = b"\x89PNG\r\n\x1a\n"
EXPERIMENTS = ("table_4_2_4", "table_4_4_1", "double_intersection", "common_goal", "deadlock", "volumetric",
               "volumetric_stress", "volumetric_capsule", "deadlock_resolution", "deadlock_sphere", "recommended")


def run_experiments(out: Path, names=EXPERIMENTS, trials: int = 40, **overrides):
    for name in names:
        config = runner.load_sweep(Path(runner.__file__).parent / f"{name}.toml", trials=trials, chunk=20, out=out,
                                   check_names=False)
        runner.run_sweep(config, run_cell=synthetic_run_cell, progress=False)


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("results")
    run_experiments(out)
    # A small sensitivity grid (the shipped one has 24 cells).
    doc = {"sweep": {"name": "sensitivity", "trials": 40, "chunk": 20},
           "grid": {"model": ["vo", "independent"], "n_objects": [2, 6], "collision_distance": [0.01, 0.02]}}
    runner.run_sweep(runner.sweep_from_mapping(doc, out=out, check_names=False), run_cell=synthetic_run_cell,
                     progress=False)
    t = np.linspace(0.0, 1.0, 50)
    pos = np.stack([np.stack([t * 0.1, 0.1 - 0.2 * t, 0.2 - 0.1 * t], 1),
                    np.stack([0.1 - 0.1 * t, 0.2 * t - 0.1, 0.1 + 0.05 * t], 1)], axis=1)
    np.savez(out / "trace.npz", pos=pos, t=t, collision_points=pos[25], temp_box_center=pos[30, 1],
             temp_box_half=0.06, estop=np.zeros((50, 2), bool))
    return out


@pytest.fixture(scope="module")
def full_report(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert report.report_main([str(results), "--out", str(out), "--resamples", "200", "--title", "Test report"]) == 0
    return out, (out / "report.md").read_text(), (out / "report.html").read_text()


def test_report_has_every_section_and_thesis_numbers(full_report):
    out, md, _ = full_report
    assert md.startswith("# Test report\n")
    headings = re.findall(r"^#+ (.+)$", md, flags=re.M)
    for expected in ("Table 4.2.4 — velocity function × velocity reset point",
                     "Table 4.4.1 — the VO framework against the comparison models",
                     "Table 4.3.2 — double intersection", "Table 4.3.4 — common goal location",
                     "Table 4.3.6 — deadlock resolution", "Sensitivity — objects per trial and collision distance",
                     "Volumetric mode — instrument shafts (docs/arms.md)",
                     "Beyond the thesis — deadlock resolution and slow-arm hysteresis (docs/model.md §6.11, §6.13)",
                     "Where ours differs from the thesis",
                     "Closing note"):
        assert expected in headings
    assert "_No results" not in md
    # Thesis numbers beside ours (docs/model.md §10), from the one reference dict.
    for ref in ("13.58 ± 0.41", "12.64 ± 0.48", "10.52 ± 0.59", "9.27 ± 0.79", "11.93 ± 0.72", "3.200 ± 0.980",
                "5.69 ± 1.63", "4.04 ± 0.81", "3.25 ± 0.23", "95.31 %"):
        assert ref in md, ref
    # Paired comparisons between models and between velocity functions, with p-values.
    assert "| VO framework − Independent FSM | completion time (s) | 40 |" in md
    assert "| natlog/first − step/first | completion time (s) | 40 |" in md
    assert "| pick and place | capsule − point | completion time (s) | 40 |" in md  # the volumetric sweeps'
    assert "| deadlock | Independent FSM | 40 |" in md and "| pick and place | Sequential | 40 |" in md
    assert "| recommended − thesis | unresolved deadlocks | 40 |" in md  # the resolution sweeps'
    # the stress section's deadlock table holds the thesis' deadlock rules only: one cell, no cell column
    deadlock_table = md.split("Table 4.3.6 — deadlock resolution")[1].split("\n\n")[1]
    assert deadlock_table.startswith("| metric | thesis |") and "| unresolved deadlocks | 0.200 ± 0.040 |" in md
    assert "Wilcoxon p" in md and "t-test p" in md
    # Double-intersection categories, sensitivity rows, wall times.
    assert "| Successive |" in md and "| Independent FSM | 2 | 0.010 |" in md
    assert re.search(r"\| table_4_2_4 \| 6/6 \| 40 \|", md)


def test_report_numbers_are_ours(full_report, results):
    _, md, _ = full_report
    rows = runner.load_results(results)
    vo = rows[(rows["scenario"] == "pick_and_place") & (rows["model"] == "vo")
              & (rows["velocity_function"] == "step") & (rows["reset_point"] == "first")
              & (rows["n_objects"] == 6) & (rows["collision_distance"] == 0.02)]
    t = vo["completion_time_s"]
    assert len(t) == 40
    assert f"| first | step | 13.58 ± 0.41 | {t.mean():.2f} ± {t.std():.2f} |" in md


def test_figures_are_pngs_and_inline_in_html(full_report):
    out, md, htm = full_report
    figures = sorted(p.name for p in out.glob("fig_*.png"))
    assert figures == sorted(["fig_table_4_2_4_metrics.png", "fig_table_4_4_1_metrics.png",
                              "fig_completion_time_by_model.png", "fig_double_intersection_categories.png",
                              "fig_sensitivity.png", "fig_volumetric.png", "fig_resolution.png", "fig_velocity_functions.png",
                              "fig_trace_3d.png"])
    for name in figures:
        assert (out / name).read_bytes().startswith(PNG)
        assert f"]({name})" in md
    inline = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', htm)
    assert len(inline) == len(figures)
    assert {base64.b64decode(b) for b in inline} == {(out / n).read_bytes() for n in figures}
    assert ".png\"" not in htm  # nothing refers to a file
    assert "<table>" in htm and "<h2>Closing note</h2>" in htm


def test_findings_agree_with_a_thesis_shaped_result(full_report):
    _, md, _ = full_report
    section = md.split("## Where ours differs from the thesis")[1].split("\n## ")[0]
    assert "| completion time by velocity function, first reset point | natlog < quadratic < step |" in section
    line = next(l for l in section.splitlines() if l.startswith("| completion time: Independent FSM < VO < HCSM"))
    assert line.endswith("| agrees |")
    line = next(l for l in section.splitlines() if l.startswith("| the VO framework has no collisions"))
    assert line.endswith("| agrees |")


def test_findings_say_where_we_differ(results, tmp_path):
    rows = runner.load_results(results)
    rows = rows[rows["cell_id"].isin(set(rows.loc[rows["n_objects"] == 6, "cell_id"]))
                & (rows["scenario"] == "pick_and_place") & rows["arm_model"].isna()]  # tables 4.2.4, 4.4.1 only
    # Make step the fastest and give the VO framework a collision: both claims must now read "differs".
    step = (rows["model"] == "vo") & (rows["velocity_function"] == "step")
    rows.loc[step, "completion_time_s"] = 1.0
    vo = rows.index[(rows["model"] == "vo") & (rows["scenario"] == "pick_and_place")][0]
    rows.loc[vo, "collisions_arm_arm"] += 1
    report.build_report(results, tmp_path, n_resamples=100, df=rows)
    md = (tmp_path / "report.md").read_text()
    section = md.split("## Where ours differs from the thesis")[1].split("\n## ")[0]
    line = next(l for l in section.splitlines() if l.startswith("| completion time by velocity function, first"))
    assert "| step <" in line and line.endswith("| **differs** |")
    line = next(l for l in section.splitlines() if l.startswith("| the VO framework has no collisions"))
    assert "1 of" in line and line.endswith("| **differs** |")
    assert "differ: " in section


def test_missing_data_is_said_not_crashed_on(tmp_path):
    results = tmp_path / "results"
    run_experiments(results, names=("table_4_2_4",), trials=10)
    out = tmp_path / "report"
    assert report.report_main([str(results), "--out", str(out), "--resamples", "50"]) == 0
    md = (out / "report.md").read_text()
    assert "Table 4.2.4" in md and "13.58 ± 0.41" in md
    # Table 4.2.4 holds the VO default cell, so table 4.4.1 shows VO alone and says what is missing.
    assert "_Only the VO framework in the results: no comparison." in md
    assert "bivo sweep sweeps/table_4_4_1.toml" in md
    assert "_No results for table 4.3.2" in md and "_No results for the sensitivity sweep" in md
    assert "_No trace file" in md
    assert "_No model comparison in the results" in md
    assert not (out / "fig_sensitivity.png").exists() and not (out / "fig_double_intersection_categories.png").exists()
    assert (out / "fig_table_4_2_4_metrics.png").exists() and (out / "fig_velocity_functions.png").exists()


def test_empty_and_absent_results(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert report.report_main([str(empty), "--out", str(tmp_path / "r"), "--resamples", "10"]) == 2
    assert f"error: {empty}: no finished sweep cell" in capsys.readouterr().err
    assert not (tmp_path / "r" / "report.md").exists()  # refused before writing anything
    assert report.report_main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "r2")]) == 2
    assert "no such results directory" in capsys.readouterr().err


def test_unreadable_trace_is_reported(tmp_path):
    np.savez(tmp_path / "trace.npz", pos=np.zeros((5, 3)))
    ctx = report.Context(df=pd.DataFrame(), out=tmp_path, doc=report.Document("t"), results_dir=tmp_path,
                         cells=[], sweeps=[])
    report.section_trace(ctx)
    assert "unreadable" in ctx.doc.markdown() and "(T, 2, 3)" in ctx.doc.markdown()


def test_document_escapes_tables_and_html():
    doc = report.Document("a <b> & c")
    doc.para("use `x < y` and **bold**")
    doc.table(pd.DataFrame({"col": ["p|q", "<i>"]}))
    md, htm = doc.markdown(), doc.html()
    assert "| p\\|q |" in md
    assert "<title>a &lt;b&gt; &amp; c</title>" in htm
    assert "<code>x &lt; y</code>" in htm and "<strong>bold</strong>" in htm
    assert "<td>&lt;i&gt;</td>" in htm


def test_velocity_profile_arrivals_follow_spec_formulas(tmp_path):
    ctx = report.Context(df=pd.DataFrame(), out=tmp_path, doc=report.Document("t"), results_dir=tmp_path,
                         cells=[], sweeps=[])
    report.section_velocity_profiles(ctx, mu=0.05)
    text = ctx.doc.markdown()
    # docs/model.md §6 with defaults: step reaches 50 mm after ceil(0.05 / 0.00013) = 385 ticks; natlog after
    # T ln((1+m)/m) ticks with T = -1/ln(1 - S0/K), K = 0.051.
    assert "0.193 s (step)" in text
    t_natlog = -1 / np.log(1 - 0.00016 / 0.051)
    assert f"{np.ceil(t_natlog * np.log(1.02 / 0.02)) * 0.0005:.3f} s (natlog)" in text
    assert (tmp_path / "fig_velocity_functions.png").read_bytes().startswith(PNG)


def test_thesis_reference_matches_spec_table_4_2_4():
    ref = report.THESIS_REFERENCE["table_4_2_4"]
    assert ref[("first", "natlog")] == (10.52, 0.59) and ref[("last", "step")] == (13.31, 0.37)
    assert report.THESIS_REFERENCE["table_4_4_1"]["vo"]["completion_time_s"] == ref[("first", "natlog")]


def test_recording_oracle_trace_of_a_head_on_deadlock(tmp_path):
    """sweeps.trace records what the 3D figure draws; checked on the head-on scene (one deadlock, one box)."""
    from bivo_jax.api import HostReplanner
    from bivo_jax.params import Params
    from bivo_jax.scene import Scene
    from bivo_jax.tasks import scripted_task
    from sweeps.trace import RecordingOracle, write_trace

    p = Params()
    legs = [[np.array([[-0.15, 0, 0.1], [0.15, 0, 0.1]])], [np.array([[0.15, 0, 0.1], [-0.15, 0, 0.1]])]]
    task = scripted_task(legs, p.tau)
    oracle = RecordingOracle(task, p, HostReplanner(Scene(obstacles=()), p, seed=0), True)
    result = oracle.run()
    pos = np.asarray(result.trace)
    assert len(oracle.estops) == len(pos)
    deadlocks = [e for e in result.events if e[1] == "deadlock"]
    assert len(deadlocks) == 1 and len(oracle.box_centers) == 1 and oracle.box_halves == [p.deadlock_box]
    tick, _, stopped = deadlocks[0]
    np.testing.assert_allclose(oracle.box_centers[0], pos[tick, stopped])  # the box sits on the stopped arm
    assert oracle.estops[tick][stopped]
    cps = np.asarray(oracle.collision_points)
    assert len(cps) == len(oracle.collision_ticks) == result.adjustment_updates >= 1
    before = cps[np.asarray(oracle.collision_ticks) <= tick]
    finite = before[np.isfinite(before).all(axis=2)]
    assert len(finite) >= 1
    # Until the replan both arms are on the head-on segment y = 0, z = 0.1: so are their collision points.
    np.testing.assert_allclose(finite[:, 1:], np.tile([0.0, 0.1], (len(finite), 1)), atol=1e-9)
    assert np.all(np.abs(finite[:, 0]) <= 0.15 + 1e-9)

    results = tmp_path / "results"
    write_trace(results / "trace.npz", {"pos": pos, "estop": np.asarray(oracle.estops),
                                        "collision_points": cps, "temp_box_center": np.asarray(oracle.box_centers),
                                        "temp_box_half": np.asarray(oracle.box_halves)})
    ctx = report.Context(df=pd.DataFrame(), out=tmp_path, doc=report.Document("t"), results_dir=results,
                         cells=[], sweeps=[])
    report.section_trace(ctx)
    assert "fig_trace_3d.png" in ctx.doc.markdown()
    assert (tmp_path / "fig_trace_3d.png").read_bytes().startswith(PNG)


def test_discussion_file_becomes_a_section_and_cells_say_where_they_ran(results, tmp_path):
    notes = tmp_path / "discussion.md"
    notes.write_text("### Why times differ\n\nFirst paragraph,\nwrapped.\n\n- one `code` point\n  continued\n- two\n",
                     encoding="utf-8")
    out = tmp_path / "report"
    assert report.report_main([str(results), "--out", str(out), "--resamples", "50",
                               "--discussion", str(notes)]) == 0
    md = (out / "report.md").read_text(encoding="utf-8")
    disc = md.index("## Discussion")
    assert disc < md.index("## Closing note")
    assert "### Why times differ\n\nFirst paragraph, wrapped.\n\n- one `code` point continued\n- two\n" in md[disc:]
    html_text = (out / "report.html").read_text(encoding="utf-8")
    assert "<li>one <code>code</code> point continued</li>" in html_text
    # every cell's manifest names the machine it was computed on, and the cell table shows it
    cells = runner.load_cells(results)
    label = runner.computed_on()
    assert cells and all(c["machine"] == label for c in cells)
    assert f"| {label} |" in md
    assert report.report_main([str(results), "--out", str(out), "--discussion", str(tmp_path / "absent.md")]) == 2


def test_ok_only_time_ratio_pairs_the_trials_vo_completed():
    rows = pd.DataFrame({
        "model": ["vo"] * 4 + ["independent"] * 4,
        "seed": [0] * 8,
        "trial": [0, 1, 2, 3] * 2,
        "status": ["ok", "unresolved_deadlock", "ok", "ok", "ok", "ok", "ok", "ok"],
        "completion_time_s": [8.0, 2.0, 10.0, 12.0, 7.0, 9.0, 8.0, 9.0],
        "velocity_adjustments": [1, 0, 3, 2, 0, 0, 0, 0],
    })
    keys = report._ok_keys(rows, "vo")
    assert keys == {(0, 0), (0, 2), (0, 3)}
    # VO's mean on its ok trials is 10; the Independent FSM's on the same trials (7, 8, 9) is 8
    assert report._mean_on(rows, "vo", keys) == pytest.approx(10.0)
    assert report._mean_on(rows, "independent", keys) == pytest.approx(8.0)
    views = report._ok_only_views(rows, ["vo", "independent"]).set_index("model")
    assert views.loc["VO framework", "ok trials"] == 3
    assert views.loc["VO framework", "median completion time (s)"] == report.fmt(9.0, "completion_time_s")


def _volumetric_frame() -> pd.DataFrame:
    """Rows of MJX arms whose counts are known: VO and the Independent FSM under point prediction,
    VO under capsule prediction on the same trials, and three cells the section must leave out."""
    from bivo_jax.arms_config import ArmsConfig

    def cell(model, prediction, shaft, tip, times, **more):
        n = len(shaft)
        return pd.DataFrame({
            "scenario": "pick_and_place", "model": model, "seed": 0, "trial": range(n), "status": "ok",
            "completion_time_s": times, "shaft_collisions": shaft, "collisions_arm_arm": tip,
            "collisions_arm_env": 0, "emergency_stops": 0, "unresolved_deadlocks": 0, "shaft_env_collisions": 0,
            "min_shaft_separation_m": [-0.002, 0.05, -0.002, 0.04], "unreachable_samples": [0, 5, 0, 0],
            **ArmsConfig(model="mjx", prediction=prediction).columns(), **more})

    point_arms = cell("vo", "point", [9] * 4, [0] * 4, [1.0] * 4).drop(
        columns=list(ArmsConfig(model="mjx").columns()))
    return pd.concat([
        cell("vo", "point", [2, 0, 1, 0], [0, 0, 1, 0], [10.0, 11.0, 12.0, 13.0], shaft_env_collisions=[1, 0, 0, 0]),
        cell("independent", "point", [3, 1, 0, 0], [1, 0, 0, 0], [9.0] * 4),
        cell("vo", "capsule", [0, 0, 1, 0], [0] * 4, [12.0, 12.0, 13.0, 15.0], unresolved_deadlocks=[0, 1, 0, 0]),
        cell("vo", "point", [100] * 4, [0] * 4, [1.0] * 4, sample_every=1),  # another sample period: left out
        cell("vo", "point", [100] * 4, [0] * 4, [1.0] * 4, actuated=True, substeps=10),  # servos: left out
        point_arms,  # point arms: the other sections' rows, not this one's
    ], ignore_index=True)


def _context(rows: pd.DataFrame, tmp_path: Path) -> report.Context:
    """A report context over `rows` (prepared), writing into `tmp_path`."""
    return report.Context(df=report.prepare(rows), out=tmp_path, doc=report.Document("t"), results_dir=tmp_path,
                          cells=[], sweeps=[], n_resamples=100)


def _table_row(md: str, caption: str, start: str) -> list[str]:
    table = md.split(caption)[1].split("\n\n")[1]
    line = next(l for l in table.splitlines() if l.startswith(start))
    return [c.strip() for c in line.strip("|").split("|")]


def test_volumetric_section_counts_what_the_point_model_misses(tmp_path):
    ctx = _context(_volumetric_frame(), tmp_path)
    df = ctx.df
    report.section_volumetric(ctx)
    md = ctx.doc.markdown()
    assert "## Volumetric mode — instrument shafts (docs/arms.md)" in md and "_No results" not in md
    between = "Between the arms, point prediction"
    vo = _table_row(md, between, "| pick and place | VO framework |")
    # trials; shaft-shaft episodes 3/4; 2 trials with one; tip collisions 1/4; missed: trial 0 (2 episodes);
    # min shaft separation mean 0.0215, smallest -0.002
    assert vo[2] == "4" and vo[3].startswith("0.750 [") and vo[4] == "2 (50.0 %)" and vo[5].startswith("0.250 [")
    assert vo[6:8] == ["1 (25.0 %)", "2"] and vo[8].startswith("0.0215 [") and vo[9] == "-0.0020"
    ind = _table_row(md, between, "| pick and place | Independent FSM |")
    assert ind[3].startswith("1.000 [") and ind[4] == "2 (50.0 %)" and ind[6:8] == ["1 (25.0 %)", "1"]
    env = _table_row(md, "With the environment", "| pick and place | VO framework |")
    assert env[3].startswith("0.250 [") and env[4] == "1 (25.0 %)" and env[6] == "1 (25.0 %)"
    # Capsule − point on the same four trials: times 13, 12, 13, 15 against 10, 11, 12, 13.
    paired = "VO framework, capsule − point prediction"
    t = _table_row(md, paired, "| pick and place | capsule − point | completion time (s) |")
    assert t[3:6] == ["4", "13.00", "11.50"] and t[6].startswith("1.50 [")
    s = _table_row(md, paired, "| pick and place | capsule − point | shaft-shaft collisions |")
    assert s[4:6] == ["0.250", "0.750"] and s[6].startswith("-0.500 [")
    d = _table_row(md, paired, "| pick and place | capsule − point | unresolved deadlocks |")
    assert d[4:6] == ["0.250", "0.000"]
    assert "the same trials, pick and place 1.130×" in md and "ended `ok`: pick and place 1.130× (4 trials)" in md
    assert "fig_volumetric.png" in md and (tmp_path / "fig_volumetric.png").read_bytes().startswith(PNG)
    # The point-arm sections see the point arms' rows only.
    assert len(report.select(df, "pick_and_place")) == 4
    assert set(report.select(df, "pick_and_place")["completion_time_s"]) == {1.0}
    report.section_overview(ctx)  # the overview counts each arm model apart, servos too
    assert "| VO framework | mjx, point prediction, actuated | 4 |" in ctx.doc.markdown()


def test_volumetric_section_says_what_is_missing(tmp_path):
    rows = _volumetric_frame()
    for keep, says in (((rows["prediction"] == "point") & (rows["sample_every"] == 10),
                        "_No results for VO with capsule prediction"),
                       (rows["arm_model"].isna(), "_No results for the volumetric mode (MJX arms)")):
        ctx = _context(rows.loc[keep], tmp_path)
        report.section_volumetric(ctx)
        assert says in ctx.doc.markdown()
        assert "bivo sweep sweeps/volumetric" in ctx.doc.markdown()


def _resolution_frame() -> pd.DataFrame:
    """Rows whose counts are known: the thesis' rules, `defer` and the recommended preset on the
    same four pick-and-place trials, the thesis' rules in the deadlock scenario, and a cell the
    section must leave out (another velocity function)."""
    from bivo_jax.params import PRESETS, Params

    def cell(scenario, status, unresolved, adjustments, times, params=(), **more):
        n = len(status)
        p = Params(**dict(params)).to_dict()
        return pd.DataFrame({
            "scenario": scenario, "model": "vo", "seed": 0, "trial": range(n), "status": status,
            "unresolved_deadlocks": unresolved, "velocity_adjustments": adjustments, "completion_time_s": times,
            "collisions_arm_arm": 0, "collisions_arm_env": 0, "emergency_stops": 1, **p, **more})

    ok, dl = "ok", "unresolved_deadlock"
    return pd.concat([
        cell("pick_and_place", [ok, dl, dl, ok], [0, 1, 1, 0], [3, 40, 2, 3], [10.0, 4.0, 5.0, 12.0]),
        cell("pick_and_place", [ok, ok, dl, ok], [0, 0, 1, 0], [3, 30, 2, 3], [10.0, 13.0, 5.0, 12.0],
             {"deadlock_resolution": "defer"}),
        cell("pick_and_place", [ok] * 4, [0] * 4, [3, 4, 3, 2], [10.5, 13.0, 14.0, 12.6], PRESETS["recommended"]),
        cell("pick_and_place", [ok] * 4, [0] * 4, [9] * 4, [1.0] * 4, {"velocity_function": "step"}),
        cell("deadlock", [ok, dl], [0, 1], [5, 7], [3.0, 1.0]),
    ], ignore_index=True)


def test_resolution_section_pairs_each_setting_with_the_thesis_rules(tmp_path):
    ctx = _context(_resolution_frame(), tmp_path)
    df = ctx.df
    report.section_resolution(ctx)
    md = ctx.doc.markdown()
    assert "## Beyond the thesis — deadlock resolution" in md and "_No results" not in md
    per_trial = "Per trial, mean [95 % bootstrap CI]"
    thesis = _table_row(md, per_trial, "| thesis |")
    # 4 trials (the step cell left out); 2 of 4 unresolved; adjustments mean 12 median 3; itself on trials 0, 3
    assert thesis[1] == "4" and thesis[2].startswith("0.500 [") and thesis[5].startswith("12.000 [")
    assert thesis[6] == "3.000" and thesis[7] == "1.000 (2)"
    defer = _table_row(md, per_trial, "| defer |")
    assert defer[2].startswith("0.250 [") and defer[7] == "1.000 (2)"  # both ok on trials 0 and 3: 22 vs 22
    recommended = _table_row(md, per_trial, "| recommended |")
    # both ok on trials 0, 3: (10.5 + 12.6) / (10 + 12) = 1.05
    assert recommended[2].startswith("0.000 [") and recommended[7] == "1.050 (2)"
    paired = _table_row(md, "paired on the same trials", "| recommended − thesis | unresolved deadlocks |")
    assert paired[2:5] == ["4", "0.000", "0.500"]
    targets = _table_row(md, "against its targets", "| pick and place |")
    # mean 3 median 3; 1.050 is within 5 %
    assert targets[1:] == ["0.0000 (≤ 0.01) ✓", "0 ✓", "3.00, 3 ✓", "1.050 ✓"]
    assert "| deadlock |" not in md.split("against its targets")[1].split("\n\n")[1]  # no recommended cell there
    assert (tmp_path / "fig_resolution.png").read_bytes().startswith(PNG)
    # the other sections see the thesis' rules only
    assert len(report.select(df, "pick_and_place")) == 4


def test_resolution_settings_are_named_by_what_they_change():
    from bivo_jax.params import PRESETS, Params

    def name(scenario="pick_and_place", **changes):
        return report.resolution_setting(Params(**changes).to_dict(), scenario)

    assert name() == "thesis" and name(**PRESETS["recommended"]) == "recommended"
    assert name(deadlock_resolution="defer", slow_hysteresis="encounter") == "defer + hysteresis"
    assert name(deadlock_shape="sphere", deadlock_box=0.05, deadlock_escape="retreat_up") == \
        "thesis + sphere δc + retreat_up"
    assert name(deadlock_box=0.08) == "thesis + box 0.08 m"
    # the double intersection's own box (0.1 m) is its default, not a change
    assert name("double_intersection", detection_range=0.1, deadlock_box=0.1) == "thesis"


def test_resolution_section_says_what_is_missing(tmp_path):
    rows = _resolution_frame()
    ctx = _context(rows.loc[rows["deadlock_resolution"] == "thesis"], tmp_path)
    report.section_resolution(ctx)
    assert f"run `bivo sweep {report.RESOLUTION_SWEEPS}`" in ctx.doc.markdown()
