"""A needle inserted for the estimator tests, with the arc lengths of its tracked points, and noisy frames of them;
a plant that is not the filter's model, and the references the estimate is checked against."""

import numpy as np

from mpc_needle import NeedleModel, run_steps
from mpc_needle.estimation.factory import estimator_tissue
from mpc_needle.sim.phantom import PhantomSettings

SIGMA = 2.5e-4


def inserted_model(make_chiba, depth="0.06"):
    model = make_chiba()
    run_steps(model, f"insert:{depth}")
    L = model.needle.length_m
    arcs = L - 5e-3 * np.arange(int(model.state.inserted_length_m / 5e-3) + 1)
    return model, arcs


def noisy_frame(model, arcs, offset, rng):
    pts = model.points_at(arcs, tissue_offset=np.asarray(offset, float))
    return pts + rng.normal(0.0, SIGMA, pts.shape)


# ------------------------------------------------------------------ a plant that is not the filter's model
#: K_T of the test plant, N/m²: 40 % stiffer than the filter model's 3202 (within the phantom's 3203 ± 1614).
PLANT_STIFFNESS = 4500.0
#: K_T of the filter's model, N/m² (the paper's, as in every experiment).
MODEL_STIFFNESS = 3202.0


def model_and_plant(make_chiba, plant_functions, depth="0.06"):
    """The filter's model (1 cm / order 3 / 1 mm, K_T 3202) and a plant with the phantom's finer discretisation
    (5 mm / order 5 / 0.5 mm) and K_T 4500, both inserted ``depth`` m along the same base path, then paused
    (``refresh``: the cut paths are frozen, so a tissue translation carries them rigidly in both).

    Returns the model, the plant and the arc lengths (m from the base) of the tracked points, tip first, 5 mm apart.
    """
    model = make_chiba(tissue=estimator_tissue("gelatin-phantom", MODEL_STIFFNESS))
    run_steps(model, f"insert:{depth}")
    model.refresh()
    plant = NeedleModel(model.needle, model.tissue.with_stiffness(PLANT_STIFFNESS), PhantomSettings().discretisation,
                        functions=plant_functions)
    run_steps(plant, f"insert:{depth}")
    plant.refresh()
    L = model.needle.length_m
    arcs = L - 5e-3 * np.arange(int(model.state.inserted_length_m / 5e-3) + 1)
    return model, plant, arcs


def plant_points(plant, arcs, offset):
    """The plant's needle points (m) at ``arcs`` with its tissue translated by ``offset`` (m): the noise-free truth."""
    plant.tissue_offset = np.asarray(offset, float)
    plant.refresh()
    return plant.points(arcs)


def follow(model, est):
    """What the ModelUpdater does after a frame: the model takes the estimate and is solved again."""
    model.tissue_offset = est.offset
    model.refresh()


def model_error(model, truth, arcs, offset):
    """Where an estimator of the lateral translation settles on noise-free ``truth`` points, and its noise.

    The model's points are affine in the translation (the energy is quadratic in the shape and the cut path
    enters it linearly), so the weighted least-squares fit of the model to the truth, from the true ``offset``,
    is one Gauss-Newton step: x* = x + (JᵀJ)⁻¹Jᵀ r with r = truth − h(x) and J = ∂h/∂(x, y) (central
    differences, exact for an affine h).  x* − x is the bias the model mismatch gives any consistent
    estimator (the UKF's mean converges to the same fit); σ_n √diag((JᵀJ)⁻¹) is the standard error of one
    frame's fit per axis -- σ_n/(s̄√k) for k points whose displacement is s̄ times the translation.

    Returns (bias (2,), standard error (2,)), m.
    """
    off = np.asarray(offset, float)
    r = (truth - model.points_at(arcs, tissue_offset=off)).ravel()
    h = 1e-5
    J = np.column_stack([(model.points_at(arcs, tissue_offset=off + h * e)
                          - model.points_at(arcs, tissue_offset=off - h * e)).ravel() / (2 * h) for e in np.eye(3)[:2]])
    A = np.linalg.inv(J.T @ J)
    return A @ J.T @ r, SIGMA * np.sqrt(np.diag(A))


def actual_error_covariance(F, Q, r, P0, steps):
    """Covariance of the estimation error of a linear Kalman filter (state transition F, process noise Q,
    first state measured with variance r, prior covariance P0) after ``steps`` predict-update cycles, when the
    truth follows F exactly (no process noise): the gains are the filter's, the error is propagated with the
    Joseph form and only the measurement noise (the prior's error is deterministic and washes out).

    This is the textbook reference for the UKF on these tests: with an affine h it is this filter.
    """
    F, Q = np.atleast_2d(F).astype(float), np.atleast_2d(Q).astype(float)
    P = np.atleast_2d(P0).astype(float)
    n = len(F)
    H = np.eye(n)[:1]
    Pa = np.zeros((n, n))
    for _ in range(steps):
        P = F @ P @ F.T + Q
        Pa = F @ Pa @ F.T
        K = P @ H.T / (H @ P @ H.T + r)
        IKH = np.eye(n) - K @ H
        P = IKH @ P
        Pa = IKH @ Pa @ IKH.T + r * K @ K.T
    return Pa
