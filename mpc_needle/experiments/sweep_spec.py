"""Sweep specifications: a TOML grid of targeting trials, validated before anything runs.

Example (``sims/sweep-smoke.toml``)::

    [sweep]
    name = "smoke"
    seeds = 2             # seeds first_seed .. first_seed + seeds - 1 per grid point
    first_seed = 0

    [grid]                # every combination of these lists
    needle = ["chiba-22g"]
    tissue = ["gelatin-phantom"]
    phantom_stiffness_n_per_m2 = ["drawn"]   # or numbers: the phantom's K_T, N/m²
    motion = ["still", "manual"]
    rate_hz = [30.0]
    controller = ["reactive", "predictive"]
    ukf = [true]

    [fixed]               # any other TargetingSettings field with a scalar value
    target_depth_m = 0.02

    [plant]               # optional: the plant of every trial (a preset and overrides), unless the
    preset = "realistic"  # grid has a plant = [...] list of presets

``plant = ["ideal", "realistic/motion", ...]`` in ``[grid]`` runs each plant preset (see
:mod:`mpc_needle.sim.plant_settings`).

The file is validated against :data:`SWEEP_SCHEMA`: unknown tables or keys,
wrong types and out-of-range values are errors naming the file, the field and
its range; every trial's settings are then built (and checked by the settings
classes) before anything runs.  Nothing in the file is executed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path

from ..errors import ParameterError, check_choice
from ..io.archive import content_id
from ..io.schema import Field, Table, load_toml, toml_file
from ..model.params import load_tissue
from ..model.robot_params import load_robot
from ..sim.phantom import PHANTOM_FIELDS, PhantomSettings
from ..sim.plant_settings import PLANT_FIELDS, PLANT_NAMES, plant_from_table, plant_preset
from ..sim.tracker import TRACKER_KINDS
from .targeting_settings import TARGETING_FIELDS, TargetingSettings

#: Grid keys and how each sets a trial (all lists in the file).
GRID_KEYS = ("needle", "tissue", "phantom_stiffness_n_per_m2", "plant", "motion", "rate_hz", "controller", "ukf",
             "motion_model")


def _grid_field(f: Field, name: str | None = None, **over) -> Field:
    """A grid key: a non-empty list without repeats of values allowed for the setting ``f``."""
    return replace(f, name=name or f.name, kind="array", item=f.kind, required=False, min_length=1, unique=True,
                   doc=f"list of: {f.doc}", **over)


_SETTINGS = {f.name: f for f in TARGETING_FIELDS}
_PHANTOM = {f.name: f for f in PHANTOM_FIELDS}

#: Schema of ``sims/sweep-*.toml``.
SWEEP_SCHEMA = Table("", (
    Table("sweep", (
        Field("name", "str", doc="name of the sweep (default: the file name)"),
        Field("description", "str", doc="free text"),
        Field("seeds", "int", minimum=1, maximum=100_000, doc="seeds per grid point (default 1)"),
        Field("first_seed", "int", minimum=0, maximum=2 ** 63, exclusive_maximum=True,
              doc="seeds first_seed .. first_seed + seeds - 1 (default 0)"),
    ), required=True, doc="the sweep"),
    Table("grid", (
        _grid_field(_PHANTOM["needle"]),
        _grid_field(_PHANTOM["tissue"]),
        _grid_field(_PHANTOM["stiffness_n_per_m2"], "phantom_stiffness_n_per_m2", alternatives=("drawn",)),
        _grid_field(replace(PLANT_FIELDS[0], choices=PLANT_NAMES, doc="plant preset"), "plant"),
        *(_grid_field(_SETTINGS[key]) for key in ("motion", "rate_hz", "controller", "ukf", "motion_model")),
    ), required=True, doc="every combination of these lists is run"),
    Table("fixed", tuple(f for f in TARGETING_FIELDS if f.name not in GRID_KEYS and f.name != "seed"),
          doc="settings shared by every trial"),
    Table("plant", PLANT_FIELDS, doc="the plant of every trial: a preset and overrides (not with a plant grid)"),
))


@dataclass(frozen=True)
class Trial:
    """One targeting trial of a sweep or a comparison: its grid point, seed, settings and a stable identifier.

    Attributes
    ----------
    trial_id : str
        :func:`~mpc_needle.io.archive.content_id` of the settings: equal settings, equal ids.
    point : tuple of (str, value)
        The grid values of the trial.
    seed : int
    settings : TargetingSettings
    keep_series : tuple of str
        Time series of the run to return with its record (e.g. for figures).
    """

    trial_id: str
    point: tuple[tuple[str, object], ...]
    seed: int
    settings: TargetingSettings
    keep_series: tuple[str, ...] = ()

    @classmethod
    def of(cls, settings: TargetingSettings, point: tuple[tuple[str, object], ...],
           keep_series: tuple[str, ...] = ()) -> "Trial":
        """The trial running ``settings``, reported at grid ``point``."""
        return cls(content_id(settings), tuple(point), settings.seed, settings, tuple(keep_series))

    def row_keys(self) -> dict:
        """Grid values and seed, as written in the results table."""
        return {**dict(self.point), "seed": self.seed}


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file."""

    name: str
    source: str
    seeds: int
    first_seed: int
    grid: tuple[tuple[str, tuple], ...]
    fixed: tuple[tuple[str, object], ...]
    plant: tuple[tuple[str, object], ...] = ()

    def with_plant(self, name: str) -> "SweepSpec":
        """This sweep with every trial in the plant preset ``name`` (a ``plant`` grid and a ``[plant]`` table
        are replaced)."""
        plant_preset(name)
        grid = tuple((k, v) for k, v in self.grid if k != "plant") + (("plant", (name,)),)
        return replace(self, grid=grid, plant=())

    def with_tracker(self, kind: str) -> "SweepSpec":
        """This sweep with every trial's ``tracker_kind`` set to ``kind`` (a ``tracker_kind`` grid and its
        ``[fixed]`` value are replaced)."""
        check_choice("tracker_kind", kind, TRACKER_KINDS, self.source)
        grid = tuple((k, v) for k, v in self.grid if k != "tracker_kind")
        fixed = tuple((k, v) for k, v in self.fixed if k != "tracker_kind") + (("tracker_kind", kind),)
        return replace(self, grid=grid, fixed=fixed)

    def trials(self) -> list[Trial]:
        """Every trial in a fixed order (grid in file order, then seed)."""
        keys = [k for k, _ in self.grid]
        out = []
        for values in itertools.product(*[v for _, v in self.grid]):
            point = tuple(zip(keys, values))
            for seed in range(self.first_seed, self.first_seed + self.seeds):
                settings = _settings_for(dict(point), seed, dict(self.fixed), self.source, dict(self.plant))
                # the id covers every setting, so results of an edited spec are never mixed in on --resume
                out.append(Trial.of(settings, point))
        return out


