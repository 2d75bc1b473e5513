"""What makes the plant differ from the estimator's model: the plant effects and their presets.

Each effect is a documented, seeded knob of the simulated phantom (:class:`PlantSettings`); the estimator's
model has none of them.  The settings give the *ranges* of the effects; every phantom draws its own values
from them with its seed (:class:`~mpc_needle.sim.plant_draw.PlantDraw`).

Effects, grouped as :data:`EFFECTS` names them:

``motion`` (non-rigid tissue motion)
    The motion profile's lateral translation a(t) becomes a displacement field of depth and time: the lateral
    amplitude scales by 1 + g·depth (g drawn in ±``depth_gradient_per_m``), the tissue turns about the surface
    normal and about a lateral axis through the entry point (angles drawn up to ``rotation_normal_deg`` and
    ``rotation_lateral_deg``) and moves along the insertion axis (up to ``axial_m``), the three in step with
    the lateral motion's magnitude ‖a(t)‖ / max ‖a‖.
``viscoelastic``
    The rest cut path relaxes toward the needle: a standard-linear-solid spring per cut-path node, with a time
    constant drawn in ``relaxation_time_s`` and a relaxed fraction in ``relaxed_fraction``.
``nonlinear``
    The tissue spring stiffens with the needle's lateral offset d from the rest path,
    K(d) = K_T (1 + (d/d₀)²), d₀ drawn in ``stiffening_d0_m``; solved by ``fixed_point_iterations`` linear
    solves with per-station K.
``layers``
    ``layers`` (a range of counts) layers along depth, each with its own K_T drawn from the tissue file's
    spread, their boundaries drawn between 1 and 10 cm deep.
``errors`` (parameter and registration errors)
    The plant's needle: Young's modulus within ±``youngs_modulus_error``, outer diameter within
    ±``diameter_tolerance``, the bevel's cutting offset within ±``bevel_offset_error`` of OD/2; the tissue
    surface ±``surface_error_m`` along its normal from where the model puts it; the needle in its holder off by
    ``holder_offset_m`` and ``holder_tilt_deg`` (constant per seed, random directions); odometry noise of
    ``odometry_position_std_m`` and ``odometry_rotation_std_deg`` on the base pose the estimator and the
    controllers are given.

Presets (:data:`PLANT_PRESETS`): ``ideal`` (none: today's phantom, bitwise), ``realistic`` and ``hard``.
``"<preset>/<effect>"`` (e.g. ``"realistic/viscoelastic"``) is the preset's values of one effect alone: the
rows of an ablation.  The values and their sources are in ``docs/guide/plant-effects.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from ..errors import ParameterError
from ..io.schema import Field, check_fields

__all__ = ["PlantSettings", "PLANT_PRESETS", "EFFECTS", "plant_preset", "plant_from_table", "PLANT_FIELDS",
           "PLANT_NAMES"]


#: The keys of a ``[plant]`` table (scenario and sweep files): ``preset``, then any setting overriding the
#: preset's (the ranges are checked by :class:`PlantSettings`).
PLANT_FIELDS: tuple[Field, ...] = (
    Field("preset", "str", doc='ideal | realistic | hard, or "<preset>/<effect>" (one effect alone)'),
    Field("depth_gradient_per_m", "float", minimum=0.0, maximum=20.0, unit="1/m",
          doc="largest |g| of the lateral amplitude's depth gradient"),
    Field("rotation_normal_deg", "float", minimum=0.0, maximum=10.0, unit="deg",
          doc="largest tissue rotation about the surface normal"),
    Field("rotation_lateral_deg", "float", minimum=0.0, maximum=10.0, unit="deg",
          doc="largest tissue rotation about a lateral axis"),
    Field("axial_m", "float", minimum=0.0, maximum=0.005, unit="m", doc="largest axial tissue displacement"),
    Field("relaxation_time_s", "array", item="float", length=2, minimum=0.0, maximum=3600.0, unit="s",
          doc="range of the viscoelastic time constant"),
    Field("relaxed_fraction", "array", item="float", length=2, minimum=0.0, maximum=0.95,
          doc="range of the relaxed fraction"),
    Field("stiffening_d0_m", "array", item="float", length=2, minimum=0.0, maximum=0.1, unit="m",
          doc="range of d0 of the stiffening springs"),
    Field("fixed_point_iterations", "int", minimum=1, maximum=20, doc="solves per update of the stiffening springs"),
    Field("layers", "array", item="int", length=2, minimum=1, maximum=6, doc="range of the number of layers"),
    Field("youngs_modulus_error", "float", minimum=0.0, maximum=0.5, doc="largest relative error of E"),
    Field("diameter_tolerance", "float", minimum=0.0, maximum=0.2, doc="largest relative error of the OD"),
    Field("bevel_offset_error", "float", minimum=0.0, maximum=1.0,
          doc="largest relative error of the cutting offset"),
    Field("surface_error_m", "float", minimum=0.0, maximum=0.005, unit="m", doc="largest surface position error"),
    Field("holder_offset_m", "float", minimum=0.0, maximum=0.005, unit="m", doc="needle position error in the holder"),
    Field("holder_tilt_deg", "float", minimum=0.0, maximum=5.0, unit="deg", doc="needle angle error in the holder"),
    Field("odometry_position_std_m", "float", minimum=0.0, maximum=1e-3, unit="m",
          doc="odometry position noise (std per axis)"),
    Field("odometry_rotation_std_deg", "float", minimum=0.0, maximum=1.0, unit="deg",
          doc="odometry rotation noise (std per axis)"),
)
PLANT_KEYS = tuple(f.name for f in PLANT_FIELDS)


@dataclass(frozen=True)
class PlantSettings:
    """Ranges of the plant effects (see the module notes); all zero is the ideal plant.

    Attributes
    ----------
    name : str
        Preset this came from (reported with results).
    depth_gradient_per_m : float
        Largest ‖g‖ of the lateral amplitude's depth gradient, 1/m (5 /m: ±50 % over 10 cm).
    rotation_normal_deg, rotation_lateral_deg : float
        Largest tissue rotation about the surface normal and about a lateral axis, deg.
    axial_m : float
        Largest axial tissue displacement along the insertion axis, m.
    relaxation_time_s : tuple of float
        Range of the viscoelastic time constant τ, s ((0, 0): elastic tissue).
    relaxed_fraction : tuple of float
        Range of the fraction of the deflection that relaxes (0-0.95).
    stiffening_d0_m : tuple of float
        Range of d₀ of the stiffening spring, m ((0, 0): linear springs).
    fixed_point_iterations : int
        Linear solves per plant update of the nonlinear springs, warm-started from the last update's stiffnesses
        (2: in a 4 mm lateral move at d₀ = 2 mm the tip is within 0.15 µm of the converged, 12-solve one).
    layers : tuple of int
        Range of the number of tissue layers ((1, 1): the tissue file's layers).
    youngs_modulus_error, diameter_tolerance, bevel_offset_error : float
        Largest relative error of the plant needle's E, outer diameter and cutting offset.
    surface_error_m : float
        Largest error of the surface position along its normal, m.
    holder_offset_m, holder_tilt_deg : float
        The needle's position and angle error in its holder, m and deg.
    odometry_position_std_m, odometry_rotation_std_deg : float
        Odometry noise on the reported base pose, m and deg (standard deviations per axis).
    """

    name: str = "ideal"
    depth_gradient_per_m: float = 0.0
    rotation_normal_deg: float = 0.0
    rotation_lateral_deg: float = 0.0
    axial_m: float = 0.0
    relaxation_time_s: tuple[float, float] = (0.0, 0.0)
    relaxed_fraction: tuple[float, float] = (0.0, 0.0)
    stiffening_d0_m: tuple[float, float] = (0.0, 0.0)
    fixed_point_iterations: int = 2
    layers: tuple[int, int] = (1, 1)
    youngs_modulus_error: float = 0.0
    diameter_tolerance: float = 0.0
    bevel_offset_error: float = 0.0
    surface_error_m: float = 0.0
    holder_offset_m: float = 0.0
    holder_tilt_deg: float = 0.0
    odometry_position_std_m: float = 0.0
    odometry_rotation_std_deg: float = 0.0

    def __post_init__(self) -> None:
        src = f"plant {self.name!r}"
        check_fields(self, PLANT_FIELDS[1:], src)  # every range as the [plant] table declares it
        for name, positive in (("relaxation_time_s", True), ("relaxed_fraction", False), ("stiffening_d0_m", True),
                               ("layers", False)):
            pair = getattr(self, name)
            if pair[0] > pair[1]:
                raise ParameterError(name, list(pair), "a range [low, high] with low <= high", src)
            if positive and pair[1] > 0 and pair[0] <= 0:
                raise ParameterError(name, list(pair), "(0, 0) to switch the effect off, or a range of positive "
                                     "values", src)
            object.__setattr__(self, name, tuple(pair))

    @property
    def is_ideal(self) -> bool:
        """No effect is on: the plant is today's phantom."""
        return all(getattr(self, f) == getattr(IDEAL, f) for f in EFFECT_FIELDS)

    @property
    def non_rigid(self) -> bool:
        """The tissue motion is not a translation (a gradient, rotations or axial motion)."""
        return bool(self.depth_gradient_per_m or self.rotation_normal_deg or self.rotation_lateral_deg
                    or self.axial_m)

    @property
    def viscoelastic(self) -> bool:
        """The rest cut path relaxes toward the needle."""
        return self.relaxation_time_s[1] > 0 and self.relaxed_fraction[1] > 0

    @property
    def nonlinear(self) -> bool:
        """The tissue springs stiffen with the needle's offset."""
        return self.stiffening_d0_m[1] > 0

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}


