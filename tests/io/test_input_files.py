"""Input files (needle, tissue, robot, scenario, sweep) are validated against a schema, and never executed.

Every error names the file, the dotted field path and the allowed range with
its unit.  No simulation runs here.
"""

import ast
import os
import pickle
from dataclasses import replace
from pathlib import Path

import pytest

from mpc_needle.cli import build_parser, main
from mpc_needle.errors import ParameterError
from mpc_needle.experiments.scenario import SCENARIO_SCHEMA, load_scenario
from mpc_needle.experiments.sweep_spec import SWEEP_SCHEMA, load_sweep
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.io.schema import MAX_FILE_BYTES, Field, Table, to_markdown, validate
from mpc_needle.model.params import NEEDLE_SCHEMA, TISSUE_SCHEMA, load_needle, load_tissue, models_dir
from mpc_needle.model.robot_params import ROBOT_SCHEMA, load_robot
from mpc_needle.sim.plant_settings import plant_preset

ROOT = Path(__file__).resolve().parents[2]
SIMS = ROOT / "sims"
MODELS = models_dir()
LOADERS = {"needle": load_needle, "tissue": load_tissue, "robot": load_robot, "scenario": load_scenario,
           "sweep": load_sweep}
BASE = {"needle": MODELS / "needles" / "chiba-22g.toml", "tissue": MODELS / "tissues" / "layered-example.toml",
        "robot": MODELS / "robots" / "needle-holder-6dof.toml",
        "scenario": SIMS / "scenarios" / "paper-targeting.toml", "sweep": SIMS / "sweep-smoke.toml"}


def _edit(text: str, old: str, new: str) -> str:
    assert text.count(old) >= 1, f"{old!r} not in the base file"
    return text.replace(old, new, 1)


def _error(tmp_path: Path, kind: str, text: str) -> tuple[ParameterError, Path]:
    path = tmp_path / f"{kind}-input.toml"
    path.write_text(text)
    with pytest.raises(ParameterError) as exc:
        LOADERS[kind](path)
    return exc.value, path


