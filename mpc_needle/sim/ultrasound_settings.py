"""Settings of the simulated 3-D ultrasound probe: its pose and sweep, image formation, and the distractors.

The defaults put a mechanically swept linear probe (a "wobbler") beside the phantom, 8 cm from the insertion
axis, its beam across the needle: the volume spans 65-95 mm of depth, 110 mm along the insertion axis
(from 5 mm above the tissue surface) and ±20 mm of elevation, in voxels of 0.5 mm, swept at 2 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, check_range

__all__ = ["ProbeSettings", "EchoSettings", "DistractorSettings", "UltrasoundSettings"]


def _unit(name: str, value, source: str) -> np.ndarray:
    v = np.asarray(value, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.linalg.norm(v) > 0:
        raise ParameterError(name, value, "a finite non-zero 3-vector", source)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class ProbeSettings:
    """Where the probe is and how it sweeps.

    Attributes
    ----------
    position_m : tuple of float
        Centre of the transducer face, world, m.
    beam_direction, lateral_direction : tuple of float
        World directions of the beam (depth) and of the array (lateral); made orthonormal, lateral
        corrected to be perpendicular to the beam.  The sweep (elevation) axis is their cross product.
    depth_range_m : tuple of float
        Imaged depths along the beam, m.
    lateral_half_m, elevation_half_m : float
        Half extents of the volume across the beam, m.
    voxel_m : float
        Voxel size, m (about 0.3-0.5 mm in 3-D probes).
    volume_rate_hz : float
        Volumes per second, Hz; a volume is swept during one period, slice by slice.
    latency_s : float
        From the end of a sweep until the volume reaches the tracker, s (transfer and scan conversion).
    """

    position_m: tuple[float, float, float] = (0.08, 0.0, 0.05)
    beam_direction: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    lateral_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    depth_range_m: tuple[float, float] = (0.065, 0.095)
    lateral_half_m: float = 0.055
    elevation_half_m: float = 0.02
    voxel_m: float = 5e-4
    volume_rate_hz: float = 2.0
    latency_s: float = 0.1

    def __post_init__(self) -> None:
        src = "ultrasound probe"
        p = np.asarray(self.position_m, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ParameterError("position_m", self.position_m, "a finite 3-vector (m)", src)
        b = _unit("beam_direction", self.beam_direction, src)
        lat = _unit("lateral_direction", self.lateral_direction, src)
        if abs(float(b @ lat)) > 0.99:
            raise ParameterError("lateral_direction", self.lateral_direction, "a direction not along the beam", src)
        lo, hi = (float(x) for x in self.depth_range_m)
        check_range("depth_range_m[0]", lo, 0.0, 0.3, src, unit="m")
        check_range("depth_range_m[1]", hi, lo + 0.005, 0.3, src, unit="m")
        check_range("lateral_half_m", self.lateral_half_m, 0.005, 0.2, src, unit="m")
        check_range("elevation_half_m", self.elevation_half_m, 0.002, 0.1, src, unit="m")
        check_range("voxel_m", self.voxel_m, 1e-4, 1e-3, src, unit="m")
        check_range("volume_rate_hz", self.volume_rate_hz, 0.1, 30.0, src, unit="Hz")
        check_range("latency_s", self.latency_s, 0.0, 2.0, src, unit="s")

    @property
    def direction(self) -> np.ndarray:
        """Columns: the world directions of depth, lateral and elevation."""
        b = _unit("beam_direction", self.beam_direction, "ultrasound probe")
        lat = _unit("lateral_direction", self.lateral_direction, "ultrasound probe")
        lat = lat - (lat @ b) * b
        lat /= np.linalg.norm(lat)
        return np.column_stack([b, lat, np.cross(b, lat)])

    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        """Voxel counts along depth, lateral and elevation."""
        h = self.voxel_m
        n = lambda extent: int(round(extent / h)) + 1  # noqa: E731
        return n(self.depth_range_m[1] - self.depth_range_m[0]), n(2 * self.lateral_half_m), \
            n(2 * self.elevation_half_m)

    @property
    def origin_m(self) -> np.ndarray:
        """World position of voxel (0, 0, 0), m."""
        R = self.direction
        return np.asarray(self.position_m, float) + self.depth_range_m[0] * R[:, 0] \
            - self.lateral_half_m * R[:, 1] - self.elevation_half_m * R[:, 2]


@dataclass(frozen=True)
class EchoSettings:
    """Image formation by convolution: scatterers, point-spread function, attenuation, log compression.

    Attributes
    ----------
    frequency_mhz : float
        Centre frequency, MHz (sets the wavelength, c = 1540 m/s, and the attenuation).
    attenuation_db_per_cm_mhz : float
        Attenuation, dB/(cm MHz), one way (soft tissue: about 0.5).
    focus_depth_m : float
        Depth of the focus, m; the lateral and elevation beam widths are smallest there.
    axial_sigma_m, lateral_sigma_m, elevation_sigma_m : float
        Standard deviations of the Gaussian point-spread function at the focus, m.
    focal_depth_of_field_m : float
        The beam widens as sqrt(1 + ((d - focus) / this)²) away from the focus, m.
    dynamic_range_db : float
        Displayed dynamic range, dB (0 to 255).
    tissue_level_db : float
        Where the tissue's mean echo at the focus sits below the top of the display, dB.
    needle_echo : float
        Peak echo of a needle perpendicular to the beam, relative to the tissue's RMS echo.
    specular_width_deg : float
        The needle's echo falls as exp(-φ² / 2w²) with φ its angle from perpendicular to the beam, deg.
    reverberations : int
        Echoes of the reverberation tail below the needle.
    reverberation_decay : float
        Each reverberation's echo relative to the previous one.
    shadow : float
        Tissue echo behind the needle, relative to the same tissue unshadowed.
    electronic_noise : float
        RMS of the receiver's noise, relative to the tissue's RMS echo at the focus.
    """

    frequency_mhz: float = 5.0
    attenuation_db_per_cm_mhz: float = 0.5
    focus_depth_m: float = 0.08
    axial_sigma_m: float = 2.5e-4
    lateral_sigma_m: float = 4e-4
    elevation_sigma_m: float = 8e-4
    focal_depth_of_field_m: float = 0.02
    dynamic_range_db: float = 50.0
    tissue_level_db: float = 30.0
    needle_echo: float = 12.0
    specular_width_deg: float = 15.0
    reverberations: int = 3
    reverberation_decay: float = 0.5
    shadow: float = 0.3
    electronic_noise: float = 0.05

    def __post_init__(self) -> None:
        src = "ultrasound echo"
        check_range("frequency_mhz", self.frequency_mhz, 1.0, 20.0, src, unit="MHz")
        check_range("attenuation_db_per_cm_mhz", self.attenuation_db_per_cm_mhz, 0.0, 2.0, src, unit="dB/(cm MHz)")
        check_range("focus_depth_m", self.focus_depth_m, 0.005, 0.3, src, unit="m")
        for name in ("axial_sigma_m", "lateral_sigma_m", "elevation_sigma_m"):
            check_range(name, getattr(self, name), 5e-5, 5e-3, src, unit="m")
        check_range("focal_depth_of_field_m", self.focal_depth_of_field_m, 1e-3, 1.0, src, unit="m")
        check_range("dynamic_range_db", self.dynamic_range_db, 10.0, 100.0, src, unit="dB")
        check_range("tissue_level_db", self.tissue_level_db, 0.0, self.dynamic_range_db, src, unit="dB")
        check_range("needle_echo", self.needle_echo, 0.0, 1000.0, src)
        check_range("specular_width_deg", self.specular_width_deg, 1.0, 90.0, src, unit="deg")
        check_range("reverberations", self.reverberations, 0, 20, src, integer=True)
        check_range("reverberation_decay", self.reverberation_decay, 0.0, 1.0, src)
        check_range("shadow", self.shadow, 0.0, 1.0, src)
        check_range("electronic_noise", self.electronic_noise, 0.0, 10.0, src)

    def sigmas_m(self, depth_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Axial, lateral and elevation point-spread standard deviations at depths ``depth_m``, m."""
        d = np.asarray(depth_m, float)
        widen = np.sqrt(1.0 + ((d - self.focus_depth_m) / self.focal_depth_of_field_m) ** 2)
        return np.full_like(d, self.axial_sigma_m), self.lateral_sigma_m * widen, self.elevation_sigma_m * widen

    def gain(self, depth_m) -> np.ndarray:
        """Two-way attenuation of the echo amplitude at depths ``depth_m`` (m), relative to the focus."""
        d_cm = 100.0 * (np.asarray(depth_m, float) - self.focus_depth_m)
        return 10.0 ** (-self.attenuation_db_per_cm_mhz * self.frequency_mhz * 2.0 * d_cm / 20.0)

    @property
    def wavelength_m(self) -> float:
        """Wavelength at 1540 m/s, m."""
        return 1540.0 / (1e6 * self.frequency_mhz)


