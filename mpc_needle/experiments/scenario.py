"""Targeting scenario files: one ``[scenario]`` table of targeting settings, validated, into TargetingSettings.

Example (``sims/breathing-1hz.toml``)::

    [scenario]
    description = "Predictive control with the UKF, 1 Hz images, breathing tissue"
    controller = "predictive"
    rate_hz = 1.0
    motion = "breathing"

    [scenario.phantom]    # optional: the simulated plant
    needle = "chiba-22g"
    tissue = "gelatin-phantom"
    stiffness_n_per_m2 = 3202.0   # omitted: drawn from the tissue file's spread

    [scenario.predictive]  # optional: the predictive controller's speed bounds
    max_lateral_speed_m_s = 0.03  # a holder fast enough to follow the tissue may plan faster

Every key is optional (omitted keys take the defaults of
:class:`~mpc_needle.experiments.targeting_settings.TargetingSettings` and
:class:`~mpc_needle.sim.phantom.PhantomSettings`); unknown keys are errors.  Names of
needles, tissues and robots are shipped names or paths relative to the working
directory.  Nothing in the file is executed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from ..control.predictive import PredictiveSettings
from ..errors import ParameterError
from ..io.schema import Field, Table, load_toml, toml_file
from ..model.params import load_needle, load_tissue
from ..model.robot_params import load_robot
from ..sim.phantom import PHANTOM_FIELDS, PhantomSettings
from ..sim.plant_settings import PLANT_FIELDS, plant_from_table
from .targeting_settings import TARGETING_FIELDS, TargetingSettings

#: ``[scenario.phantom]``: the simulated plant.
PHANTOM_TABLE = Table("phantom", PHANTOM_FIELDS, doc="the simulated phantom")
#: ``[scenario.plant]``: the plant effects (a preset and overrides; default ideal).
PLANT_TABLE = Table("plant", PLANT_FIELDS, doc="the plant effects (sim/plant_settings.py): a preset and overrides")

#: ``[scenario.predictive]``: the predictive controller's insertion and lateral speed bounds and its trust
#: region (:class:`~mpc_needle.control.predictive.PredictiveSettings`; omitted keys keep its defaults, which
#: were tuned for the slow holder, ``needle-holder-6dof``).  A scenario that names a faster robot lets its
#: plan use the speed: the plan's bounds are the planner's, the robot's own per-axis limits apply as well.
PREDICTIVE_TABLE = Table("predictive", (
    Field("insertion_speed_m_s", "float", minimum=0.0, maximum=0.05, exclusive_minimum=True, unit="m/s",
          doc="nominal insertion speed along the shaft"),
    Field("min_insertion_speed_m_s", "float", minimum=-0.05, maximum=0.05, unit="m/s",
          doc="slowest insertion speed in the plan (0: it may pause; negative: withdraw)"),
    Field("max_insertion_speed_m_s", "float", minimum=0.0, maximum=0.05, exclusive_minimum=True, unit="m/s",
          doc="fastest insertion speed in the plan"),
    Field("max_lateral_speed_m_s", "float", minimum=0.0, maximum=0.5, exclusive_minimum=True, unit="m/s",
          doc="fastest base speed across the shaft in the plan"),
    Field("max_tilt_rate_rad_s", "float", minimum=0.0, maximum=2.0, exclusive_minimum=True, unit="rad/s",
          doc="fastest tilt rate of the base in the plan"),
    Field("trust_speed_m_s", "float", minimum=0.0, maximum=0.5, exclusive_minimum=True, unit="m/s",
          doc="largest change of a planned lateral speed per control period (trust region)"),
    Field("trust_rate_rad_s", "float", minimum=0.0, maximum=2.0, exclusive_minimum=True, unit="rad/s",
          doc="largest change of a planned tilt rate per control period (trust region)"),
), doc="the predictive controller's speed bounds (control/predictive.py)")

#: Schema of ``sims/scenarios/*.toml``.
SCENARIO_SCHEMA = Table("", (Table("scenario", (
    Field("description", "str", doc="free text"),
    *TARGETING_FIELDS,
    PHANTOM_TABLE,
    PLANT_TABLE,
    PREDICTIVE_TABLE,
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
    if "plant" in body:
        try:
            ph = replace(ph, plant=plant_from_table(body["plant"], source))
        except ParameterError as exc:
            raise ParameterError(f"scenario.{exc.field}", exc.value, exc.allowed, source) from None
    kw = {k: v for k, v in body.items() if k not in ("description", "phantom", "plant", "predictive")}
    if "predictive" in body:
        try:
            kw["predictive"] = PredictiveSettings(**body["predictive"])
        except ParameterError as exc:
            raise ParameterError(f"scenario.predictive.{exc.field}", exc.value, exc.allowed, source) from None
    try:
        return TargetingSettings(phantom=ph, **kw)
    except ParameterError as exc:
        raise ParameterError(f"scenario.{exc.field}", exc.value, exc.allowed, source) from None


def load_scenario(path: str | Path) -> TargetingSettings:
    """Read and validate a scenario TOML file into TargetingSettings (see the module docstring)."""
    p = toml_file("scenario", path)
    body = load_toml(p, SCENARIO_SCHEMA)["scenario"]
    return scenario_settings({"scenario": Path(p).stem} | body, str(p))


__all__ = ["PHANTOM_TABLE", "PREDICTIVE_TABLE", "SCENARIO_SCHEMA", "load_scenario", "scenario_settings"]
