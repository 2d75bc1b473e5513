"""The tissue translation that puts the model tip on a measured one: the stretch reference of a model not updated.

Without the UKF the estimator's model never moves its tissue.  When the real
tissue moves and the controller follows it with the base (from visual
feedback, paper eq. 14), the model's needle is pulled away from its fixed rest
cut path, and the model's stretch grows with every step of that motion, though
the tissue is barely stretched.  A safety bound on that stretch would stop the
needle for the wrong reason.  The stretch checks of such a loop (the safety
guard and the predictive controller's stretch rows) therefore place the
model's tissue with the lateral translation that puts the model tip on the
measured tip: one linear least-squares solve per image frame, with the tip's
sensitivity to the translation.  The controller's Jacobian and predictions stay
those of the model as it is.
"""

from __future__ import annotations

import numpy as np

from ..model.needle_model import NeedleModel
from ..model.tissue_stretch import lateral_basis

__all__ = ["tissue_offset_for_tip", "PLACEMENT_STEP_M"]

#: Translation step of the sensitivity's differences, m.  The model tip is linear in the lateral
#: translation (linear springs, a lateral move of the surface plane along itself), so the step only
#: needs to be far above round-off (1e-16 m) and below the needle's length.
PLACEMENT_STEP_M = 1e-3


def tissue_offset_for_tip(model: NeedleModel, tip_shift_m: np.ndarray) -> np.ndarray:
    """The tissue translation (m, world) that moves the model tip by ``tip_shift_m`` (m), laterally.

    The shift's lateral part (perpendicular to the surface normal) is matched in the least-squares sense by
    a lateral translation added to the model's :attr:`~NeedleModel.tissue_offset`; the tip's sensitivity to
    it comes from two :meth:`~NeedleModel.peek` calls (the model is not changed).  Returns the model's own
    translation while the needle is out of the tissue or the tip does not follow the tissue.

    Parameters
    ----------
    model : NeedleModel
        The estimator's model at its present pose.
    tip_shift_m : array_like, shape (3,)
        Measured minus model tip, m (world).

    Returns
    -------
    ndarray, shape (3,)
        The translation, m (world).
    """
    shift = np.asarray(tip_shift_m, float).reshape(3)
    offset = model.tissue_offset
    if not np.all(np.isfinite(shift)):
        raise ValueError(f"tip_shift_m must be finite (m), got {shift}")
    if model.state.inserted_length_m <= 0.0 or model.cut_path.count < 2:
        return offset
    B = lateral_basis(model.surface_normal)  # (2, 3)
    tip = model.state.tip  # the solve the controller steers (a peek re-solves the open piece: 6 nm off here)
    S = np.column_stack([(model.peek(tissue_offset=offset + PLACEMENT_STEP_M * b).tip - tip) / PLACEMENT_STEP_M
                         for b in B])  # (3, 2): tip per unit lateral translation
    SB = B @ S  # lateral tip per lateral translation
    # the tip follows a lateral translation by 0.64 of it 2 mm deep and 0.97-1.19 from 1 cm on (chiba-22g in
    # gelatin); a tip that barely follows (det < 0.01: under 0.1 per direction) would amplify the shift
    if not np.all(np.isfinite(SB)) or abs(np.linalg.det(SB)) < 1e-2:
        return offset
    return offset + B.T @ np.linalg.solve(SB, B @ shift)
