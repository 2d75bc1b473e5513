"""The simulated phantom: the plant that the estimator and the controllers never see inside.

It is deliberately not the estimator's model:

* a finer discretisation (default 5 mm needle segments of order 5 and a
  0.5 mm cut path, against 1 cm / order 3 / 1 mm);
* its own K_T, drawn per seed from the spread the paper measured over
  insertions at different places of the phantom (3203 ± 1614 N/m²,
  truncated below at 500 N/m²); for a layered tissue the first layer's K_T
  is drawn from its spread and every layer is scaled by the same factor;
* a lateral motion from :mod:`mpc_needle.sim.motion_profiles`, which no
  estimator motion model matches.

The needle is the same physical needle (same parameter file, bevel tip).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import check_choice, check_seed
from ..io.schema import Field, check_fields
from ..model.needle_model import NeedleModel
from ..model.params import Discretisation, NeedleParams, TissueParams, load_needle, load_tissue
from .motion_profiles import PROFILES, MotionProfile, make_profile
from .random_streams import stream

#: Lowest K_T drawn for a phantom, N/m² (the normal spread of the paper reaches below zero).
STIFFNESS_FLOOR = 500.0

#: The user-facing settings of :class:`PhantomSettings` (the ``[scenario.phantom]`` table of scenario files and
#: the needle, tissue and stiffness grid keys of sweeps): declared once, checked by the class itself.
PHANTOM_FIELDS: tuple[Field, ...] = (
    Field("needle", "str", doc="needle parameter file (shipped name or .toml path)"),
    Field("tissue", "str", doc="tissue file whose first layer gives the mean and spread of K_T"),
    Field("stiffness_n_per_m2", "float", minimum=STIFFNESS_FLOOR, maximum=1e6, unit="N/m²",
          doc="the phantom's K_T; omitted: drawn from the tissue file's spread"),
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

    def __post_init__(self) -> None:
        check_choice("motion", self.motion, PROFILES, "phantom")
        check_fields(self, PHANTOM_FIELDS, "phantom")


@dataclass(frozen=True)
class PhantomDraw:
    """The drawn parameters of one phantom (reported with every result)."""

    seed: int
    stiffness_n_per_m2: float
    motion: str
    motion_parameters: dict
    max_offset_m: float
    discretisation: dict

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
        self.profile: MotionProfile = make_profile(s.motion, rng, s.duration_s, **kwargs)
        self.model = NeedleModel(self.needle, self.tissue, s.discretisation, bevel_direction=s.bevel_direction,
                                 functions=functions)
        d = s.discretisation
        self.draw = PhantomDraw(int(seed), kt, s.motion, self.profile.parameters, self.profile.max_offset_m,
                                {"segment_length_m": d.segment_length_m, "order": d.order,
                                 "cut_segment_length_m": d.cut_segment_length_m,
                                 "segments": self.model.layout.segments})

    def initial_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base pose with the tip on the surface, shaft along the surface normal."""
        return self.model.initial_pose()

    def step(self, t_s: float, position: np.ndarray, rotation: np.ndarray) -> None:
        """Advance to time ``t_s`` (s): the phantom takes its profile's translation (m), the needle base the
        given pose (position in m, rotation matrix), and the plant's needle is solved there."""
        self.model.tissue_offset = self.profile.at(t_s)
        self.model.update(position, rotation)

    @property
    def tip(self) -> np.ndarray:
        """True tip position, m."""
        return self.model.state.tip.copy()

    @property
    def offset(self) -> np.ndarray:
        """True tissue translation, m."""
        return self.model.tissue_offset
