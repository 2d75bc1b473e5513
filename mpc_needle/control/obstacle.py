"""A spherical obstacle (a vessel) the needle must keep clear of, and its linearised rows in the MPC's QP.

The needle's surface keeps ``clearance_m`` from the obstacle's: its axis keeps R = radius + clearance +
OD/2 + margin from the centre.  Three kinds of rows, each a half-plane in the lateral plane (perpendicular to
the surface normal) on one side of the centre, linearised along the rollout:

* the tip at each horizon step whose depth is within R of the centre's: its lateral distance from the centre,
  toward the chosen side, at least √(R² − Δdepth²);
* the tip axis after each block, continued to the centre's depth, while the tip then is more than R above it:
  at least R.  After the last block this looks beyond the horizon; after the earlier ones it keeps the plan from
  leaving the swing round the obstacle to the horizon's end, where, re-planned every period, it begins late
  (docs/guide/scenarios.md, "The obstacle");
* once the tip is past the obstacle, the needle point at the centre's depth after each block (through the
  stretch Jacobian: the shaft moves with the base): at least R.

The side is chosen when a row first becomes active and kept until the controller is reset: the side toward the
target (the way round that leads on to it, and on which the shaft's deflection toward the target moves it away
from the obstacle), or the nominal path's side when the target lies within R/4 of the centre's line.  A
half-plane is a convex inner approximation of the outside of the sphere.  All rows share one slack
variable with a heavy cost, so a plan that cannot keep clear still exists (the violation is then the smallest
the linearisation allows) and is counted by the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import check_finite, check_positive, check_range

__all__ = ["Obstacle"]


@dataclass(frozen=True)
class Obstacle:
    """A sphere fixed in the tissue.

    Attributes
    ----------
    centre_m : tuple of float
        Centre with the tissue at rest, m (world); it moves with the tissue translation.
    radius_m : float
        Radius, m.
    clearance_m : float
        Clearance required between the needle's surface and the obstacle's, m.
    """

    centre_m: tuple[float, float, float]
    radius_m: float
    clearance_m: float = 5e-4

    def __post_init__(self) -> None:
        src = "obstacle"
        if len(self.centre_m) != 3:
            raise ValueError(f"{src}: centre_m must have 3 components, got {len(self.centre_m)}")
        for i, x in enumerate(self.centre_m):
            check_finite(f"centre_m[{i}]", x, src)
        check_positive("radius_m", self.radius_m, src)
        check_range("clearance_m", self.clearance_m, 0.0, 0.05, src, unit="m")

    def keep_out_m(self, needle_radius_m: float, margin_m: float = 0.0) -> float:
        """R: the distance the needle's axis keeps from the centre, m."""
        return self.radius_m + self.clearance_m + needle_radius_m + margin_m


def required_lateral(keep_out_m: float, depth_gap_m: np.ndarray) -> np.ndarray:
    """Lateral distance (m) from the centre that keeps a point ``depth_gap_m`` above or below it outside R."""
    gap = np.minimum(np.abs(depth_gap_m), keep_out_m)
    return np.sqrt(keep_out_m ** 2 - gap ** 2)


def choose_side(nominal_lateral_m: np.ndarray, target_lateral_m: np.ndarray, keep_out_m: float,
                fallback: np.ndarray) -> np.ndarray:
    """Unit lateral direction (world) of the side to pass on (module notes).

    ``nominal_lateral_m``: the nominal path's closest lateral offset from the centre; ``target_lateral_m``: the
    target's.  The target's side, unless the target lies within R/4 of the centre's line (then neither side leads
    on to it better) and the nominal path has a side; ``fallback`` if neither has one (both within 1 µm).
    """
    order = (target_lateral_m, nominal_lateral_m) if np.linalg.norm(target_lateral_m) >= 0.25 * keep_out_m else (
        nominal_lateral_m, target_lateral_m)
    for v in order:
        norm = float(np.linalg.norm(v))
        if norm > 1e-6 and math.isfinite(norm):
            return v / norm
    return np.asarray(fallback, float)
