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

#: Schema of ``sims/scenarios/*.toml``.
SCENARIO_SCHEMA = Table("", (Table("scenario", (
    Field("description", "str", doc="free text"),
    *TARGETING_FIELDS,
    PHANTOM_TABLE,
    PLANT_TABLE,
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
    kw = {k: v for k, v in body.items() if k not in ("description", "phantom", "plant")}
    try:
        return TargetingSettings(phantom=ph, **kw)
    except ParameterError as exc:
        raise ParameterError(f"scenario.{exc.field}", exc.value, exc.allowed, source) from None


def load_scenario(path: str | Path) -> TargetingSettings:
    """Read and validate a scenario TOML file into TargetingSettings (see the module docstring)."""
    p = toml_file("scenario", path)
    body = load_toml(p, SCENARIO_SCHEMA)["scenario"]
    return scenario_settings({"scenario": Path(p).stem} | body, str(p))


__all__ = ["PHANTOM_TABLE", "SCENARIO_SCHEMA", "load_scenario", "scenario_settings"]
