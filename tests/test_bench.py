"""`bivo bench` runs and reports what it promises. No wall-clock threshold is ever
asserted here: the targets of issue 4 are measured by the benchmark, not tested."""

from __future__ import annotations

import json
import math
import os

import pytest

from bivo_jax import bench, cli

SIM_KEYS = {"batch", "precision", "compile_s", "trial_ticks", "trial_ticks_per_s", "trials_per_s",
            "tick_efficiency", "oracle_ratio", "state_bytes_per_trial", "task_bytes_per_trial",
            "host_peak_rss_bytes", "device_peak_bytes", "full_run"}


def positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    """One quick run through the CLI (simulator at two sizes, oracle, planning; no e2e)."""
    tmp = tmp_path_factory.mktemp("bench")
    out, doc = tmp / "bench.json", tmp / "benchmarks.md"
    doc.write_text("# Benchmarks\n\nHand-written text.\n")
    rc = cli.main(["bench", "--quick", "--skip-e2e", "--sizes", "4,8", "--out", str(out), "--markdown", str(doc)])
    assert rc == 0
    return json.loads(out.read_text()), doc


def test_report_has_every_part_with_positive_finite_numbers(quick_report):
    report, _ = quick_report
    for key in ("date_utc", "command", "machine", "software", "settings", "simulator", "oracle", "planning",
                "targets"):
        assert key in report, key
    assert report["e2e"] is None
    assert report["machine"]["device_kind"] and report["machine"]["cpu_count"] >= 1
    assert report["software"]["jax"]
    assert report["software"]["xla_flags"] == os.environ.get("XLA_FLAGS", "")  # the width bivo_jax asked for, too
    assert "bench" in report["command"]

    rows = report["simulator"]
    assert [r["batch"] for r in rows] == [4, 8]
    for r in rows:
        assert SIM_KEYS <= set(r), SIM_KEYS - set(r)
        for key in ("compile_s", "trial_ticks", "trial_ticks_per_s", "trials_per_s", "oracle_ratio",
                    "state_bytes_per_trial", "task_bytes_per_trial", "host_peak_rss_bytes"):
            assert positive(r[key]), (r["batch"], key, r[key])
        assert 0 < r["tick_efficiency"] <= 1
        assert r["precision"] in ("float32", "float64")
    # the state is the loop carry of one trial: the same size at every batch
    assert rows[0]["state_bytes_per_trial"] == rows[1]["state_bytes_per_trial"]
    # quick mode runs B = 4 to its end: measured trials/s, every trial finished
    full = rows[0]["full_run"]
    assert full is not None and positive(full["trials_per_s"]) and full["mean_ticks_per_trial"] > 0
    # and again with everything compiled: the same rows, its own time and ratio to the oracle
    assert full["warm_same_rows"] is True
    assert positive(full["warm_wall_s"]) and full["warm_trial_ticks_per_s"] == pytest.approx(
        full["trial_ticks"] / full["warm_wall_s"])
    assert full["warm_oracle_ratio"] == pytest.approx(full["warm_trial_ticks_per_s"]
                                                      / report["oracle"]["trial_ticks_per_s"])

    o = report["oracle"]
    assert o["trials"] == 2 and positive(o["trial_ticks_per_s"]) and positive(o["wall_s"])
    # run before and after the simulator rows; the ratio's speed is the trials' ticks over the
    # runs' mean wall time, and the deterministic oracle ends every trial alike both times
    before, after = o["runs"]
    assert (before["when"], after["when"]) == ("before the simulator", "after the simulator")
    assert positive(before["wall_s"]) and positive(after["wall_s"]) and o["runs_same_rows"] is True
    assert o["wall_s"] == pytest.approx((before["wall_s"] + after["wall_s"]) / 2)
    assert o["trial_ticks_per_s"] == pytest.approx(2 * o["trial_ticks"] / (before["wall_s"] + after["wall_s"]))
    assert before["trial_ticks_per_s"] == pytest.approx(o["trial_ticks"] / before["wall_s"])
    assert rows[0]["oracle_ratio"] == pytest.approx(rows[0]["trial_ticks_per_s"] / o["trial_ticks_per_s"])

    plans = report["planning"]
    assert {(p["scene"], p["planner"], p["shortcut"], p["cache"]) for p in plans} == {
        (s, pl, sc, c) for s in ("default", "wall") for pl in ("RRTstar", "RRTstar/k_nearest", "RRTConnect")
        for sc in (True, False) for c in ("cold", "warm")}
    for p in plans:
        assert positive(p["plans_per_s"]) and p["ok"] == p["requests"]
        if p["cache"] == "warm":
            assert p["ompl_plans"] == 0  # a warm cache plans nothing
    # every wall-scene pair is blocked: OMPL even with the shortcut
    assert all(p["ompl_plans"] == p["requests"] for p in plans if p["scene"] == "wall" and p["cache"] == "cold")

    names = [t["target"] for t in report["targets"]]
    assert any("state per trial" in n for n in names)

    # the profile: the largest size up to 10^4, every attributed ms in exactly one part
    prof = report["profile"]
    assert prof["batch"] == 8 and prof["devices"] == 1 and prof["iterations"] == 10
    assert positive(prof["ms_per_iteration"])
    parts = {p["stage"]: p for p in prof["stages"]}
    assert set(parts) == {"whole batch", "slots", "loop"}
    assert sum(p["ms"] for p in parts.values()) == pytest.approx(prof["ms_per_iteration"])
    assert positive(parts["whole batch"]["ms"]) and positive(parts["slots"]["ms"])
    fns = [f["ms"] for f in prof["functions"]]
    assert fns == sorted(fns, reverse=True) and all(positive(ms) for ms in fns)
    assert sum(fns) <= prof["ms_per_iteration"] * (1 + 1e-9)
    assert any(f["function"] == "advance" for f in prof["functions"])  # the motion is always traced
    assert "profile at B = 8" in next(t["note"] for t in report["targets"] if "oracle" in t["target"])


