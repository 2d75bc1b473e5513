"""The tissue-point track in closed form: the estimate is the window's mean detection in the tissue frame plus the
translation now; the window drops old captures; the noise of the estimate falls as 1/√n; bad input is refused by
name."""

import math

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.estimation.tissue_point import TissuePointTrack


def test_the_estimate_is_the_mean_detection_in_the_tissue_frame_plus_the_translation_now():
    """Three detections, each minus its translation: (1, 2, 3), (3, 2, 1), (2, 2, 2) mm in the tissue frame, mean
    (2, 2, 2) mm; moved by the translation now, (0.5, -0.25, 0) mm.  Equal to round-off: 1e-18 m,
    about two units in the last place of float64 at 2 mm (4.3e-19 m; two subtractions, a mean of three, one
    addition)."""
    track = TissuePointTrack(window_s=10.0)
    assert track.estimate(np.zeros(3)) is None and len(track) == 0
    mm = 1e-3
    track.add(0.0, np.array([1.5, 2.0, 3.0]) * mm, np.array([0.5, 0.0, 0.0]) * mm)
    track.add(1.0, np.array([3.0, 2.5, 1.0]) * mm, np.array([0.0, 0.5, 0.0]) * mm)
    track.add(2.0, np.array([2.0, 2.0, 2.25]) * mm, np.array([0.0, 0.0, 0.25]) * mm)
    est = track.estimate(np.array([0.5, -0.25, 0.0]) * mm)
    rest = np.mean([np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0]), np.array([2.0, 2.0, 2.0])], axis=0) * mm
    assert np.allclose(est, rest + np.array([0.5, -0.25, 0.0]) * mm, rtol=0.0, atol=1e-18)


def test_the_window_keeps_the_captures_within_window_s_of_the_newest():
    """A 2 s window: after captures at 0, 1, 2, 3 s the one at 0 s is gone (3 s before the newest) and the one at
    1 s stays (2 s before it, the window's edge); a zero window keeps the newest alone."""
    track = TissuePointTrack(window_s=2.0)
    for t in range(4):
        track.add(float(t), np.full(3, float(t)), np.zeros(3))
    assert len(track) == 3
    assert np.array_equal(track.estimate(np.zeros(3)), np.full(3, 2.0))  # mean of 1, 2, 3
    newest = TissuePointTrack(window_s=0.0)
    for t in range(4):
        newest.add(float(t), np.full(3, float(t)), np.zeros(3))
    assert len(newest) == 1 and np.array_equal(newest.estimate(np.zeros(3)), np.full(3, 3.0))


def test_the_noise_of_the_estimate_falls_as_one_over_the_root_of_the_frames_in_the_window():
    """A fixed point detected with σ = 0.25 mm per coordinate, 1 Hz, a 15 s window (16 frames), while the tissue
    moves by a known translation: the estimate's error has standard deviation σ/4.  Over 4000 seeded repetitions
    (12 000 coordinates) the sample standard deviation is within 3 % of it: its relative standard error is
    1/√(2 × 12 000) = 0.65 %, so 3 % is more than 4 standard errors."""
    rng = np.random.default_rng(7)
    sigma, frames, reps = 2.5e-4, 16, 4000
    rest = np.array([1e-3, -2e-3, 0.05])
    errors = np.empty((reps, 3))
    for i in range(reps):
        track = TissuePointTrack(window_s=15.0)
        for k in range(frames):
            shift = np.array([2e-3 * math.sin(0.5 * k), 1e-3 * k, 0.0])  # the tissue's translation then
            track.add(float(k), rest + shift + rng.normal(0.0, sigma, 3), shift)
        now = np.array([-1e-3, 4e-3, 0.0])
        errors[i] = track.estimate(now) - (rest + now)
    assert abs(errors.std(ddof=1) / (sigma / math.sqrt(frames)) - 1.0) < 0.03
    assert abs(errors.mean()) < 5 * sigma / math.sqrt(frames * reps * 3)  # unbiased: within 5 standard errors


def test_bad_input_is_refused_by_name():
    with pytest.raises(ParameterError, match="tissue_point_window_s"):
        TissuePointTrack(window_s=-1.0)
    with pytest.raises(ParameterError, match="tissue_point_window_s"):
        TissuePointTrack(window_s=math.nan)
    track = TissuePointTrack(window_s=5.0)
    track.add(1.0, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="capture times must increase"):
        track.add(1.0, np.zeros(3), np.zeros(3))
    with pytest.raises(ParameterError, match="detected_m"):
        track.add(2.0, np.array([0.0, math.nan, 0.0]), np.zeros(3))
    with pytest.raises(ParameterError, match="translation_m"):
        track.add(2.0, np.zeros(3), np.zeros(2))
    assert len(track) == 1  # the refused detections were not kept
