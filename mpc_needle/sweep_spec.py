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

Unknown tables or keys are errors naming the file and the key; values are
checked by the settings classes, whose errors name the field and its range.
Nothing in the file is executed.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

from .errors import ParameterError
from .params import load_tissue, read_toml
from .robot import load_robot
from .phantom import PhantomSettings
from .targeting import TargetingSettings

#: Grid keys and how each sets a trial (all lists in the file).
GRID_KEYS = ("needle", "tissue", "phantom_stiffness_n_per_m2", "motion", "rate_hz", "controller", "ukf",
             "motion_model")
_SWEEP_KEYS = {"name", "description", "seeds", "first_seed"}
_FIXED_ALLOWED = {f.name for f in fields(TargetingSettings)} - {"controller", "ukf", "rate_hz", "motion", "seed",
                                                                 "motion_model", "phantom", "reactive", "predictive",
                                                                 "discretisation", "tracker"}


@dataclass(frozen=True)
class Trial:
    """One trial of a sweep: its grid point, seed, settings and a stable identifier."""

    trial_id: str
    point: tuple[tuple[str, object], ...]
    seed: int
    settings: TargetingSettings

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

    def trials(self) -> list[Trial]:
        """Every trial in a fixed order (grid in file order, then seed)."""
        keys = [k for k, _ in self.grid]
        out = []
        for values in itertools.product(*[v for _, v in self.grid]):
            point = tuple(zip(keys, values))
            for seed in range(self.first_seed, self.first_seed + self.seeds):
                settings = _settings_for(dict(point), seed, dict(self.fixed), self.source)
                # the id covers every setting, so results of an edited spec are never mixed in on --resume
                tid = hashlib.sha256(repr(settings).encode()).hexdigest()[:16]
                out.append(Trial(tid, point, seed, settings))
        return out


def _settings_for(point: dict, seed: int, fixed: dict, source: str) -> TargetingSettings:
    try:
        ph = PhantomSettings()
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
    """Read and validate a sweep TOML file (see the module docstring)."""
    p = Path(path)
    src = str(p)
    data = read_toml(p)
    extra = set(data) - {"sweep", "grid", "fixed"}
    if extra or "sweep" not in data or "grid" not in data:
        raise ParameterError("tables", sorted(data), "[sweep], [grid] and optionally [fixed]", src)
    for table in ("sweep", "grid", "fixed"):
        if table in data and not isinstance(data[table], dict):
            raise ParameterError(table, data[table], f"a [{table}] table", src)
    head = data["sweep"]
    unknown = set(head) - _SWEEP_KEYS
    if unknown:
        raise ParameterError(f"sweep.{sorted(unknown)[0]}", "unknown key", ", ".join(sorted(_SWEEP_KEYS)), src)
    seeds, first = head.get("seeds", 1), head.get("first_seed", 0)
    if not (isinstance(seeds, int) and not isinstance(seeds, bool) and 1 <= seeds <= 100_000):
        raise ParameterError("sweep.seeds", seeds, "integer 1 <= seeds <= 100000", src)
    if not (isinstance(first, int) and not isinstance(first, bool) and first >= 0):
        raise ParameterError("sweep.first_seed", first, "integer >= 0", src)
    grid = []
    for key, values in data["grid"].items():
        if key not in GRID_KEYS:
            raise ParameterError(f"grid.{key}", "unknown key", ", ".join(GRID_KEYS), src)
        if not isinstance(values, list) or not values:
            raise ParameterError(f"grid.{key}", values, "a non-empty list", src)
        if len(set(map(repr, values))) != len(values):
            raise ParameterError(f"grid.{key}", values, "a list without repeated values", src)
        for v in values:
            ok = (isinstance(v, bool) if key == "ukf" else
                  (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
                  if key == "rate_hz" else
                  (v == "drawn" or (isinstance(v, (int, float)) and not isinstance(v, bool)))
                  if key == "phantom_stiffness_n_per_m2" else isinstance(v, str))
            if not ok:
                raise ParameterError(f"grid.{key}", v, _GRID_TYPES[key], src)
        grid.append((key, tuple(values)))
    fixed = data.get("fixed", {})
    for key, value in fixed.items():
        if key not in _FIXED_ALLOWED:
            raise ParameterError(f"fixed.{key}", "unknown key", ", ".join(sorted(_FIXED_ALLOWED)), src)
        if not isinstance(value, (int, float, str, bool)):
            raise ParameterError(f"fixed.{key}", value, "a number, string or boolean", src)
    spec = SweepSpec(str(head.get("name", p.stem)), src, seeds, first, tuple(grid), tuple(sorted(fixed.items())))
    spec.trials()  # validates every trial's settings now, before anything runs
    return spec


_GRID_TYPES = {"needle": "needle names (strings)", "tissue": "tissue names (strings)",
               "phantom_stiffness_n_per_m2": '"drawn" or numbers (N/m²)', "motion": "manual | breathing | still",
               "rate_hz": "imaging rates (Hz)", "controller": "reactive | predictive", "ukf": "true | false",
               "motion_model": "UKF motion models (strings)"}
