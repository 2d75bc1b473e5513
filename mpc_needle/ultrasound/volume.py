"""A 3-D ultrasound volume: 8-bit voxels, where they are in the world, and when each slice was imaged.

The voxel array is stored slice by slice, ``data[k, j, i]`` with ``k`` the elevation (sweep) index, ``j`` the
lateral index and ``i`` the depth index along the beam, so that one swept slice is the contiguous
``data[k]``.  In ITK's convention (and SimpleITK's, :mod:`mpc_needle.ultrasound.volume_file`) the index
``(i, j, k)`` of the voxel ``data[k, j, i]`` is at the physical point ``origin + direction @ (spacing * (i, j, k))``;
the columns of ``direction`` are the world directions of the beam (depth), lateral and elevation axes, and
the probe's pose is that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError

__all__ = ["Volume"]


@dataclass(frozen=True, eq=False)
class Volume:
    """One swept 3-D ultrasound volume.

    Attributes
    ----------
    data : ndarray of uint8, shape (n_elevation, n_lateral, n_depth)
        Log-compressed echo, one swept slice per ``data[k]``.
    spacing_m : ndarray, shape (3,)
        Voxel size along depth, lateral and elevation, m.
    origin_m : ndarray, shape (3,)
        World position of voxel (0, 0, 0), m.
    direction : ndarray, shape (3, 3)
        Rotation whose columns are the world directions of the depth, lateral and elevation axes.
    slice_times_s : ndarray, shape (n_elevation,)
        When each slice was imaged, s.
    arrival_s : float
        When the volume reached the tracker, s (after the sweep and the probe's latency).
    """

    data: np.ndarray
    spacing_m: np.ndarray
    origin_m: np.ndarray
    direction: np.ndarray
    slice_times_s: np.ndarray
    arrival_s: float

    def __post_init__(self) -> None:
        d = np.asarray(self.data)
        if d.ndim != 3 or d.dtype != np.uint8 or min(d.shape) < 1:
            raise ParameterError("data", getattr(d, "shape", d), "a uint8 array (n_elevation, n_lateral, n_depth)",
                                 "ultrasound volume")
        sp = np.asarray(self.spacing_m, float)
        if sp.shape != (3,) or not np.all(np.isfinite(sp)) or not np.all(sp > 0):
            raise ParameterError("spacing_m", self.spacing_m, "three finite voxel sizes > 0 (m)", "ultrasound volume")
        o = np.asarray(self.origin_m, float)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ParameterError("origin_m", self.origin_m, "a finite 3-vector (m)", "ultrasound volume")
        R = np.asarray(self.direction, float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ParameterError("direction", self.direction, "a 3 x 3 rotation (orthonormal columns)",
                                 "ultrasound volume")
        ts = np.asarray(self.slice_times_s, float)
        if ts.shape != (d.shape[0],) or not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0):
            raise ParameterError("slice_times_s", ts.shape, f"{d.shape[0]} finite, non-decreasing slice times (s)",
                                 "ultrasound volume")
        if not (np.isfinite(self.arrival_s) and self.arrival_s >= ts[-1]):
            raise ParameterError("arrival_s", self.arrival_s, f"a finite time >= the last slice's ({ts[-1]:.6g} s)",
                                 "ultrasound volume")
        for name, value in (("data", d), ("spacing_m", sp), ("origin_m", o), ("direction", R), ("slice_times_s", ts)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "arrival_s", float(self.arrival_s))

    @property
    def capture_s(self) -> float:
        """The volume's capture time: the middle of its sweep, s."""
        return 0.5 * float(self.slice_times_s[0] + self.slice_times_s[-1])

    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        """Voxel counts along depth, lateral and elevation."""
        k, j, i = self.data.shape
        return i, j, k

    def world(self, ijk: np.ndarray) -> np.ndarray:
        """World points (..., 3), m, of continuous voxel indices ``ijk`` (..., 3) in (depth, lateral, elevation)."""
        return self.origin_m + (np.asarray(ijk, float) * self.spacing_m) @ self.direction.T

    def index(self, points_m: np.ndarray) -> np.ndarray:
        """Continuous voxel indices (..., 3), (depth, lateral, elevation), of world points (..., 3), m."""
        return ((np.asarray(points_m, float) - self.origin_m) @ self.direction) / self.spacing_m
