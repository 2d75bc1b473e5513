"""Tissue stretch: how far the needle pulls the tissue away from its rest cut path.

At a curvilinear depth l below the insertion point, the stretch is the needle
point c_N(L_free + l) minus the (translated) rest cut path c_T(l).  Its
components perpendicular to the surface normal are the lateral stretch that
the tissue-safety bound limits (paper Section II-A: the model holds while the
needle stays near the rest cut path).

:class:`StretchGuard` is the run-level safety monitor on that bound: whatever
controller is running, it corrects each base command so that the *model's*
lateral stretch (the quantity the controller can know) does not go past the
bound within one control period, nor while the robot stops after it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .geometry import check_pose, exp_so3
from .needle_model import NeedleModel, ShapeState


def lateral_basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal rows spanning the plane perpendicular to ``normal`` (read-only; computed once per normal)."""
    return _lateral_basis(tuple(float(x) for x in np.ravel(normal)))


@lru_cache(maxsize=64)
def _lateral_basis(normal: tuple[float, ...]) -> np.ndarray:
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ n) * n
    e1 /= np.linalg.norm(e1)
    out = np.vstack([e1, np.cross(n, e1)])
    out.flags.writeable = False
    return out


def station_depths(model: NeedleModel, count: int) -> np.ndarray:
    """``count`` depths l (m) from the surface (l = 0) to just above the tip, evenly spaced."""
    L_ins = model.state.inserted_length_m
    return np.linspace(0.0, 0.95 * L_ins, count)


def stretch_vectors(model: NeedleModel, l_m: np.ndarray, state: ShapeState | None = None,
                    tissue_offset: np.ndarray | None = None, rest_m: np.ndarray | None = None) -> np.ndarray:
    """Needle minus rest cut path at depths ``l_m`` (m), world frame, shape (k, 3), m.

    ``tissue_offset`` (m, world): evaluate with the model's tissue translated there instead of by its own
    :attr:`~NeedleModel.tissue_offset` -- the rest path moves with it, and the needle, if ``state`` is not
    given, is the model's shape there (:meth:`NeedleModel.peek`).  ``state`` must then be a shape at that
    translation.  ``rest_m``: the rest path at ``l_m`` for that translation, shape (k, 3), m, if a caller has it
    already (:func:`rest_points`; it does not depend on the needle's shape).
    """
    if state is None and tissue_offset is not None:
        state = model.peek(tissue_offset=tissue_offset)
    st = model.state if state is None else state
    l = np.asarray(l_m, float)
    needle = model.basis.evaluate(st.control, st.free_length_m + l, model.needle.length_m)
    if model.cut_path.count == 0:
        return np.zeros((len(l), 3))
    return needle - (rest_points(model, l, tissue_offset) if rest_m is None else rest_m)


def rest_points(model: NeedleModel, l_m: np.ndarray, tissue_offset: np.ndarray | None = None) -> np.ndarray:
    """The rest cut path at depths ``l_m`` (m) in the world, shape (k, 3), m: with the model's tissue translated
    to ``tissue_offset`` (m, world) if given, else by its own (what :func:`stretch_vectors` subtracts)."""
    rest = model.rest_path_world(np.asarray(l_m, float))
    if tissue_offset is not None:  # the estimator's model is translated as a whole by its tissue offset
        rest = rest + (np.asarray(tissue_offset, float) - model.tissue_offset)
    return rest


def lateral_stretch(model: NeedleModel, l_m: np.ndarray, state: ShapeState | None = None) -> np.ndarray:
    """Norm of the lateral stretch (m) at depths ``l_m``, shape (k,) (see :func:`stretch_vectors`)."""
    r = stretch_vectors(model, l_m, state) @ lateral_basis(model.surface_normal).T
    return np.linalg.norm(r, axis=1)


def max_lateral_stretch(model: NeedleModel, count: int = 20) -> float:
    """Largest lateral stretch (m) over ``count`` depths along the inserted needle."""
    if model.state.inserted_length_m <= 0 or model.cut_path.count == 0:
        return 0.0
    return float(np.max(lateral_stretch(model, station_depths(model, count))))


def stretch_jacobian(model: NeedleModel, l_m: np.ndarray, step: float = 1e-7,
                     tissue_offset: np.ndarray | None = None) -> np.ndarray:
    """d(stretch)/d(base screw · dt) at depths ``l_m`` by forward differences of :meth:`NeedleModel.peek`.

    Returns shape (k, 3, 6): the columns are the base translation (m) and the
    base rotation about the base point (rad), world frame, like the tip
    Jacobian.  Truncation error O(step), relative 1e-7 by default.  ``tissue_offset``: as for
    :func:`stretch_vectors`.
    """
    p, R = check_pose(model.position, model.rotation)
    o = tissue_offset
    base = stretch_vectors(model, l_m, model.peek(p, R, tissue_offset=o), o)
    out = np.empty((len(l_m), 3, 6))
    for i in range(6):
        e = np.zeros(3)
        if i < 3:
            e[i] = step
            st = model.peek(p + e, R, tissue_offset=o)
        else:
            e[i - 3] = step
            st = model.peek(p, exp_so3(e) @ R, tissue_offset=o)
        out[:, :, i] = (stretch_vectors(model, l_m, st, o) - base) / step
    return out
