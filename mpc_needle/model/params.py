"""Needle, tissue and discretisation parameters, and their TOML files.

All quantities are SI: metres, pascals, newtons per square metre (stiffness
per unit length of needle), degrees only where the name says ``_deg``.

Parameter files live in ``models/needles/*.toml`` and ``models/tissues/*.toml``
(shipped inside the wheel as ``mpc_needle.models``).  A name such as
``"chiba-22g"`` is looked up there; anything that looks like a path (contains a
path separator or ends in ``.toml``) is read from disk instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ParameterError, check_finite, check_positive, check_range
from ..io.schema import Field, Table, describe, load_toml, read_toml, toml_file

TIP_TYPES = ("bevel", "symmetric")
#: Largest accepted interaction stiffness K_T, N/m².  Soft tissues and phantoms
#: are fitted at 1e2-1e4 N/m²; beyond 1e6 the tissue term dwarfs the needle's
#: bending stiffness over a 1 mm cut segment and the model is meaningless.
KT_MAX = 1.0e6
#: Highest polynomial order r of a needle segment.  The basis is built with
#: scipy's ``PPoly.from_spline``, whose FITPACK evaluation supports low degrees
#: only: orders 8 and 9 crash the interpreter (found by tests/model/test_properties.py).
MAX_ORDER = 7


@dataclass(frozen=True)
class NeedleParams:
    """Physical description of a needle.

    Attributes
    ----------
    name : str
        Identifier, e.g. ``"chiba-22g"``.
    youngs_modulus_pa : float
        Young's modulus E of the shaft material, Pa.
    outer_diameter_m, inner_diameter_m : float
        Shaft diameters, m (``inner_diameter_m = 0`` for a solid stylet).
    length_m : float
        Free length of needle between the holder and the tip, m.
    tip : {"bevel", "symmetric"}
        Tip model: a bevel cuts at its sharp point, offset from the axis;
        a symmetric tip cuts on the axis.
    tip_angle_deg : float
        Bevel (or facet) angle, degrees, in (0, 90).
    tip_style : str
        Manufacturer's name for the tip ("chiba", "trocar", ...).
    reference : str
        Catalogue reference.
    """

    name: str
    youngs_modulus_pa: float
    outer_diameter_m: float
    inner_diameter_m: float
    length_m: float
    tip: str
    tip_angle_deg: float
    tip_style: str = ""
    reference: str = ""

    def __post_init__(self) -> None:
        src = f"needle {self.name!r}"
        check_positive("youngs_modulus_pa", self.youngs_modulus_pa, src)
        check_positive("outer_diameter_m", self.outer_diameter_m, src)
        check_finite("inner_diameter_m", self.inner_diameter_m, src)
        if not 0.0 <= self.inner_diameter_m < self.outer_diameter_m:
            raise ParameterError("inner_diameter_m", self.inner_diameter_m,
                                 f"0 <= inner_diameter_m < outer_diameter_m ({self.outer_diameter_m})", src)
        check_positive("length_m", self.length_m, src)
        if self.tip not in TIP_TYPES:
            raise ParameterError("tip", self.tip, " or ".join(TIP_TYPES), src)
        check_finite("tip_angle_deg", self.tip_angle_deg, src)
        if not 0.0 < self.tip_angle_deg < 90.0:
            raise ParameterError("tip_angle_deg", self.tip_angle_deg, "0 < tip_angle_deg < 90", src)

    @property
    def second_moment_m4(self) -> float:
        """Second moment of area I = π (OD⁴ − ID⁴) / 64, m⁴."""
        return math.pi * (self.outer_diameter_m ** 4 - self.inner_diameter_m ** 4) / 64.0

    @property
    def bending_stiffness_nm2(self) -> float:
        """Flexural rigidity E·I, N·m²."""
        return self.youngs_modulus_pa * self.second_moment_m4

    @property
    def cut_offset_m(self) -> float:
        """Lateral distance of the cutting point from the shaft axis, m.

        A single-bevel tip ends in a sharp point on the outer wall, OD/2 from
        the axis whatever the bevel angle; a symmetric tip cuts on the axis.
        """
        return 0.5 * self.outer_diameter_m if self.tip == "bevel" else 0.0

    @property
    def bevel_length_m(self) -> float:
        """Axial length of the bevel face, OD / tan(tip angle), m (informative)."""
        return self.outer_diameter_m / math.tan(math.radians(self.tip_angle_deg))

    def with_tip(self, tip: str) -> "NeedleParams":
        """Return a copy with another tip model."""
        return NeedleParams(**{**self.__dict__, "tip": tip})


@dataclass(frozen=True)
class TissueLayer:
    """One tissue layer along the needle path.

    Attributes
    ----------
    stiffness_n_per_m2 : float
        Interaction stiffness per unit length K_T, N/m².
    thickness_m : float
        Extent of the layer along the curvilinear coordinate l, m;
        ``math.inf`` for the last (deepest) layer.
    name : str
        Label ("skin", "fat", ...).
    stiffness_std_n_per_m2 : float
        Reported spread of K_T (one standard deviation), N/m²; 0 if unknown.
    """

    stiffness_n_per_m2: float
    thickness_m: float = math.inf
    name: str = ""
    stiffness_std_n_per_m2: float = 0.0


@dataclass(frozen=True)
class TissueParams:
    """A tissue: a stack of layers along the insertion path.

    Layers are ordered from the surface (l = 0) downwards along the needle's
    curvilinear coordinate l; K_T is piecewise constant in l.
    """

    name: str
    layers: tuple[TissueLayer, ...]
    youngs_modulus_pa: float = math.nan

    def __post_init__(self) -> None:
        src = f"tissue {self.name!r}"
        if not self.layers:
            raise ParameterError("layers", [], "at least one layer", src)
        for i, layer in enumerate(self.layers):
            check_positive(f"layers[{i}].stiffness_n_per_m2", layer.stiffness_n_per_m2, src)
            if not layer.stiffness_n_per_m2 <= KT_MAX:
                raise ParameterError(f"layers[{i}].stiffness_n_per_m2", layer.stiffness_n_per_m2,
                                     f"0 < K_T <= {KT_MAX:g} N/m² (soft tissue)", src)
            if i < len(self.layers) - 1:
                check_positive(f"layers[{i}].thickness_m", layer.thickness_m, src)
            elif layer.thickness_m != math.inf:
                raise ParameterError(f"layers[{i}].thickness_m", layer.thickness_m,
                                     "omitted on the last layer (it extends to any depth)", src)
            check_finite(f"layers[{i}].stiffness_std_n_per_m2", layer.stiffness_std_n_per_m2, src)
            if not layer.stiffness_std_n_per_m2 >= 0:
                raise ParameterError(f"layers[{i}].stiffness_std_n_per_m2", layer.stiffness_std_n_per_m2, ">= 0", src)

    @classmethod
    def uniform(cls, stiffness_n_per_m2: float, name: str = "uniform") -> "TissueParams":
        """A single infinite layer of stiffness K_T (N/m²)."""
        return cls(name=name, layers=(TissueLayer(float(stiffness_n_per_m2)),))

    def with_stiffness(self, stiffness_n_per_m2: float) -> "TissueParams":
        """Copy with every layer's K_T replaced by one value (N/m²)."""
        layers = tuple(TissueLayer(float(stiffness_n_per_m2), la.thickness_m, la.name, la.stiffness_std_n_per_m2)
                       for la in self.layers)
        return TissueParams(self.name, layers, self.youngs_modulus_pa)

    def scaled(self, factor: float) -> "TissueParams":
        """Copy with every layer's K_T (and its spread) multiplied by ``factor``."""
        layers = tuple(TissueLayer(la.stiffness_n_per_m2 * factor, la.thickness_m, la.name,
                                   la.stiffness_std_n_per_m2 * factor) for la in self.layers)
        return TissueParams(self.name, layers, self.youngs_modulus_pa)

    @property
    def boundaries_m(self) -> np.ndarray:
        """Depths l (m) at which a new layer starts, excluding l = 0."""
        return np.cumsum([la.thickness_m for la in self.layers[:-1]])

    @property
    def stiffnesses(self) -> np.ndarray:
        """K_T of each layer, N/m²."""
        return np.array([la.stiffness_n_per_m2 for la in self.layers])

    def stiffness_at(self, l_m: np.ndarray) -> np.ndarray:
        """K_T (N/m²) at curvilinear depths ``l_m`` (m) below the insertion point."""
        idx = np.searchsorted(self.boundaries_m, l_m, side="right")
        return self.stiffnesses[idx]


