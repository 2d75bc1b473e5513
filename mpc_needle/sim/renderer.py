"""Grey images of the simulated phantom: the plant's needle in a gel block, as the two cameras film it.

Each image is drawn from the *true* cameras and the plant's true needle:

* a gel background with uneven illumination (a vignette and a ramp) and a
  texture (low-pass noise), fixed per seed and camera; above the tissue
  surface the air is brighter and the surface is a darker line;
* the needle: a dark bar of its outer diameter, projected, with the
  optics' blur as an analytic edge profile (exact to a fraction of a pixel),
  an optional specular streak along its shaft, and its holder above the
  surface where the base is;
* sensor noise: Gaussian, quantised to grey levels, taken from a precomputed
  noise image larger than the frame at a random offset (so a frame costs two
  saturating 8-bit additions, not 300 000 normal draws);
* optionally a partial occlusion: a blob of tissue or a tool crossing the
  view.

The renderer never reads the estimator: it is the world the tracker films.

Assumption: in both views the needle runs along the image columns (the
insertion axis is the image's u axis, as in :func:`~mpc_needle.vision.camera.default_rig`),
so its projection is a function v(u).  A needle tilted more than 60° from
the insertion axis is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy.special import ndtr

from ..errors import ParameterError, check_range
from ..vision.camera import PinholeCamera, StereoRig
from .random_streams import stream

__all__ = ["RenderSettings", "GelRenderer", "UndrawableNeedle"]


class UndrawableNeedle(ParameterError):
    """The needle's image is not one the renderer can draw: its projection must be a function v(u) of the image
    columns within 60° of them (a needle near the insertion axis).  A frame of such a needle is not taken (see
    :class:`~mpc_needle.sim.image_pipeline.ImagePipeline`); any other bad input stays a :class:`ParameterError`."""


#: Margin of the precomputed noise image beyond the frame, px (each frame takes it at a random offset).
NOISE_MARGIN_PX = 64


#: The standard normal CDF, tabulated for the needle's blurred edges.
_PHI_X = np.linspace(-8.0, 8.0, 3201)
_PHI_Y = ndtr(_PHI_X)


def _phi(x: np.ndarray) -> np.ndarray:
    """The standard normal CDF by linear interpolation of a table (error below 1e-6, 5x faster than ndtr)."""
    return np.interp(x, _PHI_X, _PHI_Y)


def _streak(d: np.ndarray, r_px: float) -> np.ndarray:
    """The specular streak's profile across the needle (distance ``d`` from the centreline, px)."""
    return np.exp(-0.5 * ((d + 0.35 * r_px) / max(0.25 * r_px, 0.5)) ** 2)


@lru_cache(maxsize=64)
def _profile(r_px: float, sig: float, contrast: float, specular: bool):
    """The needle's profile across its centreline, tabulated every 1/64 px: (distance, coverage, shade).

    Coverage of a bar of half width ``r_px`` blurred by a Gaussian of ``sig``: Φ((d + r)/σ) - Φ((d - r)/σ);
    the shade multiplies the background (the core absorbs ``contrast``; the streak brightens it)."""
    half = math.ceil(r_px + 4.0 * sig) + 2
    x = np.arange(-half, half + 1e-9, 1.0 / 64)
    cover = ndtr((x + r_px) / sig) - ndtr((x - r_px) / sig)
    shade = 1.0 - contrast * cover
    if specular:
        shade += 0.35 * cover * _streak(x, r_px)
    return x, cover, shade


@dataclass(frozen=True)
class RenderSettings:
    """How the phantom looks.  Grey levels are 8-bit (0-255).

    Attributes
    ----------
    gel_grey, air_grey : float
        Mean grey of the gel and of the air above the surface.
    needle_contrast : float
        Fraction of the background the needle's core absorbs (0-1).
    illumination : float
        Relative fall-off of the light toward the image corners (vignette) and across it (ramp), 0-0.8.
    texture_grey : float
        Standard deviation of the gel's texture, grey levels.
    blur_px : float
        Standard deviation of the optics' blur, px.
    noise_grey : float
        Standard deviation of the sensor noise, grey levels.
    specular : bool
        Draw a bright streak along the shaft.
    occlusion : bool
        Draw a blob that hides part of the needle in the side view.
    holder_diameter_m : float
        Diameter of the needle holder drawn above the surface at the base, m.
    """

    gel_grey: float = 150.0
    air_grey: float = 205.0
    needle_contrast: float = 0.7
    illumination: float = 0.3
    texture_grey: float = 6.0
    blur_px: float = 0.7
    noise_grey: float = 2.0
    specular: bool = True
    occlusion: bool = False
    holder_diameter_m: float = 0.01

    def __post_init__(self) -> None:
        src = "render settings"
        check_range("gel_grey", self.gel_grey, 20.0, 235.0, src)
        check_range("air_grey", self.air_grey, 20.0, 235.0, src)
        check_range("needle_contrast", self.needle_contrast, 0.05, 0.95, src)
        check_range("illumination", self.illumination, 0.0, 0.8, src)
        check_range("texture_grey", self.texture_grey, 0.0, 40.0, src)
        check_range("blur_px", self.blur_px, 0.3, 3.0, src, unit="px")
        check_range("noise_grey", self.noise_grey, 0.0, 30.0, src)
        check_range("holder_diameter_m", self.holder_diameter_m, 0.0, 0.05, src, unit="m")