@dataclass(frozen=True)
class DistractorSettings:
    """What else is in the volume, drawn per seed.

    Attributes
    ----------
    vessels : int
        Dark tubes (anechoic vessels), 1-3 mm in radius, crossing the volume.
    vessel_echo : float
        Echo inside a vessel, relative to the tissue.
    interfaces : int
        Bright tissue interfaces: planes across the beam, tilted by up to 15°.
    interface_echo : float
        Echo of an interface layer (0.6 mm thick), relative to the tissue.
    lines : int
        Bright line-like structures (a fascia edge, a calcified strand), 2-5 cm long, within 25° of the
        insertion axis and 4-10 mm from it: what a detector searching the whole volume can take for the needle.
    line_echo_range : tuple of float
        Their peak echo, relative to a perpendicular needle's, drawn uniformly in this range.
    """

    vessels: int = 2
    vessel_echo: float = 0.08
    interfaces: int = 1
    interface_echo: float = 4.0
    lines: int = 1
    line_echo_range: tuple[float, float] = (0.6, 1.0)

    def __post_init__(self) -> None:
        src = "ultrasound distractors"
        for name in ("vessels", "interfaces", "lines"):
            check_range(name, getattr(self, name), 0, 10, src, integer=True)
        check_range("vessel_echo", self.vessel_echo, 0.0, 1.0, src)
        check_range("interface_echo", self.interface_echo, 1.0, 100.0, src)
        lo, hi = (float(x) for x in self.line_echo_range)
        check_range("line_echo_range[0]", lo, 0.0, 10.0, src)
        check_range("line_echo_range[1]", hi, lo, 10.0, src)


@dataclass(frozen=True)
class UltrasoundSettings:
    """The simulated probe, its image formation and the scene's distractors."""

    probe: ProbeSettings = field(default_factory=ProbeSettings)
    echo: EchoSettings = field(default_factory=EchoSettings)
    distractors: DistractorSettings = field(default_factory=DistractorSettings)
