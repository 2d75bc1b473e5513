"""How well the estimator forecasts the tissue's motion: normalised RMS of its forecast error, from its own state.

In a closed-loop targeting run (:func:`~mpc_needle.experiments.targeting.build_targeting_loop`), at the capture
time t_f of every frame the UKF applies, the estimator's state gives its forecast of how far the tissue will move
in the next τ seconds, Δx̂(τ) = x̂(t_f + τ | t_f) − x̂(t_f | t_f) (the motion model's prediction: zero for the
random walk).  The plant's true motion over the same time is Δx(τ) = x(t_f + τ) − x(t_f), x the true tissue
translation (:attr:`Phantom.offset <mpc_needle.sim.phantom.Phantom.offset>`, the displacement of the tissue point at
the needle tip: what the UKF estimates; recorded every control period and interpolated linearly in time; SI units,
m).  The normalised RMS error is

    nRMS(τ) = RMS‖Δx(τ) − Δx̂(τ)‖ / RMS‖Δx(τ)‖

over the frames after ``warmup_s``: 1 for a model that predicts nothing (holding the translation), below 1 for
one that predicts the motion (respiratory predictors reach about 0.14 at 320 ms on clinical traces, with the
latest sample as the baseline, as here).  Increments, not positions, are compared: the estimated translation also
absorbs the model's mismatch with the plant (a bias of a millimetre or two in the realistic plant's breathing),
which no motion model can forecast and which would swamp both terms.

The same run also gives a reference for what a forecast from samples at the feedback rate can reach,
``bound_nrms``: the nRMS of the best *linear* predictor of the true increment Δx(τ) from the true translation's
own increments over the last ``history_s`` seconds, x(t_f) − x(t_f − j/r) for j = 1 … r·history_s (r the feedback
rate), one set of coefficients per horizon fitted by least squares on the run's own frames (in sample, from the
noiseless truth: optimistic for any linear predictor, and with no estimation error at all).  On the plant's
breathing (each cycle's period varies by 10 % and its amplitude by 15 %) it is about 0.4-0.5 at both 0.3 and 1 s
with 1 Hz feedback: with four or five samples a cycle, the phase of a cycle whose period is drawn anew cannot be
known well, which sets a floor near 0.5 for the 1 Hz targets.  With 30 Hz feedback its 180 coefficients fit a
30-40 s run's frames in sample, so it is more optimistic still (0.1-0.4) and only a loose reference.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ParameterError, check_range
from ..model.codegen.build import ModelFunctions
from .blas import one_blas_thread
from .targeting import build_targeting_loop
from .targeting_settings import TargetingSettings

__all__ = ["BOUND_HISTORY_S", "ForecastAccuracy", "forecast_accuracy", "linear_forecast_bound"]


@dataclass(frozen=True)
class ForecastAccuracy:
    """The forecast's normalised RMS error at each horizon (see the module notes).

    Attributes
    ----------
    horizons_s : tuple of float
        τ, s.
    nrms : tuple of float
        nRMS(τ) per horizon (dimensionless).
    rms_forecast_m, rms_hold_m : tuple of float
        RMS‖Δx − Δx̂‖ and RMS‖Δx‖ per horizon (the forecast's error, and that of holding), m.
    frames : int
        Frames used (after the warm-up, with t_f + τ within the run for the longest τ).
    motion_model : str
    rate_hz : float
        Feedback rate, Hz.
    bound_nrms : tuple of float
        nRMS per horizon of the best linear predictor from the truth's samples at the feedback rate (the module
        notes), dimensionless; NaN where the run is too short to fit it.
    """

    horizons_s: tuple[float, ...]
    nrms: tuple[float, ...]
    rms_forecast_m: tuple[float, ...]
    rms_hold_m: tuple[float, ...]
    frames: int
    motion_model: str
    rate_hz: float
    bound_nrms: tuple[float, ...] = ()


#: History of the linear bound's regressors, s (longer than the plant's longest breath, 5 s).
BOUND_HISTORY_S = 6.0


def linear_forecast_bound(true_at: Callable[[np.ndarray], np.ndarray], frame_times_s: np.ndarray,
                          horizons_s: np.ndarray, rate_hz: float,
                          history_s: float = BOUND_HISTORY_S) -> np.ndarray:
    """nRMS per horizon of the best linear predictor of x(t + τ) − x(t) from x(t) − x(t − j/r), j = 1 … r·history_s.

    Parameters
    ----------
    true_at : callable
        ``times (k,) -> true translation (k, 3)``, m.
    frame_times_s : ndarray, shape (k,)
        Times t at which a forecast is made, s.
    horizons_s : ndarray, shape (h,)
        τ, s.
    rate_hz : float
        The samples' rate r, Hz.
    history_s : float
        Length of the history the regressors span, s.

    Returns
    -------
    ndarray, shape (h,)
        RMS of the least-squares residual over RMS of the increment (NaN with fewer frames than twice the
        regressors), dimensionless.  The fit is in sample and the coordinates share the coefficients.
    """
    t = np.asarray(frame_times_s, float)
    lags = np.arange(1, max(int(round(history_s * rate_hz)), 1) + 1) / rate_hz
    out = np.full(len(horizons_s), np.nan)
    t = t[t - lags[-1] >= 0.0]
    if len(t) * 3 < 2 * (len(lags) + 1):
        return out
    now = true_at(t)  # (k, 3)
    past = np.stack([now - true_at(t - lag) for lag in lags], axis=-1)  # (k, 3, lags)
    A = np.c_[past.reshape(-1, len(lags)), np.ones(3 * len(t))]
    for i, tau in enumerate(horizons_s):
        y = (true_at(t + tau) - now).ravel()
        if not np.any(y):
            continue
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        out[i] = math.sqrt(float(np.mean((y - A @ coef) ** 2)) / float(np.mean(y ** 2)))
    return out


@one_blas_thread
def forecast_accuracy(settings: TargetingSettings, horizons_s: tuple[float, ...] = (0.3, 1.0),
                      warmup_s: float = 10.0,
                      functions: tuple[ModelFunctions, ModelFunctions] | None = None) -> ForecastAccuracy:
    """Run ``settings`` (its UKF on) and measure the forecast's nRMS at ``horizons_s`` (s).

    Parameters
    ----------
    settings : TargetingSettings
        The run: its motion, plant, feedback rate and motion model (the UKF is switched on).
    horizons_s : tuple of float
        Forecast horizons τ, s, each in (0, 10].
    warmup_s : float
        Frames captured before this time (s) are left out (the filter settling).
    functions : (ModelFunctions, ModelFunctions), optional
        Estimator and plant functions.

    Raises
    ------
    ParameterError
        A horizon outside (0, 10] s, a warm-up outside [0, 600] s, or too few frames (< 5) to measure.
    """
    if not horizons_s:
        raise ParameterError("horizons_s", horizons_s, "at least one horizon in (0, 10] s", "forecast accuracy")
    for tau in horizons_s:
        check_range("horizons_s", tau, 0.0, 10.0, "forecast accuracy", unit="s", low_open=True)
    check_range("warmup_s", warmup_s, 0.0, 600.0, "forecast accuracy", unit="s")
    s = replace(settings, ukf=True)
    loop, _, _ = build_targeting_loop(s, functions)
    updater, plant = loop.updater, loop.plant
    times: list[float] = []
    offsets: list[np.ndarray] = []  # the plant's true translation each period
    taus = np.asarray(horizons_s, float)
    kept: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t_f, estimate, forecast increments (h, 3))
    last = None
    while not loop.done:
        loop.step()
        times.append(loop.time_s)
        offsets.append(np.asarray(plant.offset, float))
        t_f = updater.last_frame_s
        if t_f is None or t_f == last:
            continue
        last = t_f
        if t_f < warmup_s:
            continue
        held = np.asarray(updater.offset_at(t_f), float)
        kept.append((t_f, held, np.array([updater.offset_at(t_f + tau) for tau in taus], float) - held))
    end = loop.time_s
    kept = [k for k in kept if k[0] + taus.max() <= end]
    if len(kept) < 5:
        raise ParameterError("settings", f"{len(kept)} frames after {warmup_s} s",
                             "a run with at least 5 frames after the warm-up", "forecast accuracy")
    t = np.array([k[0] for k in kept])
    fc = np.array([k[2] for k in kept])  # forecast increments (frames, h, 3)
    tt, oo = np.array(times), np.array(offsets)

    def true_at(when: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(when, tt, oo[:, i]) for i in range(3)], axis=-1)

    moved = (true_at((t[:, None] + taus[None, :]).ravel()).reshape(len(t), len(taus), 3)
             - true_at(t)[:, None, :])  # true increments (frames, h, 3)
    rms_f = np.sqrt(np.mean(np.sum((moved - fc) ** 2, axis=2), axis=0))
    rms_h = np.sqrt(np.mean(np.sum(moved ** 2, axis=2), axis=0))
    if np.any(rms_h <= 0.0) or not np.all(np.isfinite(rms_f)):
        raise ParameterError("settings", "tissue that does not move", "moving tissue (a breathing run)",
                             "forecast accuracy")
    bound = linear_forecast_bound(true_at, t, taus, float(s.rate_hz))
    return ForecastAccuracy(tuple(float(x) for x in taus), tuple(float(x) for x in rms_f / rms_h),
                            tuple(float(x) for x in rms_f), tuple(float(x) for x in rms_h), len(kept),
                            s.motion_model, float(s.rate_hz), tuple(float(x) for x in bound))
