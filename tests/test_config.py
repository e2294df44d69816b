"""bivo_jax.config (TOML + overrides) and Params.validate (docs/model.md §2)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from bivo_jax.config import RUN_KEYS, RunConfig, load_config
from bivo_jax.params import Params
from bivo_jax.scene import DEFAULT_SCENE, Box

FULL = """
[params]
velocity_function = "step"
reset_point = "last"
n_objects = 2
max_time = 60          # an integer for a float field

[scene]
name = "cluttered"
boxes = [
  { center = [0.0, 0.0, 0.0], half_extents = [0.199, 0.278, 0.015] },
  { center = [0.05, 0.0, 0.1], half_extents = [0.01, 0.05, 0.05] },
]

[planner]
planner = "RRTstar"

[run]
n_trials = 5
seed = 3
out = "runs/test"
workers = 2
batch_size = 64
chunk_ticks = 1000
"""


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def fake_planners(monkeypatch):
    """A stand-in `planners` package whose PlannerSettings validates like the real one: config
    tests do not depend on the planners package (nor on OMPL)."""

    @dataclasses.dataclass(frozen=True)
    class PlannerSettings:
        planner: str = "RRTstar"
        max_iterations: int = 5000

        def __post_init__(self):
            if self.max_iterations < 1:
                raise ValueError(f"max_iterations = {self.max_iterations!r}: must be >= 1")

    module = types.ModuleType("planners")
    module.PlannerSettings = PlannerSettings
    monkeypatch.setitem(sys.modules, "planners", module)
    return PlannerSettings


def test_defaults_without_file():
    cfg = load_config()
    assert cfg == RunConfig()
    assert cfg.params == Params() and cfg.scene is DEFAULT_SCENE and cfg.planner == {}
    assert (cfg.n_trials, cfg.seed, cfg.out) == (1000, 0, Path("runs/latest"))
    assert cfg.workers is None and cfg.batch_size is None and cfg.chunk_ticks is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1


def test_full_file(tmp_path, fake_planners):
    cfg = load_config(write(tmp_path, FULL))
    assert cfg.params == Params(velocity_function="step", reset_point="last", n_objects=2, max_time=60.0)
    assert isinstance(cfg.params.max_time, float)
    assert cfg.scene.name == "cluttered" and len(cfg.scene.boxes) == 2
    assert cfg.scene.boxes[1] == Box((0.05, 0.0, 0.1), (0.01, 0.05, 0.05))
    assert cfg.planner == {"planner": "RRTstar"}
    assert (cfg.n_trials, cfg.seed, cfg.out, cfg.workers, cfg.batch_size, cfg.chunk_ticks) == (
        5, 3, Path("runs/test"), 2, 64, 1000,
    )


def test_overrides_beat_the_file(tmp_path, fake_planners):
    path = write(tmp_path, FULL)
    cfg = load_config(
        path,
        params={"velocity_function": "quadratic", "reset_point": None},  # None: option not given
        run={"n_trials": 7, "out": "elsewhere", "seed": None},
    )
    assert cfg.params.velocity_function == "quadratic"
    assert cfg.params.reset_point == "last"  # from the file
    assert cfg.params.n_objects == 2
    assert (cfg.n_trials, cfg.seed, cfg.out) == (7, 3, Path("elsewhere"))


@pytest.mark.parametrize(
    "text, key",
    [
        ("[parms]\nv0 = 0.3\n", "parms"),
        ("n_trials = 3\n", "n_trials"),
        ("[run]\ntrails = 3\n", "trails"),
        ("[params]\nvelocity = 'step'\n", "velocity"),
        ("[scene]\nbowls = [0, 0, 0.1]\n", "bowls"),
    ],
)
def test_unknown_key_is_named_with_the_file(tmp_path, text, key):
    path = write(tmp_path, text, "bad.toml")
    with pytest.raises(ValueError) as info:
        load_config(path)
    assert key in str(info.value) and "bad.toml" in str(info.value)


@pytest.mark.parametrize(
    "text, field",
    [
        ("[params]\nsafety_radius = 0.2\n", "safety_radius"),
        ("[params]\nvelocity_function = 'cubic'\n", "velocity_function"),
        ("[params]\nv0 = 'fast'\n", "v0"),
        ("[run]\nn_trials = 0\n", "n_trials"),
        ("[run]\nseed = -1\n", "seed"),
        ("[run]\nworkers = 1.5\n", "workers"),
        ("[run]\nbatch_size = 0\n", "batch_size"),
        ("[scene]\nbowl = [0, 0]\n", "bowl"),
    ],
)
def test_bad_value_names_the_field(tmp_path, text, field):
    path = write(tmp_path, text, "bad.toml")
    with pytest.raises(ValueError) as info:
        load_config(path)
    assert field in str(info.value) and "bad.toml" in str(info.value)


def test_bad_override_names_the_field():
    with pytest.raises(ValueError, match="n_objects"):
        load_config(params={"n_objects": 0})
    with pytest.raises(ValueError, match="n_trials"):
        load_config(run={"n_trials": -5})


def test_missing_or_malformed_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(write(tmp_path, "[params\n"))
    with pytest.raises(ValueError, match="must be a table"):
        load_config(write(tmp_path, "params = 3\n"))


def test_readme_config_example_loads(tmp_path):
    """The complete example in README.md is a valid config showing every table."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    example = readme.split("```toml\n", 1)[1].split("```", 1)[0]
    cfg = load_config(write(tmp_path, example))
    assert cfg.params == Params()
    assert cfg.scene.to_dict() == DEFAULT_SCENE.to_dict()
    assert {"planner", "max_iterations"} <= set(cfg.planner)
    assert (cfg.n_trials, cfg.seed, cfg.out) == (1000, 0, Path("runs/latest"))


