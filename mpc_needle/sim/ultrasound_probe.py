"""A simulated 3-D ultrasound probe: volumes swept slice by slice through the moving plant.

Image formation follows the fast convolution simulators: the tissue is a field of random complex scatterers
(fully developed speckle: its envelope is Rayleigh distributed) weighted by an echogenicity map (the
distractors: dark vessels, bright interfaces), convolved with a Gaussian point-spread function whose lateral
and elevation widths grow away from the focus; coherent reflectors (the needle, a bright line-like
distractor) are added, then the envelope is attenuated with depth, log compressed and quantised to 8 bits.

The tissue's scatterers and echogenicity are drawn once per seed in the tissue's rest frame and move with the
plant's tissue translation (to the nearest voxel).  The needle is a bright specular echo whose strength falls
with its angle from perpendicular to the beam, with a reverberation tail below it and a shadow behind it.

Each slice is imaged at its own time with the plant as it is then, so motion during a sweep distorts the
volume as in a real probe: :meth:`UltrasoundProbe.sweep`, called every control period, images the slices
due in that period.  Volume ``n`` is swept during ``[n T - T/2, n T + T/2]`` (T the volume period), so its
capture time, the middle of the sweep, is a multiple of T; it arrives ``latency_s`` after its last slice.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ..errors import ParameterError, check_range
from ..ultrasound.volume import Volume
from .random_streams import stream
from .ultrasound_settings import UltrasoundSettings

__all__ = ["UltrasoundProbe", "NEEDLE_STEP_M"]

#: Arc-length step of the plant's needle as imaged, m.
NEEDLE_STEP_M = 2e-4
#: Margin of the tissue's scatterer field around the volume, m: the largest tissue translation imaged.
FIELD_MARGIN_M = 0.008


class UltrasoundProbe:
    """The probe imaging one plant, seeded.

    Parameters
    ----------
    settings : UltrasoundSettings
    seed : int
        The run's seed: the scatterers, the distractors and the receiver noise.
    period_s : float
        The caller's step, s: :meth:`sweep` images the slices within half a step of the time it is given.
    surface_point_m, surface_normal : array_like, shape (3,)
        The plant's tissue surface at rest (no echo above it: no acoustic coupling).
    needle_diameter_m : float
        Outer diameter of the needle, m (the spacing of its reverberations).
    """

    def __init__(self, settings: UltrasoundSettings, seed: int, *, period_s: float, surface_point_m,
                 surface_normal, needle_diameter_m: float) -> None:
        check_range("period_s", period_s, 1e-4, 10.0, "ultrasound probe", unit="s")
        check_range("needle_diameter_m", needle_diameter_m, 1e-5, 0.01, "ultrasound probe", unit="m")
        self.settings = settings
        self.period_s = float(period_s)
        self.diameter_m = float(needle_diameter_m)
        p = settings.probe
        self.direction = p.direction
        self.origin = p.origin_m
        self.h = p.voxel_m
        self.shape_ijk = p.shape_ijk
        ni, nj, nk = self.shape_ijk
        self.depths_m = p.depth_range_m[0] + self.h * np.arange(ni)
        e = settings.echo
        self._gain = e.gain(self.depths_m).astype(np.float32)
        self._ref = 10.0 ** (e.tissue_level_db / 20.0)  # the display's top, in tissue RMS at the focus
        self._noise = stream("ultrasound-noise", seed)
        scene = stream("ultrasound-scene", seed)
        self._margin = int(math.ceil(FIELD_MARGIN_M / self.h))
        self._field = self._tissue_field(scene, np.asarray(surface_point_m, float), np.asarray(surface_normal, float))
        self._lines = self._line_distractors(scene)
        self.volume_period_s = 1.0 / p.volume_rate_hz
        self._next = 0  # index of the volume being swept
        self._slices: list[np.ndarray] = []
        self._times: list[float] = []
        self._last_t: float | None = None

    # ------------------------------------------------------------------ the scene, drawn once per seed
    def _axes(self) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray, int]:
        """The margin grid: its probe-frame coordinates along depth, lateral and elevation from the volume's
        origin (three 1-D arrays, m, float32), its depths (m) and the margin (voxels)."""
        ni, nj, nk = self.shape_ijk
        M = self._margin
        axes = tuple((self.h * np.arange(-M, n + M)).astype(np.float32) for n in (ni, nj, nk))
        return axes, self.settings.probe.depth_range_m[0] + axes[0].astype(float), M

    @staticmethod
    def _along(axes, v) -> np.ndarray:
        """(q · v) over the grid (nk, nj, ni), q the probe-frame coordinates and ``v`` a probe-frame 3-vector."""
        qi, qj, qk = axes
        return (np.float32(v[2]) * qk)[:, None, None] + (np.float32(v[1]) * qj)[None, :, None] \
            + (np.float32(v[0]) * qi)[None, None, :]

    def _tissue_field(self, rng: np.random.Generator, surface_point: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Complex tissue echo before attenuation, (nk + 2M, nj + 2M, ni + 2M): speckle times echogenicity."""
        e, d = self.settings.echo, self.settings.distractors
        axes, depths, M = self._axes()
        shape = tuple(len(a) for a in axes[::-1])
        raw = (rng.standard_normal(shape, dtype=np.float32) + 1j * rng.standard_normal(shape, dtype=np.float32))
        # the point-spread function at the focus and at the volume's far edge, blended by depth
        sa, sl, se = e.sigmas_m(depths)
        fields = []
        for idx in (int(np.argmin(sl)), int(np.argmax(sl))):
            sig = (se[idx] / self.h, sl[idx] / self.h, sa[idx] / self.h)
            f = ndimage.gaussian_filter(raw.real, sig) + 1j * ndimage.gaussian_filter(raw.imag, sig)
            fields.append(f / np.sqrt(np.mean(np.abs(f) ** 2)))
        w = ((sl - sl.min()) / max(sl.max() - sl.min(), 1e-12)).astype(np.float32)
        speckle = (fields[0] * (1.0 - w) + fields[1] * w).astype(np.complex64)
        speckle /= np.sqrt(np.mean(np.abs(speckle) ** 2))
        R = self.direction
        n = normal / np.linalg.norm(normal)
        # above the surface: no coupling, no echo
        echo = np.where(self._along(axes, R.T @ n) + np.float32((self.origin - surface_point) @ n) < 0.0,
                        np.float32(0.0), np.float32(1.0))
        half = 0.5 * self.h * (np.array(self.shape_ijk) - 1)  # the volume's centre, probe frame from the origin
        sq = (axes[2] ** 2)[:, None, None] + (axes[1] ** 2)[None, :, None] + (axes[0] ** 2)[None, None, :]
        for _ in range(d.vessels):  # a dark tube across the volume
            c = half + rng.uniform([-0.012, -0.04, -0.006], [0.012, 0.04, 0.006])
            u = _unit_near(rng, np.array([0.0, 0.0, 1.0]), 0.8)  # probe frame: mostly along the elevation
            r = rng.uniform(1e-3, 3e-3)
            # |q - c|² - ((q - c) · u)²
            along = self._along(axes, u) - np.float32(c @ u)
            dist2 = sq - 2.0 * self._along(axes, c) + np.float32(c @ c) - along ** 2
            echo[dist2 < r * r] *= d.vessel_echo
        for _ in range(d.interfaces):  # a bright layer across the beam
            nrm = _unit_near(rng, np.array([1.0, 0.0, 0.0]), math.radians(15.0))
            c = half + np.array([rng.uniform(-0.013, 0.013), 0.0, 0.0])
            echo[np.abs(self._along(axes, nrm) - np.float32(c @ nrm)) < 3e-4] *= d.interface_echo
        return speckle * echo

    def _line_distractors(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """Bright line-like structures: (rest-frame points (n, 3), m, peak echo relative to the needle's)."""
        d = self.settings.distractors
        out = []
        centre = self.origin + self.direction @ (0.5 * self.h * (np.array(self.shape_ijk) - 1))
        for _ in range(d.lines):
            length = rng.uniform(0.02, 0.05)
            u = _unit_near(rng, np.array([0.0, 0.0, 1.0]), math.radians(25.0))  # world: near the insertion axis
            side = rng.uniform(0.0, 2 * math.pi)
            away = rng.uniform(0.004, 0.010)
            # across the insertion axis, within the volume's depth and elevation
            across = away * (math.cos(side) * self.direction[:, 0] + math.sin(side) * 0.7 * self.direction[:, 2])
            mid = centre + across + self.direction[:, 1] * rng.uniform(-0.02, 0.02)
            mid[2] = max(mid[2], 0.5 * length + 0.005)  # below the surface
            s = np.arange(-0.5 * length, 0.5 * length, NEEDLE_STEP_M)
            out.append((mid + np.outer(s, u), float(rng.uniform(*d.line_echo_range))))
        return out

    # ------------------------------------------------------------------ imaging
    def slice_time(self, volume: int, k: int) -> float:
        """When slice ``k`` of volume ``volume`` is imaged, s."""
        T, nk = self.volume_period_s, self.shape_ijk[2]
        return volume * T - 0.5 * T + (k + 0.5) * T / nk

    def sweep(self, t_s: float, phantom) -> list[Volume]:
        """Image the slices due within half a step of ``t_s`` (s) with ``phantom`` as it is; the volumes completed.

        ``phantom`` gives ``model.points(arcs)``, ``model.needle.length_m``, ``model.state.inserted_length_m``
        and ``offset`` (the tissue translation, m) -- a :class:`~mpc_needle.sim.phantom.Phantom`.
        """
        if self._last_t is not None and not t_s > self._last_t:
            raise ParameterError("t_s", t_s, f"a time after the last sweep step ({self._last_t:.6g} s)",
                                 "ultrasound probe")
        self._last_t = float(t_s)
        horizon = t_s + 0.5 * self.period_s
        done = []
        needle = None
        nk = self.shape_ijk[2]
        while True:
            k = len(self._slices)
            tk = self.slice_time(self._next, k)
            if tk > horizon + 1e-12:
                break
            if needle is None:
                needle = self._needle(phantom)
            self._slices.append(self._image_slice(k, needle, np.asarray(phantom.offset, float)))
            self._times.append(tk)
            if len(self._slices) == nk:
                done.append(self._finish())
        return done

    def volume_at(self, t_s: float, phantom) -> Volume:
        """A whole volume of ``phantom`` as it is now (no motion during the sweep), its sweep centred on ``t_s``."""
        needle = self._needle(phantom)
        off = np.asarray(phantom.offset, float)
        nk = self.shape_ijk[2]
        T = self.volume_period_s
        data = np.stack([self._image_slice(k, needle, off) for k in range(nk)])
        times = t_s - 0.5 * T + (np.arange(nk) + 0.5) * T / nk
        return self._volume(data, times)

    def _finish(self) -> Volume:
        vol = self._volume(np.stack(self._slices), np.array(self._times))
        self._slices, self._times = [], []
        self._next += 1
        return vol

    def _volume(self, data: np.ndarray, times: np.ndarray) -> Volume:
        p = self.settings.probe
        end = times[-1] + 0.5 * self.volume_period_s / len(times)
        return Volume(data, np.full(3, self.h), self.origin, self.direction, times, end + p.latency_s)

    def _needle(self, phantom) -> tuple[np.ndarray, np.ndarray]:
        """The plant's needle inside the tissue now: points (n, 3) and unit tangents (n, 3), world."""
        m = phantom.model
        L = m.needle.length_m
        inserted = float(m.state.inserted_length_m)
        if inserted <= NEEDLE_STEP_M:
            return np.zeros((0, 3)), np.zeros((0, 3))
        s = np.arange(L - inserted, L + 1e-12, NEEDLE_STEP_M)
        s[-1] = min(s[-1], L)
        pts = np.asarray(m.points(s), float).reshape(-1, 3)
        t = np.gradient(pts, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-15)
        return pts, t

    def _image_slice(self, k: int, needle: tuple[np.ndarray, np.ndarray], offset: np.ndarray) -> np.ndarray:
        """Slice ``k`` (nj, ni), uint8: the tissue moved by ``offset`` (m), the needle and the bright lines."""
        e = self.settings.echo
        ni, nj, _ = self.shape_ijk
        M = self._margin
        shift = np.clip(np.round((offset @ self.direction) / self.h).astype(int), -M, M)
        kk = M + k - shift[2]
        tissue = self._field[kk, M - shift[1]:M - shift[1] + nj, M - shift[0]:M - shift[0] + ni]
        coherent = np.zeros((nj, ni), np.complex64)
        shadow = np.zeros((nj, ni), np.float32)
        pts, tan = needle
        drew = self._splat(coherent, shadow, k, pts, tan, e.needle_echo, e.reverberations)
        for line_pts, echo in self._lines:
            moved = line_pts + offset
            tl = np.gradient(moved, axis=0)
            tl /= np.linalg.norm(tl, axis=1, keepdims=True)
            drew |= self._splat(coherent, None, k, moved, tl, echo * e.needle_echo, 0)
        amp = tissue
        if drew:
            sa, sl, _ = e.sigmas_m(e.focus_depth_m)
            sig = (float(sl) / self.h, float(sa) / self.h)
            coherent = (ndimage.gaussian_filter(coherent.real, sig) + 1j * ndimage.gaussian_filter(coherent.imag, sig))
            # behind the needle (deeper along the beam), the tissue's echo is shadowed
            behind = np.maximum.accumulate(np.minimum(shadow, 1.0), axis=1)
            behind = np.concatenate([np.zeros((nj, 3), np.float32), behind[:, :-3]], axis=1)
            amp = tissue * (1.0 - (1.0 - e.shadow) * behind) + coherent
        noise = e.electronic_noise * (self._noise.standard_normal((nj, ni), dtype=np.float32)
                                      + 1j * self._noise.standard_normal((nj, ni), dtype=np.float32)) / math.sqrt(2)
        env = np.abs(amp + noise) * self._gain
        level = 20.0 * np.log10(np.maximum(env, 1e-6) / self._ref)
        return np.clip(255.0 * (level + e.dynamic_range_db) / e.dynamic_range_db, 0, 255).astype(np.uint8)

    def _splat(self, coherent: np.ndarray, shadow: np.ndarray | None, k: int, pts: np.ndarray, tan: np.ndarray,
               echo: float, reverberations: int) -> bool:
        """Add the coherent echo of reflector points near slice ``k`` (bilinear in depth and lateral); True if any."""
        if len(pts) == 0:
            return False
        e = self.settings.echo
        ijk = ((pts - self.origin) @ self.direction) / self.h
        depth = self.settings.probe.depth_range_m[0] + self.h * ijk[:, 0]
        _, _, se = e.sigmas_m(depth)
        de = (ijk[:, 2] - k) * self.h
        near = np.abs(de) < 3.0 * se
        if not near.any():
            return False
        ijk, de, se, depth, t = ijk[near], de[near], se[near], depth[near], tan[near]
        w_el = np.exp(-0.5 * (de / se) ** 2)
        phi = np.arcsin(np.clip(np.abs(t @ self.direction[:, 0]), 0.0, 1.0))
        spec = np.exp(-0.5 * (phi / math.radians(e.specular_width_deg)) ** 2)
        # a reflector's line density: its blurred peak is ``echo`` times the tissue RMS at the focus
        sa = e.axial_sigma_m / self.h
        a = echo * math.sqrt(2 * math.pi) * sa * (NEEDLE_STEP_M / self.h) * w_el * spec
        # a specular reflector's echoes add in phase over the point-spread function (its fall with the angle to
        # the beam is the specular factor above, not an interference of its points)
        phase = np.ones(len(depth), np.complex64)
        ni, nj, _ = self.shape_ijk
        for r in range(reverberations + 1):
            _bilinear(coherent, ijk[:, 1], ijk[:, 0] + r * self.diameter_m / self.h,
                      a * e.reverberation_decay ** r * phase, nj, ni)
        if shadow is not None:
            _bilinear(shadow, ijk[:, 1], ijk[:, 0], w_el * (NEEDLE_STEP_M / self.h), nj, ni)
        return True


def _bilinear(out: np.ndarray, rows: np.ndarray, cols: np.ndarray, values: np.ndarray, n_rows: int,
              n_cols: int) -> None:
    """Add ``values`` at continuous (row, col) positions of ``out``, split bilinearly; outside ones are dropped."""
    r0 = np.floor(rows).astype(int)
    c0 = np.floor(cols).astype(int)
    fr, fc = rows - r0, cols - c0
    for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (1, 0, fr * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 1, fr * fc)):
        r, c = r0 + dr, c0 + dc
        ok = (r >= 0) & (r < n_rows) & (c >= 0) & (c < n_cols)
        np.add.at(out, (r[ok], c[ok]), (values * w)[ok])


def _unit_near(rng: np.random.Generator, axis: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """A random unit vector within ``max_angle_rad`` of ``axis`` (unit)."""
    a = axis / np.linalg.norm(axis)
    other = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, other)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(a, b1)
    ang, rot = rng.uniform(0.0, max_angle_rad), rng.uniform(0.0, 2 * math.pi)
    return math.cos(ang) * a + math.sin(ang) * (math.cos(rot) * b1 + math.sin(rot) * b2)