def test_markdown_block_is_replaced_not_duplicated_and_keeps_other_text(quick_report):
    report, doc = quick_report
    text = doc.read_text()
    assert "Hand-written text." in text and ("## CPU (" in text or "## GPU (" in text)
    assert "Where an iteration's time goes (B = 8" in text and "| part: slots |" in text
    assert "Full run at B = 4: " in text and "Run again, compiled: " in text and "x the oracle" in text
    assert "| before the simulator | 2 |" in text and "| after the simulator | 2 |" in text
    assert "| both runs (the ratio's) | 2 |" in text
    old_report = json.loads(json.dumps(report))  # a report from before the oracle ran twice
    del old_report["oracle"]["runs"]
    assert "| one run | 2 |" in bench.markdown_run_block(old_report)
    flags = report["software"]["xla_flags"]
    assert (f"; XLA_FLAGS `{flags}`" in text) == bool(flags)
    no_flags = bench.markdown_run_block(dict(report, software=dict(report["software"], xla_flags="")))
    assert "XLA_FLAGS" not in no_flags and "- software: Python " in no_flags
    again = bench.upsert_markdown(text, report)
    assert again == text  # same machine and precision: replaced in place
    other = json.loads(json.dumps(report))
    other["precision"] = "float32" if report["precision"] == "float64" else "float64"
    two = bench.upsert_markdown(text, other)
    assert two.count(f"## {report['machine']['label']}") == 1  # one section per machine
    assert two.count("<!-- bench:run ") == 2  # one block per precision
    gpu = json.loads(json.dumps(report))
    gpu["machine"] = dict(report["machine"], label="GPU (H100)")
    three = bench.upsert_markdown(two, gpu)
    assert "## GPU (H100)" in three and three.count("<!-- bench:run ") == 3
    assert three.index(f"## {report['machine']['label']}") < three.index("## GPU (H100)")
    # a run that skipped a part has a block of its own: it never replaces a complete run's
    label, prec = report["machine"]["label"], report["precision"]
    assert bench._partial_scope(report) == ["sizes 4,8", "planning"]  # the fixture skipped the e2e cell
    assert bench._partial_scope(dict(report, e2e={"trials": 10})) == []
    complete = text.replace(f"{label} | {prec} | sizes 4,8 | planning", f"{label} | {prec}")
    block = complete[complete.index(f"<!-- bench:run {label} | {prec} -->"):
                     complete.index(f"<!-- bench:end-run {label} | {prec} -->")]
    kept = bench.upsert_markdown(complete, report)
    assert kept.count("<!-- bench:run ") == 2 and block in kept
    assert bench.upsert_markdown(kept, report) == kept
    assert bench.upsert_markdown(kept, dict(report, planning=None)).count("<!-- bench:run ") == 3


def test_from_json_renders_without_measuring(quick_report, tmp_path, capsys):
    report, _ = quick_report
    src = tmp_path / "r.json"
    src.write_text(json.dumps(report))
    doc = tmp_path / "doc.md"
    assert cli.main(["bench", "--from-json", str(src), "--markdown", str(doc)]) == 0
    assert "trial-ticks/s" in capsys.readouterr().out
    assert "<!-- bench:machines:begin -->" in doc.read_text()