# (kind, old text, new text, dotted field, pieces of the allowed range); old "" prepends, old None appends
CASES = [
    # unknown keys, top level and nested
    ("needle", "", "colour = 'red'\n", "colour", ["the table [needle]"]),
    ("needle", None, "colour = 'red'\n", "needle.colour", ["[needle] has", "youngs_modulus_pa"]),
    ("needle", None, "[needle.extra]\nx = 1\n", "needle.extra", ["only known keys"]),
    ("tissue", "", "[other]\nx = 1\n", "other", ["the table [tissue]"]),
    ("tissue", 'name = "layered-example"', 'name = "layered-example"\ncolour = 1', "tissue.colour", ["[tissue] has"]),
    ("tissue", 'name = "fat"', 'name = "fat"\ncolour = 1', "tissue.layers[1].colour",
     ["[[tissue.layers]] has", "stiffness_n_per_m2"]),
    ("robot", "", "speed = 3\n", "speed", ["the table [robot]"]),
    ("robot", None, "speed = 3\n", "robot.speed", ["[robot] has", "max_jerk"]),
    ("scenario", "", "[extra]\n", "extra", ["the table [scenario]"]),
    ("scenario", 'seed = 0', 'seed = 0\nspeed = 1.0', "scenario.speed", ["[scenario] has", "target_depth_m"]),
    ("scenario", 'tissue = "gelatin-phantom"', 'tissue = "gelatin-phantom"\nstiffness = 3000.0',
     "scenario.phantom.stiffness",
     ["[scenario.phantom] has needle, tissue, stiffness_n_per_m2"]),
    ("sweep", "", "[other]\nx = 1\n", "other", ["the tables [sweep], [grid], [fixed]"]),
    ("sweep", "seeds = 2", "seeds = 2\nworkers = 4", "sweep.workers", ["[sweep] has", "first_seed"]),
    ("sweep", "ukf = [true]", "ukf = [true]\nspeed = [1]", "grid.speed", ["[grid] has", "motion_model"]),
    ("sweep", "target_depth_m = 0.02", "target_depth_m = 0.02\nseed = 3", "fixed.seed", ["[fixed] has"]),
    # out of range
    ("needle", "length_m = 0.126", "length_m = 0.9", "needle.length_m", ["> 0 and <= 0.5 m"]),
    ("needle", "youngs_modulus_pa = 200e9", "youngs_modulus_pa = 5e6", "needle.youngs_modulus_pa",
     [">= 1e+09 and <= 1e+12 Pa"]),
    ("needle", "tip_angle_deg = 25.0", "tip_angle_deg = 90.0", "needle.tip_angle_deg", ["> 0 and < 90 deg"]),
    ("needle", 'tip = "bevel"', 'tip = "round"', "needle.tip", ['one of "bevel", "symmetric"']),
    ("needle", "inner_diameter_m = 0.48e-3", "inner_diameter_m = 0.9e-3", "needle.inner_diameter_m",
     ["< outer_diameter_m"]),  # cross-field rule: the dataclass, second line of defence
    ("tissue", "stiffness_n_per_m2 = 1500.0", "stiffness_n_per_m2 = 2e6", "tissue.layers[1].stiffness_n_per_m2",
     ["> 0 and <= 1e+06 N/m²"]),
    ("tissue", "thickness_m = 0.015", "thickness_m = 0.0", "tissue.layers[1].thickness_m", ["> 0 and <= 1 m"]),
    ("robot", "servo_rate_hz = 1000.0", "servo_rate_hz = 5.0", "robot.servo_rate_hz", [">= 10 and <= 100000 Hz"]),
    ("robot", "max_jerk = [1.0, 1.0, 1.0, 20.0", "max_jerk = [1.0, 1.0, 1.0, 0.0", "robot.max_jerk[3]",
     ["> 0", "rad/s³"]),
    ("robot", "max_velocity = [0.01, 0.01, 0.01, 0.3, 0.3, 1.5]", "max_velocity = [0.01, 0.01, 0.01]",
     "robot.max_velocity", ["an array of 6 items", "> 0", "m/s"]),
    ("scenario", "target_lateral_m = 0.004", "target_lateral_m = 0.05", "scenario.target_lateral_m",
     [">= 0 and <= 0.03 m"]),
    ("scenario", "time_limit_factor = 2.0", "time_limit_factor = 20.0", "scenario.time_limit_factor",
     [">= 1 and <= 10"]),
    ("scenario", 'tissue = "gelatin-phantom"', 'tissue = "gelatin-phantom"\nstiffness_n_per_m2 = 100.0',
     "scenario.phantom.stiffness_n_per_m2", [">= 500 and <= 1e+06 N/m²"]),
    ("scenario", 'controller = "predictive"', 'controller = "pid"', "scenario.controller",
     ['one of "reactive", "predictive"']),
    ("scenario", "seed = 0", "seed = -1", "scenario.seed", ["an integer >= 0"]),
    ("scenario", "rate_hz = 30.0", "rate_hz = 7.0", "scenario.rate_hz", ["dividing 30 Hz"]),  # dataclass check
    ("scenario", "target_depth_m = 0.08", "target_depth_m = 0.12", "scenario.target_depth_m",
     ["0.01 <= depth <= 0.113 m"]),  # depends on the needle: the dataclass check
    ("sweep", "seeds = 2", "seeds = 0", "sweep.seeds", ["an integer >= 1 and <= 100000"]),
    ("sweep", "rate_hz = [30.0]", "rate_hz = [30.0, 0.0]", "grid.rate_hz[1]", ["> 0 and <= 1000 Hz"]),
    ("sweep", 'motion = ["still", "manual"]', 'motion = ["still", "wobbly"]', "grid.motion[1]",
     ['one of "manual", "breathing", "still"']),
    ("sweep", 'motion = ["still", "manual"]', 'motion = ["still", "still"]', "grid.motion", ["without repeats"]),
    ("sweep", 'motion = ["still", "manual"]', "motion = []", "grid.motion", ["a non-empty array"]),
    ("sweep", "target_depth_m = 0.02", "target_depth_m = 1.0", "fixed.target_depth_m", [">= 0.01 and <= 0.45 m"]),
    # wrong types: string or boolean for a number, NaN and infinities, float for an integer, number for a boolean
    ("needle", "length_m = 0.126", 'length_m = "0.126"', "needle.length_m", ["a finite number > 0 and <= 0.5 m"]),
    ("needle", "length_m = 0.126", "length_m = true", "needle.length_m", ["a finite number > 0 and <= 0.5 m"]),
    ("needle", "youngs_modulus_pa = 200e9", "youngs_modulus_pa = nan", "needle.youngs_modulus_pa",
     ["a finite number >= 1e+09"]),
    ("needle", "outer_diameter_m = 0.70e-3", "outer_diameter_m = inf", "needle.outer_diameter_m",
     ["a finite number >= 0.0001 and <= 0.005 m"]),
    ("needle", 'name = "chiba-22g"', "name = 22", "needle.name", ["a string"]),
    ("tissue", "thickness_m = 0.003", 'thickness_m = "x"', "tissue.layers[0].thickness_m", ["a finite number > 0"]),
    ("tissue", "stiffness_n_per_m2 = 8000.0", "stiffness_n_per_m2 = false", "tissue.layers[0].stiffness_n_per_m2",
     ["a finite number > 0"]),
    ("tissue", "stiffness_n_per_m2 = 4000.0", "stiffness_n_per_m2 = -inf", "tissue.layers[2].stiffness_n_per_m2",
     ["a finite number > 0"]),
    ("robot", "max_velocity = [0.01, 0.01, 0.01,", 'max_velocity = [0.01, "fast", 0.01,', "robot.max_velocity[1]",
     ["a finite number > 0"]),
    ("robot", "max_velocity = [0.01, 0.01, 0.01,", "max_velocity = [0.01, true, 0.01,", "robot.max_velocity[1]",
     ["a finite number > 0"]),
    ("robot", "max_acceleration = [0.05,", "max_acceleration = [nan,", "robot.max_acceleration[0]",
     ["a finite number > 0"]),
    ("robot", "servo_rate_hz = 1000.0", "servo_rate_hz = inf", "robot.servo_rate_hz", ["a finite number >= 10"]),
    ("scenario", "rate_hz = 30.0", "rate_hz = true", "scenario.rate_hz", ["a finite number > 0 and <= 1000 Hz"]),
    ("scenario", "target_depth_m = 0.08", "target_depth_m = nan", "scenario.target_depth_m", ["a finite number"]),
    ("scenario", "tip_bias_time_s = 1.0", "tip_bias_time_s = inf", "scenario.tip_bias_time_s",
     [">= 0 and <= 100 s"]),
    ("scenario", "seed = 0", "seed = 1.5", "scenario.seed", ["an integer"]),
    ("scenario", "ukf = true", "ukf = 1", "scenario.ukf", ["true or false"]),
    ("scenario", 'robot = "needle-holder-6dof"', "robot = 6", "scenario.robot", ["a string"]),
    ("sweep", "seeds = 2", "seeds = 2.0", "sweep.seeds", ["an integer >= 1"]),
    ("sweep", "ukf = [true]", 'ukf = ["yes"]', "grid.ukf[0]", ["true or false"]),
    ("sweep", "rate_hz = [30.0]", "rate_hz = [true]", "grid.rate_hz[0]", ["a finite number > 0"]),
    ("sweep", "rate_hz = [30.0]", 'rate_hz = ["30"]', "grid.rate_hz[0]", ["a finite number > 0"]),
    ("sweep", "rate_hz = [30.0]", "rate_hz = [nan]", "grid.rate_hz[0]", ["a finite number > 0"]),
    ("sweep", "target_lateral_m = 0.002", "target_lateral_m = inf", "fixed.target_lateral_m",
     [">= 0 and <= 0.03 m"]),
    ("sweep", "rate_hz = [30.0]", "rate_hz = 30.0", "grid.rate_hz", ["a non-empty array"]),
    # missing required keys and tables
    ("needle", "length_m = 0.126\n", "", "needle.length_m", ["required", "> 0 and <= 0.5 m"]),
    ("needle", 'tip = "bevel"', "", "needle.tip", ["required", 'one of "bevel", "symmetric"']),
    ("tissue", "stiffness_n_per_m2 = 1500.0\n", "", "tissue.layers[1].stiffness_n_per_m2", ["required", "N/m²"]),
    ("tissue", "thickness_m = 0.015\n", "", "tissue.layers[1].thickness_m", ["every layer but the last", "m"]),
    ("robot", "max_jerk = [1.0, 1.0, 1.0, 20.0, 20.0, 100.0]\n", "", "robot.max_jerk",
     ["required", "an array of 6 items"]),
    ("robot", 'name = "needle-holder-6dof"\n', "", "robot.name", ["required", "a string"]),
    ("scenario", "[scenario]\n", "[scenarios]\n", "scenarios", ["the table [scenario]"]),
    ("sweep", "[grid]\n", "[grids]\n", "grids", ["the tables [sweep], [grid], [fixed]"]),
]