@dataclass(frozen=True)
class Discretisation:
    """Numerical resolution of the needle and cut-path splines.

    Attributes
    ----------
    segment_length_m : float
        Target needle segment length h, m; the needle gets
        n = ceil(L / h) equal segments.  Ignored if ``segments`` is given.
    order : int
        Polynomial order r of each needle segment (r >= 3).
    cut_segment_length_m : float
        Length of the order-1 segments of the rest cut path, m.
    segments : int or None
        Explicit number of needle segments n (overrides ``segment_length_m``).
    """

    segment_length_m: float = 0.01
    order: int = 3
    cut_segment_length_m: float = 0.001
    segments: int | None = None

    def __post_init__(self) -> None:
        src = "discretisation"
        check_positive("segment_length_m", self.segment_length_m, src)
        check_positive("cut_segment_length_m", self.cut_segment_length_m, src)
        check_range("order", self.order, 3, MAX_ORDER, src, integer=True)
        if self.segments is not None:
            check_range("segments", self.segments, 1, 400, src, integer=True)

    def segment_count(self, length_m: float) -> int:
        """Number of needle segments n for a needle of length ``length_m`` (m)."""
        if self.segments is not None:
            return int(self.segments)
        n = int(math.ceil(length_m / self.segment_length_m - 1e-9))
        if not 1 <= n <= 400:
            raise ParameterError("segment_length_m", self.segment_length_m,
                                 f"between {length_m / 400:.3g} and {length_m:.3g} m for this needle", "discretisation")
        return n