def test_planner_table_is_checked_against_planner_settings(tmp_path, fake_planners):
    cfg = load_config(write(tmp_path, "[planner]\nplanner = 'PRMstar'\n"))
    assert cfg.planner == {"planner": "PRMstar"}
    assert cfg.planner_settings() == fake_planners(planner="PRMstar")
    with pytest.raises(ValueError) as info:
        load_config(write(tmp_path, "[planner]\niterations = 3\n", "p.toml"))
    assert "iterations" in str(info.value) and "p.toml" in str(info.value)
    with pytest.raises(ValueError) as info:
        load_config(write(tmp_path, "[planner]\nmax_iterations = 0\n", "p.toml"))
    assert "max_iterations" in str(info.value) and "p.toml" in str(info.value)


def test_run_keys_match_runconfig():
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    assert set(RUN_KEYS) == fields - {"params", "scene", "planner", "arms"}


def test_config_imports_without_ompl():
    code = (
        "import sys; import bivo_jax.config, bivo_jax.results, bivo_jax.cli; "
        "bad = [m for m in ('ompl', 'planners') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---- Params.validate ------------------------------------------------------------

# One out-of-range or wrong-typed value for every Params field. A new field
# without an entry here fails test_every_field_has_a_bad_value.
BAD_VALUES = {
    "v0": [0.0, -0.1, float("nan"), "0.3"],
    "tau": [0.0, 0.5],
    "detection_range": [0.0, 2.0],
    "safety_radius": [0.0, -0.01],
    "pause_time": [-0.1, 61.0],
    "velocity_function": ["cubic"],
    "reset_point": ["middle"],
    "slow_hysteresis": ["on", True],
    "m": [0.0, -1.0],
    "k_scale": [0.0, -1.0],
    "step_speed": [0.0, 0.5],  # above v0
    "deadlock_time": [0.0],
    "deadlock_box": [0.04, 0.2],
    "deadlock_shape": ["cube"],
    "max_replans": [0, 2.5, True],
    "deadlock_escape": ["teleport"],
    "deadlock_resolution": ["nudge", None],
    "collision_distance": [-0.01],
    "max_time": [0.0, float("inf")],
    "n_objects": [0, 3.0],
}


def test_defaults_are_valid():
    assert Params().validate() == Params()


def test_every_field_has_a_bad_value():
    assert set(BAD_VALUES) == {f.name for f in dataclasses.fields(Params)}


@pytest.mark.parametrize("field, value", [(f, v) for f, vs in BAD_VALUES.items() for v in vs])
def test_bad_value_raises_naming_the_field(field, value):
    with pytest.raises(ValueError) as info:
        Params(**{field: value}).validate()
    assert f"{field} = " in str(info.value)


def test_deadlock_box_must_lie_within_detection_range_plus_5cm():
    Params(detection_range=0.05, deadlock_box=0.05).validate()
    Params(detection_range=0.05, deadlock_box=0.10).validate()
    for box in [0.0499, 0.1001]:
        with pytest.raises(ValueError, match="deadlock_box"):
            Params(detection_range=0.05, deadlock_box=box).validate()
    # It follows detection_range: the double-intersection scenario's δc = 0.1.
    Params(detection_range=0.1, deadlock_box=0.1).validate()
    with pytest.raises(ValueError, match="deadlock_box"):
        Params(detection_range=0.1, deadlock_box=0.06).validate()


def test_safety_radius_must_be_below_detection_range():
    Params(safety_radius=0.049).validate()
    for radius in [0.05, 0.06]:
        with pytest.raises(ValueError, match="safety_radius"):
            Params(safety_radius=radius, detection_range=0.05).validate()


def test_k_scale_times_one_plus_m_must_exceed_one():
    Params(k_scale=1.0, m=0.02).validate()
    Params(k_scale=0.99, m=0.02).validate()  # 1.0098 > 1
    for k_scale, m in [(0.5, 0.02), (0.98, 0.02), (0.9, 0.1)]:
        with pytest.raises(ValueError, match="k_scale"):
            Params(k_scale=k_scale, m=m).validate()


def test_from_mapping_rejects_unknown_names():
    with pytest.raises(ValueError, match="velocity"):
        Params.from_mapping({"velocity": "step"})


@pytest.mark.parametrize("table, field", [
    ('model = "volumetric"', "model"),
    ('prediction = "capsule"', "prediction"),  # capsule prediction needs shafts
    ('model = "mjx"\nports = [[0, 0.2]]', "ports"),
    ('model = "mjx"\nsample_every = 0', "sample_every"),
    ('model = "mjx"\nfile = "no/such.xml"', "file"),
    ('actuated = true', "actuated"),  # servos need the MJX model
    ('model = "mjx"\nactuated = 1', "actuated"),
    ('model = "mjx"\nsubsteps = 2', "substeps"),  # only servos are stepped
    ('model = "mjx"\nactuated = true\nsubsteps = 0', "substeps"),
    ('modl = "mjx"', "modl"),
])
def test_an_arms_table_is_validated_naming_the_field(tmp_path, table, field):
    with pytest.raises(ValueError) as info:
        load_config(write(tmp_path, f"[arms]\n{table}\n", "a.toml"))
    message = str(info.value)
    assert "a.toml" in message and "[arms]" in message and field in message and "\n" not in message


def test_an_arms_table_reads_its_keys(tmp_path):
    cfg = load_config(write(tmp_path, '[arms]\nmodel = "mjx"\nprediction = "capsule"\n'
                                      'ports = [[0, 0.21, 0.45], [0, -0.21, 0.45]]\nsample_every = 20\n', "a.toml"))
    assert (cfg.arms.model, cfg.arms.prediction, cfg.arms.sample_every) == ("mjx", "capsule", 20)
    assert cfg.arms.ports == ((0.0, 0.21, 0.45), (0.0, -0.21, 0.45))
    assert load_config().arms.model == "point" and load_config().arms.columns() == {}
    assert "actuated" not in cfg.arms.columns()
    servo = load_config(write(tmp_path, '[arms]\nmodel = "mjx"\nactuated = true\n', "b.toml")).arms
    assert servo.columns()["actuated"] is True and servo.columns()["substeps"] == servo.sample_every