class GelRenderer:
    """Renders stereo frames of the phantom with the true cameras.

    Parameters
    ----------
    rig : StereoRig
        The true cameras.
    seed : int
        Fixes the background texture, the illumination and the noise.
    settings : RenderSettings, optional
    surface_point_m, surface_normal : array_like, shape (3,)
        The tissue surface at rest (the plane the gel starts at), m.
    """

    def __init__(self, rig: StereoRig, seed: int, settings: RenderSettings | None = None, *,
                 surface_point_m=(0.0, 0.0, 0.0), surface_normal=(0.0, 0.0, 1.0)) -> None:
        self.rig = rig
        self.settings = settings or RenderSettings()
        self.surface_point = np.asarray(surface_point_m, float)
        n = np.asarray(surface_normal, float)
        self.surface_normal = n / np.linalg.norm(n)
        rng = stream("renderer", seed)
        self._backgrounds = tuple(np.clip(np.rint(self._background(c, rng)), 0, 255).astype(np.uint8)
                                  for c in rig.cameras)
        self._noise = tuple(self._noise_image(c, rng) for c in rig.cameras)
        self._rng = stream("renderer-frames", seed)

    def _noise_image(self, cam: PinholeCamera, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The sensor noise, rounded to grey levels, as its positive and negative parts (8-bit, saturating)."""
        n = np.rint(rng.normal(0.0, self.settings.noise_grey,
                               (cam.height_px + NOISE_MARGIN_PX, cam.width_px + NOISE_MARGIN_PX)))
        return np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8)

    # ---------------------------------------------------------------- background
    def _gel_mask(self, cam: PinholeCamera) -> np.ndarray:
        """Pixels whose ray meets the surface plane's gel side first at the needle's depth plane (bool image).

        A pixel sees gel if the point of its ray nearest the insertion axis lies below the surface."""
        h, w = cam.height_px, cam.width_px
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        o, d = cam.rays(np.column_stack([uu.ravel(), vv.ravel()]))
        axis_p, axis_d = self.surface_point, self.surface_normal
        # closest point of each ray to the insertion axis (the line through the surface point along the normal)
        w0 = o - axis_p
        b = d @ axis_d
        denom = 1.0 - b * b
        tr = np.where(denom > 1e-12, (b * (w0 @ axis_d) - (d @ w0)) / np.maximum(denom, 1e-12), 0.0)
        p = o + tr[:, None] * d
        return ((p - axis_p) @ axis_d >= 0.0).reshape(h, w)

    def _background(self, cam: PinholeCamera, rng: np.random.Generator) -> np.ndarray:
        s = self.settings
        h, w = cam.height_px, cam.width_px
        gel = self._gel_mask(cam)
        uu, vv = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
        phase = rng.uniform(0, 2 * math.pi)
        light = 1.0 - s.illumination * (0.6 * (uu ** 2 + vv ** 2) / 2 + 0.4 * 0.5 * (1 + math.cos(phase) * uu
                                                                                       + math.sin(phase) * vv) / 2)
        texture = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 4.0)
        texture *= s.texture_grey / max(float(texture.std()), 1e-9)
        img = np.where(gel, s.gel_grey * light + texture, s.air_grey * light + 0.3 * texture)
        # the surface: a darker meniscus line two pixels wide on the gel's boundary
        edge = cv2.dilate(gel.astype(np.uint8), np.ones((3, 3), np.uint8)) - gel.astype(np.uint8)
        img[cv2.GaussianBlur(edge.astype(np.float32), (0, 0), 0.8) > 0.2] *= 0.8
        return img.astype(np.float32)

    # ---------------------------------------------------------------- the needle
    def _draw_needle(self, img: np.ndarray, cam: PinholeCamera, points_m: np.ndarray, diameter_m: float) -> None:
        """Darken ``img`` along the needle through ``points_m`` (base to tip, world, m) in place."""
        s = self.settings
        uv = cam.project(points_m)
        u, v = uv[:, 0], uv[:, 1]
        du = np.diff(u)
        if np.any(du <= 0):
            raise UndrawableNeedle("needle points", "not monotone along the image columns",
                                   "a needle within 60° of the insertion axis (its projection a function v(u))",
                                   "renderer")
        slope = np.diff(v) / du
        if np.any(np.abs(slope) > math.tan(math.radians(60))):
            raise UndrawableNeedle("needle points", "tilted beyond 60°", "a needle within 60° of the insertion axis",
                                   "renderer")
        w, h = cam.width_px, cam.height_px
        r_px = 0.5 * diameter_m / cam.pixel_size_m(points_m[-1])
        cols = np.arange(max(0, math.floor(u[0])), min(w, math.ceil(u[-1]) + 4))
        if len(cols) == 0:
            return
        vc = np.interp(cols, u, v)
        sl = np.interp(cols, 0.5 * (u[1:] + u[:-1]), slope)
        cos = 1.0 / np.sqrt(1.0 + sl * sl)
        sig = s.blur_px
        half = int(math.ceil(r_px + 4.0 * sig)) + 1  # the bar and its blur; beyond it the coverage is < 1e-4
        rows = np.round(vc).astype(int)[None, :] + np.arange(-half, half + 1)[:, None]
        d = (rows - vc[None, :]) * cos[None, :]  # distance from the centreline, px
        x, cover_t, shade_t = _profile(round(float(r_px), 4), float(sig), float(s.needle_contrast), bool(s.specular))
        shade = np.interp(d, x, shade_t)
        # the tip: the bar ends at u_tip (along the needle, approximately along u), blurred over a few columns
        end = cols > u[-1] - 5.0 * sig - 1.0
        if np.any(end):
            cover = np.interp(d[:, end], x, cover_t)
            fade = _phi((u[-1] - cols[end])[None, :] * cos[None, end] / sig)
            shade[:, end] = np.interp(d[:, end], x, shade_t) + (1.0 - fade) * s.needle_contrast * cover * \
                (1.0 - (0.35 / s.needle_contrast if s.specular else 0.0) * _streak(d[:, end], r_px))
        idx = rows * w + cols[None, :]
        inside = (rows >= 0) & (rows < h)
        if not inside.all():
            idx, shade = idx[inside], shade[inside]
        flat = img.reshape(-1)
        flat[idx] = np.clip(np.rint(flat[idx] * shade), 0, 255).astype(np.uint8)

    def _draw_holder(self, img: np.ndarray, cam: PinholeCamera, base_m: np.ndarray, axis: np.ndarray) -> None:
        """A dark cylinder of the holder's diameter from the base backward along the shaft (beyond the image)."""
        dia = self.settings.holder_diameter_m
        if dia <= 0:
            return
        far = base_m - 0.2 * axis
        ends = cam.to_camera(np.vstack([base_m, far]))
        if np.any(ends[:, 2] <= 0):
            return
        a, b = cam.project(np.vstack([base_m, far]))
        half = max(1, int(round(0.5 * dia / cam.pixel_size_m(base_m))))
        cv2.line(img, tuple(int(round(x * 16)) for x in a), tuple(int(round(x * 16)) for x in b),
                 int(round(0.35 * self.settings.air_grey)), thickness=2 * half, lineType=cv2.LINE_AA, shift=4)

    def _draw_occlusion(self, img: np.ndarray, cam: PinholeCamera, points_m: np.ndarray) -> None:
        """A soft blob over the needle at two thirds of its visible length (a tissue fold or a tool)."""
        uv = cam.project(points_m[int(0.7 * (len(points_m) - 1))])[0]
        h, w = img.shape
        r0, r1 = max(0, int(uv[1]) - 45), min(h, int(uv[1]) + 46)
        c0, c1 = max(0, int(uv[0]) - 30), min(w, int(uv[0]) + 31)
        yy, xx = np.ogrid[r0:r1, c0:c1]
        blob = np.exp(-0.5 * (((xx - uv[0]) / 9.0) ** 2 + ((yy - uv[1]) / 14.0) ** 2))
        win = img[r0:r1, c0:c1].astype(np.float32)
        img[r0:r1, c0:c1] = np.rint(win * (1 - 0.9 * blob) + self.settings.gel_grey * 0.9 * blob).astype(np.uint8)

    # ---------------------------------------------------------------- frames
    def render(self, needle_points_m: np.ndarray, diameter_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The (front, side) 8-bit images of the needle through ``needle_points_m``.

        Parameters
        ----------
        needle_points_m : ndarray, shape (n, 3)
            Points along the needle from the base to the tip, world, m (1 mm apart or finer: the drawn curve is
            their linear interpolation in the image).
        diameter_m : float
            Outer diameter of the needle, m.
        """
        pts = np.asarray(needle_points_m, float).reshape(-1, 3)
        if len(pts) < 2 or not np.all(np.isfinite(pts)):
            raise ParameterError("needle_points_m", pts.shape, "at least two finite points (m)", "renderer")
        check_range("diameter_m", diameter_m, 1e-5, 0.01, "renderer", unit="m")
        axis = pts[1] - pts[0]
        axis = axis / np.linalg.norm(axis)
        out = []
        for cam, bg, (up, down) in zip(self.rig.cameras, self._backgrounds, self._noise):
            img = bg.copy()
            self._draw_holder(img, cam, pts[0], axis)
            self._draw_needle(img, cam, pts, diameter_m)
            if self.settings.occlusion and cam is self.rig.side:
                self._draw_occlusion(img, cam, pts)
            oy, ox = self._rng.integers(0, NOISE_MARGIN_PX, 2)
            h, w = img.shape
            cv2.add(img, up[oy:oy + h, ox:ox + w], dst=img)
            cv2.subtract(img, down[oy:oy + h, ox:ox + w], dst=img)
            out.append(img)
        return out[0], out[1]