def test_bad_sizes_exit_with_status_2(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "--sizes", "10,abc"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        cli.main(["bench", "--sizes", "0"])
    assert cli.main(["bench", "--e2e-max-iterations", "0"]) == 2
    assert "e2e_max_iterations = 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="^e2e_rewiring = 'nearest': not a rewiring neighbourhood"):
        bench.BenchSettings(e2e_rewiring="nearest")


def test_e2e_part_splits_the_cell(tmp_path, monkeypatch):
    """The cell's parts add up, and `e2e_max_iterations` and `e2e_rewiring` are the budget and the
    neighbourhood of every plan in it, legs and escapes alike (both planners are given them), and
    the report says so."""
    from bivo_jax import api

    budgets = []
    build, replanner = api.build_pick_and_place, api.HostReplanner

    def recording_build(*args, planner, **kw):
        budgets.append(("legs", planner.max_iterations, planner.rewiring))
        return build(*args, planner=planner, **kw)

    class RecordingReplanner(replanner):
        def __init__(self, scene, params, seed, planner, *args, **kw):
            budgets.append(("escapes", planner.max_iterations, planner.rewiring))
            super().__init__(scene, params, seed, planner, *args, **kw)

    monkeypatch.setattr(api, "build_pick_and_place", recording_build)
    monkeypatch.setattr(api, "HostReplanner", RecordingReplanner)
    settings = bench.BenchSettings.quick(e2e_trials=3, e2e_batch=3, e2e_max_iterations=37, e2e_rewiring="k_nearest")
    e = bench.bench_e2e(3, settings)
    assert sorted(set(budgets)) == [("escapes", 37, "k_nearest"), ("legs", 37, "k_nearest")]
    assert e["planner_max_iterations"] == 37 and e["planner_rewiring"] == "k_nearest"
    assert bench._budget_note(e) == "RRT* budget 37 iterations, not the default 1000; " \
                                    "RRT* rewiring k_nearest, not the default radius"
    default = bench.BenchSettings().e2e_planner()
    assert default.rewiring == "radius"
    plain = {**e, "planner_max_iterations": default.max_iterations, "planner_rewiring": default.rewiring}
    assert bench._budget_note(plain) == ""  # the defaults say nothing
    # A report from before the field ran k_nearest, the default then.
    old = {k: v for k, v in plain.items() if k != "planner_rewiring"}
    assert bench._budget_note(old) == "RRT* rewiring k_nearest, not the default radius"
    assert e["trials"] == 3
    for key in ("total_s", "simulation_s", "reporting_s"):
        assert positive(e[key]), key
    assert e["planning_s"] >= 0 and e["replanning_s"] >= 0
    assert 0 <= e["planning_fraction"] <= 1
    assert sum(e["status_counts"].get(k, 0) for k in e["status_counts"] if k != "total") == 3


def test_machine_labels():
    from bivo_jax.machine import machine_label

    assert machine_label("cpu", "cpu", 2) == "CPU (2 cores)"
    assert machine_label("NVIDIA H100 80GB HBM3", "gpu", 16) == "GPU (H100)"
    assert machine_label("NVIDIA H200", "gpu", 16) == "GPU (H200)"
    assert machine_label("cpu", "cpu") == f"CPU ({os.cpu_count()} cores)"


def test_profile_ops_attributes_op_time_to_source_lines():
    """`bivo_jax.profiling` maps each XLA op of a compiled module to the bivo_jax line it came from."""
    import re

    import jax
    import jax.numpy as jnp

    from bivo_jax import core
    from bivo_jax import profiling

    pos = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.04, 0.0]])
    hlo = jax.jit(lambda p: core.geometry.norm(p[0] - p[1]) * 2.0).lower(pos).compile().as_text()
    where = profiling.source_map(hlo)
    ours = {name for name, stack in where.items() if any(f[1] == "norm" for f in stack)}
    assert ours, "no op traced back to core.geometry.norm"
    events = [{"ph": "X", "name": n, "dur": 1000.0} for n in ours] + [{"ph": "X", "name": "not-an-op", "dur": 5e6}]
    total, by_fn, by_line, by_op = profiling.attribute(hlo, events, iters=2)
    assert total == pytest.approx(0.5 * len(ours))  # 1 ms each over 2 iterations, the unknown event ignored
    assert by_fn["norm"] == pytest.approx(0.5 * len(ours))
    assert all(re.fullmatch(r"geometry\.py:\d+", line) for fn, line in by_line if fn == "norm")
    # each op on its own, with its output shape (float32 here) and its line
    assert {op for op, _, _ in by_op} == ours and all(ms == pytest.approx(0.5) for ms in by_op.values())
    assert all(re.fullmatch(r"f32\[[\d,]*\]\S*", shape) for _, shape, _ in by_op)
    assert all(re.fullmatch(r"geometry\.py:\d+ norm", where) for _, _, where in by_op)


