"""Targeting scenario files: one ``[scenario]`` table of targeting settings, validated, into TargetingSettings.

Example (``sims/scenarios/breathing-1hz.toml``)::

    [scenario]
    description = "Predictive control with the UKF, 1 Hz images, breathing tissue"
    controller = "predictive"
    rate_hz = 1.0
    motion = "breathing"

    [scenario.phantom]    # optional: the simulated plant
    needle = "chiba-22g"
    tissue = "gelatin-phantom"
    stiffness_n_per_m2 = 3202.0   # omitted: drawn from the tissue file's spread

Every key is optional (omitted keys take the defaults of
:class:`mpc_needle.targeting.TargetingSettings` and
:class:`mpc_needle.phantom.PhantomSettings`); unknown keys are errors.  Names of
needles, tissues and robots are shipped names or paths relative to the working
directory.  Nothing in the file is executed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .errors import ParameterError
from .estimator_settings import MOTION_MODELS
from .motion_profiles import PROFILES
from .params import KT_MAX, load_needle, load_tissue
from .phantom import STIFFNESS_FLOOR, PhantomSettings
from .robot import load_robot
from .schema import Field, Table, load_toml, toml_file
from .targeting import CONTROLLERS, TargetingSettings

#: The user-facing scalar fields of TargetingSettings, shared by scenario files and the ``[fixed]`` table of sweeps.
SETTINGS_FIELDS: tuple[Field, ...] = (
    Field("controller", "str", choices=CONTROLLERS, doc="base velocity controller"),
    Field("ukf", "bool", doc="update the model's tissue translation with the UKF"),
    Field("rate_hz", "float", minimum=0.0, exclusive_minimum=True, maximum=1000.0, unit="Hz",
          doc="imaging rate; must divide control_rate_hz"),
    Field("motion", "str", choices=PROFILES, doc="phantom motion profile"),
    Field("seed", "int", minimum=0, maximum=2 ** 63, exclusive_maximum=True,
          doc="seed of the phantom and the camera noise"),
    Field("control_rate_hz", "float", minimum=1.0, maximum=1000.0, unit="Hz", doc="controller and camera frame rate"),
    Field("target_depth_m", "float", minimum=0.01, maximum=0.45, unit="m",
          doc="target depth below the surface; also at most 0.9 x the needle length"),
    Field("target_lateral_m", "float", minimum=0.0, maximum=0.03, unit="m",
          doc="target distance from the initial needle axis"),
    Field("target_azimuth_deg", "float", minimum=-360.0, maximum=360.0, unit="deg",
          doc="direction of the target from the axis, from world +x"),
    Field("robot", "str", doc="robot parameter file (shipped name or .toml path)"),
    Field("motion_model", "str", choices=MOTION_MODELS, doc="UKF process model"),
    Field("model_stiffness_n_per_m2", "float", minimum=0.0, exclusive_minimum=True, maximum=KT_MAX, unit="N/m²",
          doc="K_T of the estimator's model (paper: 3202)"),
    Field("tip_bias_time_s", "float", minimum=0.0, maximum=100.0, unit="s",
          doc="time constant of the offset-free tip correction; 0 disables it"),
    Field("time_limit_factor", "float", minimum=1.0, maximum=10.0,
          doc="the run stops after this many times the nominal insertion time"),
    Field("max_stretch_m", "float", minimum=1e-4, maximum=0.1, unit="m",
          doc="tissue-safety bound on the model's lateral stretch (the stretch guard)"),
    Field("unreachable_after_s", "float", minimum=0.1, maximum=1000.0, unit="s",
          doc="the run ends as unreachable once the bound has held the controller back this long"),
)

#: ``[scenario.phantom]``: the simulated plant.
PHANTOM_TABLE = Table("phantom", (
    Field("needle", "str", doc="needle parameter file (shipped name or .toml path)"),
    Field("tissue", "str", doc="tissue file whose first layer gives the mean and spread of K_T"),
    Field("stiffness_n_per_m2", "float", minimum=STIFFNESS_FLOOR, maximum=1e6, unit="N/m²",
          doc="the phantom's K_T; omitted: drawn from the tissue file's spread"),
), doc="the simulated phantom")

#: Schema of ``sims/scenarios/*.toml``.
SCENARIO_SCHEMA = Table("", (Table("scenario", (
    Field("description", "str", doc="free text"),
    *SETTINGS_FIELDS,
    PHANTOM_TABLE,
), required=True, doc="one closed-loop targeting trial"),))


def _check_name(loader: Callable, name: str, field: str, source: str) -> None:
    """Load a named model now, so that an unknown name is reported against the scenario's field."""
    try:
        loader(name)
    except ParameterError as exc:
        if exc.source is not None:  # the named file exists and is itself invalid: that file is at fault
            raise
        raise ParameterError(field, name, exc.allowed, source) from None


def scenario_settings(body: dict, source: str) -> TargetingSettings:
    """TargetingSettings from a validated ``[scenario]`` table (see :data:`SCENARIO_SCHEMA`)."""
    phantom = dict(body.get("phantom", {}))
    for key, loader in (("needle", load_needle), ("tissue", load_tissue)):
        if key in phantom:
            _check_name(loader, phantom[key], f"scenario.phantom.{key}", source)
    if "robot" in body:
        _check_name(load_robot, body["robot"], "scenario.robot", source)
    try:
        ph = PhantomSettings(**phantom)
    except ParameterError as exc:
        raise ParameterError(f"scenario.phantom.{exc.field}", exc.value, exc.allowed, source) from None
    kw = {k: v for k, v in body.items() if k not in ("description", "phantom")}
    try:
        return TargetingSettings(phantom=ph, **kw)
    except ParameterError as exc:
        key = {"rate": "rate_hz"}.get(exc.field, exc.field)  # TargetingSettings names rate_hz after --rate
        raise ParameterError(f"scenario.{key}", exc.value, exc.allowed, source) from None


def load_scenario(path: str | Path) -> TargetingSettings:
    """Read and validate a scenario TOML file into TargetingSettings (see the module docstring)."""
    p = toml_file("scenario", path)
    return scenario_settings(load_toml(p, SCENARIO_SCHEMA)["scenario"], str(p))


__all__ = ["SETTINGS_FIELDS", "PHANTOM_TABLE", "SCENARIO_SCHEMA", "load_scenario", "scenario_settings"]