@pytest.mark.parametrize("kind, old, new, field, pieces", CASES,
                         ids=[f"{c[0]}-{c[3]}-{i}" for i, c in enumerate(CASES)])
def test_errors_name_the_file_the_field_and_the_range(tmp_path, kind, old, new, field, pieces):
    text = BASE[kind].read_text()
    text = new + text if old == "" else text + new if old is None else _edit(text, old, new)
    err, path = _error(tmp_path, kind, text)
    msg = str(err)
    assert err.field == field, msg
    assert msg.startswith(f"{path}: invalid {field} = "), msg
    assert err.source == str(path)
    for piece in pieces:
        assert piece in msg, msg


@pytest.mark.parametrize("kind, table", [("needle", "[needle]"), ("tissue", "[tissue]"), ("robot", "[robot]"),
                                         ("scenario", "[scenario]"), ("sweep", "[sweep]")])
def test_missing_table(tmp_path, kind, table):
    err, path = _error(tmp_path, kind, "# nothing here\n")
    assert str(err).startswith(f"{path}: invalid {table[1:-1]} = 'missing'; allowed: required: a table {table}")


def test_missing_tissue_layers(tmp_path):
    err, _ = _error(tmp_path, "tissue", '[tissue]\nname = "t"\n')
    assert err.field == "tissue.layers" and "an array of [[tissue.layers]] tables (at least 1)" in str(err)
    err, _ = _error(tmp_path, "tissue", '[tissue]\nname = "t"\nlayers = []\n')
    assert err.field == "tissue.layers"