def test_profile_stage_of_an_op_from_its_function_and_shape():
    """`bivo_jax.profiling.stage`: the slots' gather and scatter are slot work at any shape;
    otherwise the first axis tells the whole batch from the slots; tuples and scalars are loop."""
    from bivo_jax.profiling import STAGES, by_stage, stage

    b = 10000
    assert stage("on_slots.<locals>.<lambda>", "f64[10000]{0}", b) == "slots"
    assert stage("on_slots", "s32[313,1]{1,0}", b) == "slots"
    assert stage("advance", "f64[10000,2,3]{2,1,0}", b) == "whole batch"
    assert stage("set_row", "s32[313,2]{1,0}", b) == "slots"
    assert stage("norm", "f64[100000,2]{1,0}", b) == "slots"  # a first axis other than the batch
    assert stage("bookkeeping", "(s64[], f64[10000]{0})", b) == "loop"
    assert stage("_loop.<locals>.cond", "pred[]", b) == "loop"
    ops = {("a", "f64[10000]{0}", "advance.py:1 advance"): 1.0, ("b", "f64[313]{0}", "state.py:2 set_row"): 0.25,
           ("c", "f64[10000]{0}", "slots.py:3 on_slots.<locals>.<lambda>"): 0.5, ("d", "pred[]", "loop.py:4 _loop"): 0.125}
    assert dict(by_stage(ops, b)) == {"whole batch": 1.0, "slots": 0.75, "loop": 0.125}
    assert list(by_stage({}, b)) == list(STAGES)


def test_profile_by_scope_gives_op_time_to_the_stages_named_scopes():
    """`bivo_jax.profiling.by_scope`: an op's time goes to the docs/model.md §6 stage of the innermost
    stage scope it was traced in (`SCOPES`), the rest to "control"; nothing is patched."""
    import jax
    import jax.numpy as jnp

    from bivo_jax import profiling

    def f(x):
        with jax.named_scope("bookkeeping"):
            y = jnp.sort(x)  # a sort: not fused with its neighbours
        with jax.named_scope("advance"):
            with jax.named_scope("collision_run"):
                z = jnp.sort(y * 3.0)[::-1]
        return jnp.sort(z + y)

    hlo = jax.jit(f).lower(jnp.arange(64.0)).compile().as_text()
    scopes = profiling.scope_map(hlo)
    # the three sorts (not the ops of their comparators, which are named by the primitive alone)
    sorts = {name: path for name, path in scopes.items() if name.startswith("sort") and path[0] == "jit(f)"}
    assert len(sorts) == 3
    events = [{"ph": "X", "name": n, "dur": 2000.0} for n in sorts] + [{"ph": "X", "name": "unknown", "dur": 1e6}]
    got = profiling.by_scope(hlo, events, iters=2)
    assert dict(got) == {"bookkeeping": 1.0, "prediction": 1.0, "motion": 0.0, "control": 1.0}


def test_gpu_throughput_full_run_accounts_for_every_tick():
    """`sweeps.gpu_throughput`'s full run: the device calls it logs (`runner.CallLog`) add up
    to every trial's ticks, each call runs at least as many iterations as any trial advanced,
    and a logged run (`batch.run_chunk_counted`) gives the rows of `runner.simulate` without one."""
    import numpy as np

    from bivo_jax import runner
    from bivo_jax.params import Params
    from sweeps import gpu_throughput

    out = gpu_throughput.measure(12, "float32", 0, 0, True, steady=False, log_calls=True)
    calls = out["calls"]
    assert out["device_calls"] == len(calls) >= 2  # the first call stops for replans
    assert out["iterations"] == sum(c["iterations"] for c in calls)
    assert sum(c["trial_ticks"] for c in calls) == round(out["mean_ticks_per_trial"] * 12)
    assert all(c["trial_ticks"] <= c["iterations"] * c["running"] for c in calls)
    assert out["iterations"] >= out["max_ticks_per_trial"]
    arrs, sc = gpu_throughput.vector_trials(12, Params().n_objects)
    plain = runner.simulate(arrs, Params(), obstacles=sc.obstacles, replanner=gpu_throughput.retreat_straight,
                            precision="float32")
    assert out["statuses"] == {int(k): int(v) for k, v in zip(*np.unique(plain["status"], return_counts=True))}
    assert np.isclose(out["mean_ticks_per_trial"], plain["end_tick"].mean())
    assert {"prepare_s", "collect_s", "device_s", "serve_s", "compile_s"} <= set(out)
    log = runner.CallLog()
    logged = runner.simulate(arrs, Params(), obstacles=sc.obstacles, replanner=gpu_throughput.retreat_straight,
                             precision="float32", log=log)
    for key, v in plain.items():
        np.testing.assert_array_equal(logged[key], v, err_msg=key)
    assert len(log.calls) >= 2 and sum(c.trial_ticks for c in log.calls) == plain["end_tick"].sum()
    assert log.calls[0].running == log.calls[0].rows == 12 and all(c.devices == 1 for c in log.calls)
    assert all(c.iterations >= 1 and c.seconds > 0 for c in log.calls)
    assert log.prepare_s > 0 and log.collect_s > 0


