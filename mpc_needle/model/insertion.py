"""Scripted base motions (the ``--steps`` language) and their recorded result.

A step list is a comma-separated string of moves applied to the base in order:

* ``insert:D``  — move D metres along the base's current shaft axis
  (negative D withdraws);
* ``shift-x:D`` / ``shift-y:D`` — translate the base D metres along world x / y;
* ``rotate:DEG`` — rotate the base DEG degrees about its shaft.

Moves are applied in increments of at most 0.5 mm (5° for rotations), so the
cut path grows as in a real insertion.  The paper's scenario 2 is
``insert:0.02,shift-y:0.002,insert:0.08``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from .geometry import rot_z
from .needle_model import NeedleModel

STEP_KINDS = ("insert", "shift-x", "shift-y", "rotate")
#: Largest translation per model update, m.
MAX_INCREMENT_M = 0.5e-3
#: Largest rotation per model update, degrees.
MAX_ROTATION_DEG = 5.0
#: Base travel between recorded samples, m.
RECORD_EVERY_M = 1e-3
#: Arc length between the points of ``final_points_m``, m.
POINT_SPACING_M = 1e-3

SCENARIOS = {
    1: "insert:0.10",
    2: "insert:0.02,shift-y:0.002,insert:0.08",
    3: "insert:0.02,shift-y:-0.002,insert:0.08",
}


@dataclass(frozen=True)
class Step:
    """One base move: ``kind`` in :data:`STEP_KINDS`, ``amount`` in m (degrees for rotate)."""

    kind: str
    amount: float


def parse_steps(text: str) -> tuple[Step, ...]:
    """Parse a ``--steps`` string; raises :class:`ParameterError` naming the bad item."""
    if not isinstance(text, str) or not text.strip():
        raise ParameterError("steps", text, "comma-separated moves such as insert:0.02,shift-y:0.002")
    steps = []
    for item in text.split(","):
        item = item.strip()
        kind, sep, value = item.partition(":")
        if not sep or kind not in STEP_KINDS:
            raise ParameterError("steps", item, "KIND:VALUE with KIND in " + ", ".join(STEP_KINDS))
        try:
            amount = float(value)
        except ValueError:
            raise ParameterError("steps", item, "a number after the colon (metres, or degrees for rotate)") from None
        if not math.isfinite(amount):
            raise ParameterError("steps", item, "a finite number")
        limit = 3600.0 if kind == "rotate" else 1.0
        if abs(amount) > limit:
            raise ParameterError("steps", item, f"|value| <= {limit:g} ({'degrees' if kind == 'rotate' else 'm'})")
        steps.append(Step(kind, amount))
    return tuple(steps)


@dataclass(frozen=True)
class InsertionRecord:
    """Samples recorded while running steps.

    Attributes
    ----------
    depth_m : ndarray, shape (k,)
        Depth of the tip below the surface plane, m.
    tip_m : ndarray, shape (k, 3)
        Tip positions, m.
    tip_deflection_m : ndarray, shape (k,)
        Distance of the tip from the initial needle axis, m.
    final_points_m : ndarray, shape (p, 3)
        Needle points every 1 mm of arc length from base to tip at the end, m.
    cut_path_m : ndarray, shape (c, 3)
        Rest cut path nodes at the end, m.
    inserted_length_m, free_length_m : float
        L_ins and L_free at the end, m.
    """

    depth_m: np.ndarray
    tip_m: np.ndarray
    tip_deflection_m: np.ndarray
    final_points_m: np.ndarray
    cut_path_m: np.ndarray
    inserted_length_m: float
    free_length_m: float

    def to_json(self) -> dict:
        """The CLI's ``--json`` object."""
        return {
            "depth_m": self.depth_m.tolist(),
            "tip_m": self.tip_m.tolist(),
            "tip_deflection_m": self.tip_deflection_m.tolist(),
            "final_points_m": self.final_points_m.tolist(),
            "inserted_length_m": self.inserted_length_m,
            "free_length_m": self.free_length_m,
        }


def final_arc_lengths(length_m: float) -> np.ndarray:
    """Arc lengths of ``final_points_m``: every 1 mm from the base, then the tip.

    Parameters
    ----------
    length_m : float
        Needle length L, m (> 0).

    Returns
    -------
    ndarray
        0, 1 mm, 2 mm, ... below L, then L; a millimetre point within 1 nm of L is left out
        (floating-point lengths such as 0.1 + 1e-16 m would otherwise give the tip twice).
    """
    s = np.arange(0.0, length_m, POINT_SPACING_M)
    return np.r_[s[: len(s) - (length_m - s[-1] < 1e-9)], length_m]


def run_steps(model: NeedleModel, steps: tuple[Step, ...] | str) -> InsertionRecord:
    """Apply steps to the model's base, recording the tip every 1 mm of base travel and after each step."""
    if isinstance(steps, str):
        steps = parse_steps(steps)
    # depth is measured along the surface normal; the initial needle axis (NeedleModel.initial_pose)
    # is the normal through the surface point
    n = model.surface_normal
    s0 = model.surface_point
    depth, tips = [], []

    recorded = [None]

    def record() -> None:
        if recorded[0] is model.state:  # this update is already recorded
            return
        recorded[0] = model.state
        tip = model.state.tip
        depth.append(float(n @ (tip - s0)))
        tips.append(tip.copy())

    record()
    travel = 0.0
    next_record = RECORD_EVERY_M
    for step in steps:
        p, R = model.position, model.rotation
        if step.kind == "rotate":
            count = max(1, int(math.ceil(abs(step.amount) / MAX_ROTATION_DEG - 1e-9)))
            inc = rot_z(math.radians(step.amount / count))
            for _ in range(count):
                R = R @ inc
                model.update(p, R)
        else:
            if step.kind == "insert":
                direction = R[:, 2]
            else:
                direction = np.array([1.0, 0.0, 0.0]) if step.kind == "shift-x" else np.array([0.0, 1.0, 0.0])
            count = max(1, int(math.ceil(abs(step.amount) / MAX_INCREMENT_M - 1e-9)))
            inc = step.amount / count
            for _ in range(count):
                p = p + inc * direction
                model.update(p, R)
                travel += abs(inc)
                if travel >= next_record - 1e-12:
                    record()
                    next_record += RECORD_EVERY_M
        record()
    tips_a = np.array(tips)
    rel = tips_a - s0
    lateral = rel - np.outer(rel @ n, n)
    _, cut = model.cut_path_points()
    s = final_arc_lengths(model.needle.length_m)
    return InsertionRecord(np.array(depth), tips_a, np.linalg.norm(lateral, axis=1), model.points(s), cut,
                           model.state.inserted_length_m, model.state.free_length_m)