def test_unknown_model_name_in_a_scenario_is_reported_against_the_scenario(tmp_path):
    text = _edit(BASE["scenario"].read_text(), 'needle = "chiba-22g"', 'needle = "no-such-needle"')
    err, path = _error(tmp_path, "scenario", text)
    assert err.field == "scenario.phantom.needle" and "chiba-22g" in str(err) and str(path) in str(err)
    text = _edit(BASE["scenario"].read_text(), 'robot = "needle-holder-6dof"', 'robot = "missing.toml"')
    err, _ = _error(tmp_path, "scenario", text)
    assert err.field == "scenario.robot" and "an existing .toml file" in str(err)


def test_an_invalid_file_named_by_a_scenario_is_reported_against_that_file(tmp_path):
    bad = tmp_path / "robot.toml"
    bad.write_text(BASE["robot"].read_text().replace("servo_rate_hz = 1000.0", "servo_rate_hz = 1.0"))
    text = _edit(BASE["scenario"].read_text(), 'robot = "needle-holder-6dof"', f'robot = "{bad}"')
    err, _ = _error(tmp_path, "scenario", text)
    assert err.field == "robot.servo_rate_hz" and err.source == str(bad)


# ---------------------------------------------------------------------------
# every shipped file validates


SHIPPED = ([("needle", p) for p in sorted((MODELS / "needles").glob("*.toml"))]
           + [("tissue", p) for p in sorted((MODELS / "tissues").glob("*.toml"))]
           + [("robot", p) for p in sorted((MODELS / "robots").glob("*.toml"))]
           + [("scenario", p) for p in [*sorted((SIMS / "scenarios").glob("*.toml")), SIMS / "breathing-1hz.toml"]]
           + [("sweep", p) for p in sorted(SIMS.glob("sweep-*.toml"))])


def test_every_kind_has_shipped_files():
    assert {kind for kind, _ in SHIPPED} == set(LOADERS)
    assert len(SHIPPED) >= 11


@pytest.mark.parametrize("kind, path", SHIPPED, ids=[f"{k}-{p.name}" for k, p in SHIPPED])
def test_shipped_files_validate(kind, path):
    assert LOADERS[kind](path) is not None
    if kind in ("needle", "tissue", "robot"):
        assert repr(LOADERS[kind](path.stem)) == repr(LOADERS[kind](path))  # by name, as shipped