def test_stand_in_replanner_answers_many_as_one_by_one():
    """The full run's stand-in replanner (`RetreatStraight.plan_many`, whole arrays) gives
    the path the readable one-request version gives, including a start at the centre."""
    import numpy as np

    from bivo_jax.replan import ReplanRequest
    from sweeps import gpu_throughput

    def readable(req):
        away = req.start - req.center
        away = away / (np.linalg.norm(away) or 1.0)
        up = np.array([0.0, 0.0, 0.08])
        return np.stack([req.start, req.start + 0.08 * away, req.start + 0.08 * away + up, req.goal + up, req.goal])

    rng = np.random.default_rng(3)
    reqs = [ReplanRequest(kind="deadlock", arm=j % 2, start=rng.normal(size=3), goal=rng.normal(size=3),
                          center=rng.normal(size=3), shape="box", size=0.05, escape="up", seed_index=0, trial=j)
            for j in range(50)]
    reqs[7].center[:] = reqs[7].start  # nowhere to back away from: no NaN, straight up
    many = gpu_throughput.RETREAT_STRAIGHT.plan_many(reqs)
    assert len(many) == len(reqs) and gpu_throughput.RETREAT_STRAIGHT.plan_many([]) == []
    for req, path in zip(reqs, many):
        np.testing.assert_allclose(path, readable(req), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(gpu_throughput.retreat_straight(reqs[3]), many[3])
    assert np.all(np.isfinite(many[7])) and np.allclose(many[7][1], reqs[7].start)


def test_profile_serving_times_each_stage_of_a_serving(capsys):
    """`sweeps.profile_serving` forces trials to ask, serves them, and reports each stage
    per request; it refuses more requests than trials, naming the option."""
    import json

    from sweeps import profile_serving

    profile_serving.main(["--trials", "300", "--requests", "40", "--repeat", "1"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (row["trials"], row["requests"]) == (300, 40)
    for key in ("prepare_s", "read_us", "plan_us", "apply_us", "padded_polylines_us"):
        assert row[key] > 0, key
    assert row["per_request_us"] == pytest.approx(row["read_us"] + row["plan_us"] + row["apply_us"], abs=1e-2)
    with pytest.raises(SystemExit):
        profile_serving.main(["--trials", "10", "--requests", "11"])
    assert "--requests = 11" in capsys.readouterr().err


def test_profile_compile_compiles_each_stage_as_its_own_program(capsys):
    """`sweeps.profile_compile` lowers and compiles stages of the loop on their own: the
    gathered step holds the collision search (a larger program), every part compiles,
    and an unknown part is refused by name."""
    import json

    from sweeps import profile_compile

    profile_compile.main(["--batch", "64", "--parts", "gathered,search,motion"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    parts = row["parts"]
    assert list(parts) == ["gathered", "search", "motion"] and row["batch"] == 64
    for name, r in parts.items():
        assert r["compile_s"] > 0 and r["lower_s"] > 0 and r["ops"] > 0, name
    assert parts["gathered"]["ops"] > parts["search"]["ops"]
    with pytest.raises(SystemExit, match="warp"):
        profile_compile.main(["--batch", "64", "--parts", "motion,warp"])


def test_an_iterations_further_motion_ticks_compile_as_one_loop_body():
    """Ticks 2 … n of an iteration are one loop body: the program is the same size for
    2 and 3 ticks per iteration (unrolled, every tick would add a motion tick's ops)."""
    from sweeps import profile_compile

    ops = {n: profile_compile.profile(64, "float64", ("iteration",), ticks_per_iteration=n)["iteration"]["ops"]
           for n in (2, 3)}
    assert ops[2] == ops[3] > 0
    with pytest.raises(SystemExit):
        profile_compile.main(["--batch", "64", "--ticks-per-iteration", "-1"])