# ---------------------------------------------------------------------------
# parameter files

def models_dir() -> Path:
    """Directory holding the shipped parameter files (``needles/``, ``tissues/``, ``robots/``).

    In an installed wheel they are package data (``mpc_needle/parameter_files``);
    in a source checkout they are the top-level ``models/`` directory.
    """
    package = Path(__file__).resolve().parents[1]
    for path in (package / "parameter_files", package.parent / "models"):
        if (path / "needles").is_dir():
            return path
    raise FileNotFoundError(f"mpc_needle's parameter files are missing (looked in {package / 'parameter_files'})")


def available(kind: str) -> list[str]:
    """Names of the shipped models of a kind (``"needles"``, ``"tissues"``, ``"robots"``)."""
    return sorted(p.stem for p in (models_dir() / kind).glob("*.toml"))


def resolve_file(kind: str, name_or_path: str | Path) -> Path:
    """The file of a shipped model name, or a user path (which must be an existing ``.toml`` file)."""
    text = str(name_or_path)
    if isinstance(name_or_path, Path) or "/" in text or "\\" in text or text.endswith(".toml"):
        return toml_file(kind[:-1], text)
    path = models_dir() / kind / f"{text}.toml"
    if not path.is_file():
        raise ParameterError(kind[:-1], text, "one of " + ", ".join(available(kind)) + " or a path to a .toml file")
    return path


def located(exc: ParameterError, table: str, source: str) -> ParameterError:
    """The error of a dataclass check, re-addressed to the file and the table the value came from."""
    return ParameterError(f"{table}.{exc.field}", exc.value, exc.allowed, source)


#: The name and free-text keys every parameter file has.
TEXT_FIELDS = (Field("name", "str", required=True, doc="identifier"),
         Field("description", "str", doc="free text"))

#: Schema of ``models/needles/*.toml``.
NEEDLE_SCHEMA = Table("", (Table("needle", (
    *TEXT_FIELDS,
    Field("youngs_modulus_pa", "float", required=True, minimum=1e9, maximum=1e12, unit="Pa",
          doc="Young's modulus E of the shaft: polymers ~3e9, nitinol ~5e10, steel ~2e11, tungsten ~4e11"),
    Field("outer_diameter_m", "float", required=True, minimum=1e-4, maximum=5e-3, unit="m",
          doc="outer diameter OD (34G is 0.18 mm, 10G 3.4 mm)"),
    Field("inner_diameter_m", "float", required=True, minimum=0.0, maximum=5e-3, exclusive_maximum=True, unit="m",
          doc="inner diameter, 0 for a solid stylet; below the outer diameter"),
    Field("length_m", "float", required=True, minimum=0.0, exclusive_minimum=True, maximum=0.5, unit="m",
          doc="free length between the holder and the tip"),
    Field("tip", "str", required=True, choices=TIP_TYPES, doc="bevel: cuts at the sharp point; symmetric: on the axis"),
    Field("tip_angle_deg", "float", required=True, minimum=0.0, maximum=90.0, exclusive_minimum=True,
          exclusive_maximum=True, unit="deg", doc="bevel or facet angle"),
    Field("tip_style", "str", doc="manufacturer's name of the tip (chiba, trocar, ...)"),
    Field("reference", "str", doc="catalogue reference"),
), required=True, doc="one needle"),))