IDEAL = PlantSettings()

#: The settings of each effect group (see the module notes).
EFFECTS: dict[str, tuple[str, ...]] = {
    "motion": ("depth_gradient_per_m", "rotation_normal_deg", "rotation_lateral_deg", "axial_m"),
    "viscoelastic": ("relaxation_time_s", "relaxed_fraction"),
    "nonlinear": ("stiffening_d0_m",),
    "layers": ("layers",),
    "errors": ("youngs_modulus_error", "diameter_tolerance", "bevel_offset_error", "surface_error_m",
               "holder_offset_m", "holder_tilt_deg", "odometry_position_std_m", "odometry_rotation_std_deg"),
}
EFFECT_FIELDS = tuple(f for group in EFFECTS.values() for f in group)

#: The presets (values and their sources: ``docs/guide/plant-effects.md``).
PLANT_PRESETS: dict[str, PlantSettings] = {
    "ideal": IDEAL,
    "realistic": PlantSettings(
        name="realistic", depth_gradient_per_m=2.5, rotation_normal_deg=1.0, rotation_lateral_deg=1.0,
        axial_m=0.5e-3, relaxation_time_s=(5.0, 30.0), relaxed_fraction=(0.2, 0.6), stiffening_d0_m=(2e-3, 5e-3),
        layers=(2, 3), youngs_modulus_error=0.05, diameter_tolerance=0.02, bevel_offset_error=0.3,
        surface_error_m=0.5e-3, holder_offset_m=0.2e-3, holder_tilt_deg=0.3, odometry_position_std_m=2e-5,
        odometry_rotation_std_deg=0.02),
    "hard": PlantSettings(
        name="hard", depth_gradient_per_m=5.0, rotation_normal_deg=2.0, rotation_lateral_deg=2.0, axial_m=1e-3,
        relaxation_time_s=(3.0, 15.0), relaxed_fraction=(0.4, 0.8), stiffening_d0_m=(1e-3, 2.5e-3), layers=(3, 4),
        youngs_modulus_error=0.10, diameter_tolerance=0.03, bevel_offset_error=0.5, surface_error_m=1e-3,
        holder_offset_m=0.4e-3, holder_tilt_deg=0.6, odometry_position_std_m=5e-5, odometry_rotation_std_deg=0.05),
}