def _settings_for(point: dict, seed: int, fixed: dict, source: str, plant: dict | None = None) -> TargetingSettings:
    try:
        ph = PhantomSettings()
        if "plant" in point:
            ph = replace(ph, plant=plant_preset(point["plant"]))
        elif plant:
            ph = replace(ph, plant=plant_from_table(plant, source))
        if "needle" in point:
            ph = replace(ph, needle=point["needle"])
        if "tissue" in point:
            load_tissue(point["tissue"])
            ph = replace(ph, tissue=point["tissue"])
        k = point.get("phantom_stiffness_n_per_m2", "drawn")
        if k != "drawn":
            ph = replace(ph, stiffness_n_per_m2=float(k))
        kw = {key: point[key] for key in ("motion", "controller", "ukf", "motion_model") if key in point}
        if "rate_hz" in point:
            kw["rate_hz"] = float(point["rate_hz"])
        settings = TargetingSettings(seed=seed, phantom=ph, **kw, **fixed)
        load_robot(settings.robot)
        return settings
    except ParameterError as exc:
        raise ParameterError(exc.field, exc.value, exc.allowed, source) from None
    except (TypeError, ValueError) as exc:  # e.g. a string where a number belongs in [fixed]
        raise ParameterError("fixed", fixed, f"values of the right type ({exc})", source) from None


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep TOML file (see the module docstring and :data:`SWEEP_SCHEMA`)."""
    p = toml_file("spec", path)
    data = load_toml(p, SWEEP_SCHEMA)
    head, grid = data["sweep"], tuple((key, tuple(values)) for key, values in data["grid"].items())
    plant = tuple(sorted(data.get("plant", {}).items()))
    if plant and "plant" in data["grid"]:
        raise ParameterError("plant", dict(plant), "a [plant] table or a plant list in [grid], not both", str(p))
    spec = SweepSpec(str(head.get("name", p.stem)), str(p), head.get("seeds", 1), head.get("first_seed", 0), grid,
                     tuple(sorted(data.get("fixed", {}).items())), plant)
    spec.trials()  # validates every trial's settings now, before anything runs
    return spec