#: Schema of ``models/tissues/*.toml``.
TISSUE_SCHEMA = Table("", (Table("tissue", (
    *TEXT_FIELDS,
    Field("youngs_modulus_pa", "float", minimum=1e2, maximum=1e7, unit="Pa",
          doc="Young's modulus of the tissue (fat ~1e3, gelatin ~5e4, skin up to ~1e6); informative"),
    Table("layers", (
        Field("name", "str", doc="label (skin, fat, ...)"),
        Field("note", "str", doc="free text"),
        Field("stiffness_n_per_m2", "float", required=True, minimum=0.0, exclusive_minimum=True, maximum=KT_MAX,
              unit="N/m²", doc="interaction stiffness per unit length K_T (soft tissues: 1e2-1e4)"),
        Field("thickness_m", "float", minimum=0.0, exclusive_minimum=True, maximum=1.0, unit="m",
              doc="extent along the needle's curvilinear coordinate; required on every layer but the last, "
                  "omitted on the last (it extends to any depth)"),
        Field("stiffness_std_n_per_m2", "float", minimum=0.0, maximum=KT_MAX, unit="N/m²",
              doc="reported spread of K_T (one standard deviation), 0 if unknown"),
    ), required=True, array=True, min_length=1, doc="layers from the surface down"),
), required=True, doc="one tissue"),))


def load_needle(name_or_path: str | Path) -> NeedleParams:
    """Load a needle by shipped name (e.g. ``"chiba-22g"``) or from a TOML path.

    The file is checked against :data:`NEEDLE_SCHEMA`, then by :class:`NeedleParams` (inner < outer diameter).
    """
    path = resolve_file("needles", name_or_path)
    body = load_toml(path, NEEDLE_SCHEMA)["needle"]
    body.pop("description", None)
    try:
        return NeedleParams(**body)
    except ParameterError as exc:
        raise located(exc, "needle", str(path)) from None


def load_tissue(name_or_path: str | Path) -> TissueParams:
    """Load a tissue by shipped name (e.g. ``"gelatin-phantom"``) or from a TOML path.

    The file is checked against :data:`TISSUE_SCHEMA`; a layer above the last needs ``thickness_m``.
    """
    path = resolve_file("tissues", name_or_path)
    body = load_toml(path, TISSUE_SCHEMA)["tissue"]
    layers = body["layers"]
    for i, la in enumerate(layers[:-1]):
        if "thickness_m" not in la:
            field = TISSUE_SCHEMA.field("tissue").field("layers").field("thickness_m")
            raise ParameterError(f"tissue.layers[{i}].thickness_m", "missing",
                                 f"required on every layer but the last: {describe(field)}", str(path))
    try:
        return TissueParams(name=body["name"], youngs_modulus_pa=body.get("youngs_modulus_pa", math.nan),
                            layers=tuple(TissueLayer(stiffness_n_per_m2=la["stiffness_n_per_m2"],
                                                     thickness_m=la.get("thickness_m", math.inf),
                                                     name=la.get("name", ""),
                                                     stiffness_std_n_per_m2=la.get("stiffness_std_n_per_m2", 0.0))
                                         for la in layers))
    except ParameterError as exc:
        raise located(exc, "tissue", str(path)) from None


__all__ = ["NeedleParams", "TissueLayer", "TissueParams", "Discretisation", "load_needle", "load_tissue",
           "available", "models_dir", "read_toml", "TIP_TYPES", "NEEDLE_SCHEMA", "TISSUE_SCHEMA"]