def plant_preset(name: str) -> PlantSettings:
    """The preset ``name`` (:data:`PLANT_PRESETS`), or ``"<preset>/<effect>"``: that preset's values of one
    effect group of :data:`EFFECTS` alone."""
    if not isinstance(name, str):
        raise ParameterError("plant", name, " | ".join(_preset_names()))
    base, slash, effect = name.partition("/")
    if base not in PLANT_PRESETS or (slash and (base == "ideal" or effect not in EFFECTS)):
        raise ParameterError("plant", name, " | ".join(_preset_names()))
    preset = PLANT_PRESETS[base]
    if not effect:
        return preset
    return replace(IDEAL, name=name, **{f: getattr(preset, f) for f in EFFECTS[effect]})


def plant_from_table(table: dict, source: str | None = None) -> PlantSettings:
    """The plant of a ``[plant]`` table: its ``preset`` (default ``ideal``) with the table's other keys
    overriding the preset's values."""
    unknown = sorted(set(table) - set(PLANT_KEYS))
    if unknown:
        raise ParameterError(f"plant.{unknown[0]}", table[unknown[0]], "one of " + ", ".join(PLANT_KEYS), source)
    try:
        base = plant_preset(table.get("preset", "ideal"))
    except ParameterError as exc:
        raise ParameterError("plant.preset", exc.value, exc.allowed, source) from None
    over = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items() if k != "preset"}
    if not over:
        return base
    try:
        return replace(base, name=f"{base.name}+custom", **over)
    except ParameterError as exc:
        raise ParameterError(f"plant.{exc.field}", exc.value, exc.allowed, source) from None


def _preset_names() -> list[str]:
    return list(PLANT_PRESETS) + [f"{p}/<{'|'.join(EFFECTS)}>" for p in PLANT_PRESETS if p != "ideal"]


#: Every name :func:`plant_preset` accepts.
PLANT_NAMES: tuple[str, ...] = tuple(PLANT_PRESETS) + tuple(f"{p}/{e}" for p in PLANT_PRESETS if p != "ideal"
                                                            for e in EFFECTS)