def test_paper_scenario_is_the_default_settings_in_the_suites_world():
    """paper-targeting.toml writes out every default, in the suite's world: the realistic plant, the image
    tracker; its name is the file's stem."""
    default = TargetingSettings()
    world = replace(default, tracker_kind="images", scenario="paper-targeting",
                    phantom=replace(default.phantom, plant=plant_preset("realistic")))
    assert load_scenario(SIMS / "scenarios" / "paper-targeting.toml") == world
    s = load_scenario(SIMS / "breathing-1hz.toml")
    assert (s.motion, s.rate_hz, s.motion_model, s.phantom.stiffness_n_per_m2) == ("breathing", 1.0, "periodic", 3202.0)
    assert (s.scenario, s.tracker_kind, s.phantom.plant.name) == ("breathing-1hz", "points", "ideal")
    s = load_scenario(SIMS / "scenarios" / "latency-1hz.toml")
    assert (s.motion, s.rate_hz, s.image_latency_s) == ("manual", 1.0, 0.3)


# ---------------------------------------------------------------------------
# nothing is executed or unpickled


class _Payload:
    """Unpickling this would run a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("kind", list(LOADERS))
def test_python_code_and_pickles_are_rejected_and_never_run(tmp_path, kind):
    marker = tmp_path / "pwned"
    code = f"__import__('os').system('touch {marker}')\n"
    for name, content in (("code.toml", code.encode()), ("script.toml", f"import os\nos.system('touch {marker}')\n"
                                                                         .encode()),
                          ("pickle.toml", pickle.dumps(_Payload(marker))),
                          ("pickle0.toml", pickle.dumps(_Payload(marker), protocol=0))):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(ParameterError) as exc:
            LOADERS[kind](path)
        assert exc.value.source == str(path) and str(path) in str(exc.value)
        assert "TOML" in exc.value.allowed
    assert not marker.exists()


def test_code_in_a_toml_value_is_only_data(tmp_path):
    marker = tmp_path / "pwned"
    code = f"__import__('os').system('touch {marker}')"
    text = BASE["needle"].read_text()
    path = tmp_path / "n.toml"
    path.write_text(_edit(text, 'name = "chiba-22g"', f'name = "{code}"'))
    assert load_needle(path).name == code  # a string, never evaluated
    path.write_text(_edit(text, "length_m = 0.126", f'length_m = "{code}"'))
    with pytest.raises(ParameterError, match="needle.length_m"):
        load_needle(path)
    assert not marker.exists()


@pytest.mark.parametrize("kind", list(LOADERS))
def test_non_toml_paths_are_rejected_clearly(tmp_path, kind):
    load = LOADERS[kind]
    for name in ("../../etc/passwd", "/etc/passwd", str(tmp_path / "x.pkl"), str(tmp_path / "x.py")):
        with pytest.raises(ParameterError) as exc:
            load(name)
        assert "a path to a .toml file" in exc.value.allowed and name in str(exc.value)
    (tmp_path / "dir.toml").mkdir()
    for name in (tmp_path / "dir.toml", tmp_path / "missing.toml"):
        with pytest.raises(ParameterError, match="an existing .toml file"):
            load(name)


def test_oversized_and_binary_files_are_rejected(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text("# " + "x" * MAX_FILE_BYTES + "\n")
    with pytest.raises(ParameterError, match="at most"):
        load_needle(path)
    path.write_bytes(b"\xff\xfe\x00[needle]")
    with pytest.raises(ParameterError, match="UTF-8"):
        load_needle(path)


_FORBIDDEN_BUILTINS = {"eval", "exec", "compile", "__import__"}
_FORBIDDEN_MODULES = {"pickle", "marshal", "shelve", "dill", "cloudpickle", "joblib", "yaml", "runpy", "importlib"}


@pytest.mark.parametrize("module", ["io/schema", "model/params", "model/robot_params", "experiments/scenario",
                                    "experiments/sweep_spec"])
def test_loaders_have_no_code_paths_that_execute_or_unpickle(module):
    tree = ast.parse((ROOT / "mpc_needle" / f"{module}.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert not {a.name.split(".")[0] for a in node.names} & _FORBIDDEN_MODULES
        elif isinstance(node, ast.ImportFrom):
            assert (node.module or "").split(".")[0] not in _FORBIDDEN_MODULES
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            assert node.func.id not in _FORBIDDEN_BUILTINS, ast.unparse(node)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") in ("load", "loads"):
            assert ast.unparse(node.func.value) == "tomllib", ast.unparse(node)  # the only parser used


# ---------------------------------------------------------------------------
# the schema itself


SMALL = Table("", (Table("t", (
    Field("x", "float", required=True, minimum=0.0, maximum=1.0, exclusive_maximum=True, unit="m", doc="a length"),
    Field("n", "int", minimum=1),
    Field("flag", "bool"),
    Field("v", "array", item="float", length=2, unit="m/s"),
    Table("rows", (Field("k", "str", choices=("a", "b")),), array=True),
), required=True),))


def test_validate_converts_ints_and_keeps_the_file_order():
    out = validate({"t": {"v": [1, 2.5], "x": 0, "n": 3, "rows": [{"k": "a"}, {}]}}, SMALL, "f.toml")
    assert out == {"t": {"v": [1.0, 2.5], "x": 0.0, "n": 3, "rows": [{"k": "a"}, {}]}}
    assert type(out["t"]["x"]) is float and type(out["t"]["n"]) is int and list(out["t"]) == ["v", "x", "n", "rows"]


@pytest.mark.parametrize("body, field, allowed", [
    ({"x": 1.0}, "t.x", "a finite number >= 0 and < 1 m"),
    ({"x": True}, "t.x", "a finite number >= 0 and < 1 m"),
    ({"x": 0.5, "n": 0}, "t.n", "an integer >= 1"),
    ({"x": 0.5, "n": True}, "t.n", "an integer >= 1"),
    ({"x": 0.5, "flag": 0}, "t.flag", "true or false"),
    ({"x": 0.5, "v": [1.0, float("nan")]}, "t.v[1]", "a finite number (m/s)"),
    ({"x": 0.5, "v": [1.0]}, "t.v", "an array of 2 items, each a finite number (m/s)"),
    ({"x": 0.5, "rows": [{"k": "c"}]}, "t.rows[0].k", 'one of "a", "b"'),
    ({"x": 0.5, "rows": [{"j": "a"}]}, "t.rows[0].j", "only known keys; [[t.rows]] has k"),
    ({"x": 0.5, "rows": {"k": "a"}}, "t.rows", "an array of [[t.rows]] tables"),
    ({"x": 0.5, "rows": ["a"]}, "t.rows[0]", "a table of the array [[t.rows]]"),
    ({}, "t.x", "required: a finite number >= 0 and < 1 m"),
])
def test_validate_errors(body, field, allowed):
    with pytest.raises(ParameterError) as exc:
        validate({"t": body}, SMALL, "f.toml")
    assert exc.value.field == field and exc.value.allowed == allowed and exc.value.source == "f.toml"


def test_schema_fields_are_checked():
    with pytest.raises(ValueError):
        Field("x", "number")
    with pytest.raises(ValueError):
        Field("x", "array")  # no item kind


@pytest.mark.parametrize("schema", [NEEDLE_SCHEMA, TISSUE_SCHEMA, ROBOT_SCHEMA, SCENARIO_SCHEMA, SWEEP_SCHEMA])
def test_markdown_rendering(schema):
    md = to_markdown(schema)
    lines = md.splitlines()
    assert lines[0].startswith("| field | type | allowed | unit |") and all(ln.count("|") >= 7 for ln in lines)
    if schema is TISSUE_SCHEMA:
        assert "| `tissue.layers[].stiffness_n_per_m2` | number | > 0 and <= 1e+06 | N/m² | yes |" in md
    if schema is ROBOT_SCHEMA:
        assert "| `robot.max_velocity` | array of 6 numbers | > 0 |" in md


# ---------------------------------------------------------------------------
# mpc-needle target --scenario


def target_settings(argv):
    from mpc_needle.cli import target_settings

    return target_settings(build_parser().parse_args(["target", *argv]))


def test_target_scenario_and_command_line_overrides():
    """Without a scenario file ``target`` runs the defaults in compare's plant, the realistic one; with one, the
    file's settings (its plant too), then the options given."""
    from mpc_needle.experiments.comparison import ComparisonSettings

    breathing = str(SIMS / "breathing-1hz.toml")
    assert target_settings([]) == ComparisonSettings().base
    assert target_settings([]) == replace(TargetingSettings(),
                                          phantom=replace(TargetingSettings().phantom, plant=plant_preset("realistic")))
    assert target_settings(["--plant", "ideal"]) == TargetingSettings()
    s = target_settings(["--scenario", breathing])
    assert s == load_scenario(breathing)
    s = target_settings(["--scenario", breathing, "--seed", "4", "--no-ukf", "--controller", "reactive"])
    assert (s.seed, s.ukf, s.controller, s.rate_hz, s.motion, s.motion_model) == (4, False, "reactive", 1.0,
                                                                                  "breathing", "periodic")
    assert target_settings(["--scenario", breathing, "--rate", "30", "--motion", "still"]).rate_hz == 30.0


