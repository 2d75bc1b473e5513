"""The simulated phantom: the plant that the estimator and the controllers never see inside.

It is deliberately not the estimator's model:

* a finer discretisation (default 5 mm needle segments of order 5 and a
  0.5 mm cut path, against 1 cm / order 3 / 1 mm);
* its own K_T, drawn per seed from the spread the paper measured over
  insertions at different places of the phantom (3203 ± 1614 N/m²,
  truncated below at 500 N/m²); for a layered tissue the first layer's K_T
  is drawn from its spread and every layer is scaled by the same factor;
* a lateral motion from :mod:`mpc_needle.sim.motion_profiles`, which no
  estimator motion model matches;
* with a plant other than ``ideal`` (:attr:`PhantomSettings.plant`), the plant effects of
  :mod:`mpc_needle.sim.plant_settings`: non-rigid tissue motion, viscoelastic relaxation, stiffening springs,
  layers, and errors of the needle's parameters, of the registration and of the odometry.

With the ``ideal`` plant the needle is the same physical needle (same parameter file, bevel tip), and the plant
is today's phantom, bitwise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ParameterError, check_choice, check_seed
from ..io.schema import Field, check_fields
from ..model.geometry import frame_with_z
from ..model.needle_model import NeedleModel
from ..model.params import Discretisation, NeedleParams, TissueLayer, TissueParams, load_needle, load_tissue
from .motion_profiles import PROFILES, MotionProfile, make_profile
from .plant_draw import PlantDraw, draw_plant
from .plant_needle import PlantNeedle
from .plant_settings import IDEAL, PlantSettings
from .random_streams import stream
from .tissue_field import TissueField

#: Lowest K_T drawn for a phantom, N/m² (the normal spread of the paper reaches below zero).
STIFFNESS_FLOOR = 500.0
#: The viscoelastic creep is stepped every this many s of plant time (τ >= 3 s in the presets: the step lags
#: the needle by under 3 % of a time constant), s.
CREEP_STEP_S = 0.1

#: The user-facing settings of :class:`PhantomSettings` (the ``[scenario.phantom]`` table of scenario files and
#: the needle, tissue and stiffness grid keys of sweeps): declared once, checked by the class itself.
PHANTOM_FIELDS: tuple[Field, ...] = (
    Field("needle", "str", doc="needle parameter file (shipped name or .toml path)"),
    Field("tissue", "str", doc="tissue file whose first layer gives the mean and spread of K_T"),
    Field("stiffness_n_per_m2", "float", minimum=STIFFNESS_FLOOR, maximum=1e6, unit="N/m²",
          doc="the phantom's K_T; omitted: drawn from the tissue file's spread"),
    Field("breathing_amplitude_m", "array", item="float", length=2, minimum=0.0, maximum=0.05, unit="m",
          doc="breathing: range [low, high] of the mean peak-to-peak excursion A_c, drawn per seed"),
    Field("breathing_frequency_hz", "array", item="float", length=2, minimum=0.05, maximum=2.0, unit="Hz",
          doc="breathing: range [low, high] of the mean breathing frequency, drawn per seed"),
)


@dataclass(frozen=True)
class PhantomSettings:
    """How to draw a phantom.

    Attributes
    ----------
    needle : str
        Needle parameter file name or path.
    tissue : str
        Tissue file whose first layer gives the mean and spread of K_T.
    motion : str
        Motion profile, one of :data:`mpc_needle.sim.motion_profiles.PROFILES`.
    duration_s : float
        Length of the motion profile, s.
    discretisation : Discretisation
        The plant's resolution (finer than the estimator's).
    bevel_direction : str
        Bevel side in the base frame at the start.
    max_offset_m : float
        ``manual`` profile: largest translation, m.
    stiffness_n_per_m2 : float or None
        The phantom's (first layer's) K_T, N/m²; None draws it from the
        tissue file's spread.
    motion_until_s : float or None
        ``manual`` profile: no move starts after this time, s.
    plant : PlantSettings
        The plant effects (default ``ideal``: none); see :mod:`mpc_needle.sim.plant_settings`.
    breathing_amplitude_m : tuple of float
        ``breathing`` profile: range of the mean peak-to-peak excursion A_c, m (drawn uniformly per seed; each
        cycle's varies around it).  Default (2, 4) mm: mild, a phantom's; 8-12 mm is free breathing (liver).
    breathing_frequency_hz : tuple of float
        ``breathing`` profile: range of the mean frequency, Hz (default 0.2-0.3 Hz: periods of 3.3-5 s).
    """

    needle: str = "chiba-22g"
    tissue: str = "gelatin-phantom"
    motion: str = "manual"
    duration_s: float = 20.0
    discretisation: Discretisation = field(default_factory=lambda: Discretisation(0.005, 5, 0.5e-3))
    bevel_direction: str = "+y"
    max_offset_m: float = 0.01
    motion_until_s: float | None = None
    stiffness_n_per_m2: float | None = None
    plant: PlantSettings = IDEAL
    breathing_amplitude_m: tuple[float, float] = (2e-3, 4e-3)
    breathing_frequency_hz: tuple[float, float] = (0.2, 0.3)

    def __post_init__(self) -> None:
        check_choice("motion", self.motion, PROFILES, "phantom")
        check_fields(self, PHANTOM_FIELDS, "phantom")
        for name in ("breathing_amplitude_m", "breathing_frequency_hz"):
            pair = tuple(float(v) for v in getattr(self, name))
            if pair[0] > pair[1]:
                raise ParameterError(name, list(pair), "a range [low, high] with low <= high", "phantom")
            object.__setattr__(self, name, pair)
        if not isinstance(self.plant, PlantSettings):
            raise ParameterError("plant", self.plant, "a PlantSettings (see mpc_needle.sim.plant_settings)",
                                 "phantom")


@dataclass(frozen=True)
class PhantomDraw:
    """The drawn parameters of one phantom (reported with every result)."""

    seed: int
    stiffness_n_per_m2: float
    motion: str
    motion_parameters: dict
    max_offset_m: float
    discretisation: dict
    plant: dict = field(default_factory=lambda: {"preset": "ideal"})

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return asdict(self)


class Phantom:
    """Needle in a moving phantom: the ground truth of the simulations.

    Parameters
    ----------
    settings : PhantomSettings
    seed : int
        Seeds K_T and the motion profile.
    functions : ModelFunctions, optional
        Pre-loaded generated functions for the plant discretisation.
    """

    def __init__(self, settings: PhantomSettings | None = None, seed: int = 0, functions=None) -> None:
        self.settings = s = settings or PhantomSettings()
        check_seed(seed, "phantom")
        rng = stream("phantom", seed)
        self.needle: NeedleParams = load_needle(s.needle)
        #: The needle the plant is made of (the file's, but for the plant's parameter errors).
        self.true_needle: NeedleParams = self.needle
        base_tissue: TissueParams = load_tissue(s.tissue)
        layer = base_tissue.layers[0]
        kt = -math.inf
        while kt < STIFFNESS_FLOOR:  # drawn in every case, so that the motion draw does not depend on it
            kt = float(rng.normal(layer.stiffness_n_per_m2, layer.stiffness_std_n_per_m2))
        if s.stiffness_n_per_m2 is not None:
            kt = float(s.stiffness_n_per_m2)
        if len(base_tissue.layers) == 1:
            self.tissue = base_tissue.with_stiffness(kt)
        else:
            self.tissue = base_tissue.scaled(kt / layer.stiffness_n_per_m2)
        kwargs = {}
        if s.motion == "manual":
            kwargs = {"max_offset_m": s.max_offset_m, "active_until_s": s.motion_until_s}
        elif s.motion == "breathing":
            kwargs = {"amplitude_m": s.breathing_amplitude_m, "frequency_hz": s.breathing_frequency_hz}
        self.profile: MotionProfile = make_profile(s.motion, rng, s.duration_s, **kwargs)
        #: Where the model (and the tracker) put the tissue surface; the plant's may differ (registration).
        self.surface_point, self.surface_normal = np.zeros(3), np.array([0.0, 0.0, 1.0])
        self.plant: PlantDraw | None = None
        self.field: TissueField | None = None
        self._odometry = None
        d = s.discretisation
        if s.plant.is_ideal:
            self.model = NeedleModel(self.needle, self.tissue, d, bevel_direction=s.bevel_direction,
                                     functions=functions)
        else:
            self._build_plant(seed, layer, kt, functions)
        plant = {"preset": s.plant.name}
        if self.plant is not None:
            plant.update(settings=s.plant.to_dict(), draw=self.plant.to_dict())
        self.draw = PhantomDraw(int(seed), kt, s.motion, self.profile.parameters, self.profile.max_offset_m,
                                {"segment_length_m": d.segment_length_m, "order": d.order,
                                 "cut_segment_length_m": d.cut_segment_length_m,
                                 "segments": self.model.layout.segments}, plant)
        self._last_t: float | None = None
        self._creep_s = 0.0  # time since the creep was last stepped, s

    def _build_plant(self, seed: int, layer, kt: float, functions) -> None:
        """The plant needle of a non-ideal plant: its draw, needle, tissue, surface, field and odometry."""
        s = self.settings
        self.plant = pd = draw_plant(s.plant, seed, kt, layer.stiffness_n_per_m2, layer.stiffness_std_n_per_m2,
                                     STIFFNESS_FLOOR)
        nd = self.needle
        self.true_needle = replace(nd, youngs_modulus_pa=nd.youngs_modulus_pa * pd.youngs_modulus_factor,
                                   outer_diameter_m=nd.outer_diameter_m * pd.diameter_factor)
        if len(pd.layer_stiffnesses_n_per_m2) > 1:
            bounds = (0.0,) + pd.layer_boundaries_m
            layers = [TissueLayer(k, bounds[i + 1] - bounds[i], f"layer {i + 1}")
                      for i, k in enumerate(pd.layer_stiffnesses_n_per_m2[:-1])]
            layers.append(TissueLayer(pd.layer_stiffnesses_n_per_m2[-1], math.inf,
                                      f"layer {len(pd.layer_stiffnesses_n_per_m2)}"))
            self.tissue = TissueParams(f"{self.tissue.name} (plant layers)", tuple(layers),
                                       self.tissue.youngs_modulus_pa)
        surface = self.surface_point + pd.surface_shift_m * self.surface_normal
        # the quadrature splits at every boundary; one generated variant per preset (its most layers), so that
        # the layer count drawn per seed does not ask for new code
        splits = s.plant.layers[1] - 1 if len(pd.layer_stiffnesses_n_per_m2) > 1 else 0
        self.model = PlantNeedle(self.true_needle, self.tissue, s.discretisation, bevel_direction=s.bevel_direction,
                                 surface_point=surface, surface_normal=self.surface_normal,
                                 functions=None if splits else functions, layer_splits=splits,
                                 cut_offset_m=self.true_needle.cut_offset_m * pd.bevel_offset_factor,
                                 stiffening_d0_m=pd.stiffening_d0_m, iterations=s.plant.fixed_point_iterations,
                                 relaxation_time_s=pd.relaxation_time_s, relaxed_fraction=pd.relaxed_fraction)
        self.field = TissueField(self.profile, pd, surface, self.surface_normal)
        self._holder = (np.asarray(pd.holder_offset_m), Rotation.from_rotvec(pd.holder_rotation_vector).as_matrix())
        if pd.odometry_position_std_m > 0 or pd.odometry_rotation_std_rad > 0:
            self._odometry = stream("odometry", seed)

    def initial_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base pose with the tip on the surface, shaft along the surface normal (where the model puts the
        surface: the robot's registration)."""
        if self.plant is None:
            return self.model.initial_pose()
        return self.surface_point - self.needle.length_m * self.surface_normal, frame_with_z(self.surface_normal)

    def step(self, t_s: float, position: np.ndarray, rotation: np.ndarray) -> None:
        """Advance to time ``t_s`` (s): the phantom takes its profile's motion, the needle base the given pose
        (position in m, rotation matrix; with a holder error, the needle's base is off from it), and the plant's
        needle is solved there."""
        if self.plant is None:
            self.model.tissue_offset = self.profile.at(t_s)
            self.model.update(position, rotation)
            return
        self.model.move_tissue(*self.field.affine(t_s))
        dp, dR = self._holder
        R = np.asarray(rotation, float)
        self.model.update(np.asarray(position, float) + R @ dp, R @ dR)
        if self._last_t is not None:
            self._creep_s += t_s - self._last_t
            if self._creep_s >= CREEP_STEP_S:
                self.model.relax(self._creep_s)
                self._creep_s = 0.0
        self._last_t = float(t_s)

    def odometry(self, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The base pose as the robot's odometry reports it: the true pose, with the plant's odometry noise
        (position in m, rotation matrix; unchanged without noise)."""
        if self._odometry is None:
            return position, rotation
        rng, pd = self._odometry, self.plant
        p = np.asarray(position, float) + rng.normal(0.0, pd.odometry_position_std_m, 3)
        dR = Rotation.from_rotvec(rng.normal(0.0, pd.odometry_rotation_std_rad, 3)).as_matrix()
        return p, dR @ np.asarray(rotation, float)

    def displace(self, rest_m: np.ndarray, t_s: float) -> np.ndarray:
        """Where tissue points at rest (..., 3), m (world), are at time ``t_s`` (s): the plant's displacement field
        (the profile's translation for the ideal plant).  E.g. a target that moves with the tissue."""
        rest = np.asarray(rest_m, float)
        if self.field is None:
            return rest + self.profile.at(t_s)
        return self.field.displace(rest, t_s)

    def motion_ahead(self, t_s: float):
        """The true tissue translation ahead of time ``t_s`` (s) at the tissue point now at the tip: a function
        of τ (s) giving its displacement (m, world) from rest at ``t_s + τ`` -- what a perfect forecast of the
        tissue motion at the tip would say (the oracle's; at τ = 0 it is :attr:`offset`)."""
        tip = self.model.state.tip
        rest = tip - self.model.tissue_offset if self.field is None else self.model.rest_point(tip)
        return lambda tau_s: self.displace(rest, t_s + tau_s) - rest

    @property
    def tip(self) -> np.ndarray:
        """True tip position, m."""
        return self.model.state.tip.copy()

    @property
    def offset(self) -> np.ndarray:
        """True tissue translation, m: the displacement of the tissue point at the tip (the whole tissue's,
        for the ideal plant)."""
        if self.plant is None:
            return self.model.tissue_offset
        tip = self.model.state.tip
        return tip - self.model.rest_point(tip)