def test_target_with_a_bad_scenario_exits_2_naming_the_file_and_field(tmp_path, capsys):
    bad = tmp_path / "s.toml"
    bad.write_text("[scenario]\ntarget_lateral_m = 0.5\n")
    assert main(["target", "--scenario", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: invalid scenario.target_lateral_m = 0.5; allowed: a finite number >= 0 and <= 0.03 m" in err
    assert main(["target", "--scenario", "../../etc/passwd"]) == 2
    assert "a path to a .toml file" in capsys.readouterr().err


def test_hostile_sizes_are_clear_errors_not_crashes(tmp_path):
    """A 400-digit number overflows float(); 50 000 nested arrays exhaust the parser's recursion."""
    good = (models_dir() / "needles" / "chiba-22g.toml").read_text()
    assert "length_m = 0.126" in good
    huge = tmp_path / "huge.toml"
    huge.write_text(good.replace("length_m = 0.126", "length_m = 1" + "0" * 400))
    with pytest.raises(ParameterError, match=r"huge\.toml.*length_m"):
        load_needle(huge)
    deep = tmp_path / "deep.toml"
    deep.write_text("[needle]\nname = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(ParameterError, match=r"deep\.toml"):
        load_needle(deep)


# ---------------------------------------------------------------------------
# [scenario.predictive]: the planner's speed bounds, checked by the schema and by PredictiveSettings


def test_a_predictive_table_sets_the_planners_bounds_and_keeps_the_other_defaults(tmp_path):
    from mpc_needle.control.predictive import PredictiveSettings
    path = tmp_path / "scenario-input.toml"
    path.write_text(BASE["scenario"].read_text() + "\n[scenario.predictive]\nmax_lateral_speed_m_s = 0.03\n"
                    "trust_speed_m_s = 0.01\n")
    got = load_scenario(path).predictive
    assert got == replace(PredictiveSettings(), max_lateral_speed_m_s=0.03, trust_speed_m_s=0.01)
    assert load_scenario(SIMS / "scenarios" / "free-breathing.toml").predictive.max_lateral_speed_m_s == 0.03


@pytest.mark.parametrize("text,field,allowed", [
    ("max_lateral_speed_m_s = 0.0", "scenario.predictive.max_lateral_speed_m_s", "> 0 and <= 0.5 m/s"),
    ("trust_rate_rad_s = -1.0", "scenario.predictive.trust_rate_rad_s", "rad/s"),
    ("horizon_s = 2.0", "scenario.predictive.horizon_s", "[scenario.predictive] has"),  # not a file's key
    # each bound in range, but the nominal speed outside [min, max]: PredictiveSettings' check, renamed
    ("insertion_speed_m_s = 0.02\nmax_insertion_speed_m_s = 0.01", "scenario.predictive.insertion_speed_m_s",
     "min_insertion_speed_m_s <= speed <= max_insertion_speed_m_s"),
])
def test_a_bad_predictive_value_is_named_by_its_field(tmp_path, text, field, allowed):
    err, path = _error(tmp_path, "scenario", BASE["scenario"].read_text() + f"\n[scenario.predictive]\n{text}\n")
    assert err.field == field and allowed in str(err) and str(path) in str(err)
