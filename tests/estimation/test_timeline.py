"""The measurement timeline: out-of-order and late frames give the in-order estimate, frames older than
the window and duplicates are dropped."""

import math

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.timeline import MeasurementTimeline
from mpc_needle.estimation.ukf import TissueMotionEstimator

from ..helpers import FPS
from .helpers import inserted_model, noisy_frame


def _timeline_run(make_chiba, delays, every=1):
    """Frames of a moving needle (one per ``every`` ticks) through a MeasurementTimeline, frame k
    arriving ``delays[k]`` after its capture.

    The live model's tissue offset is reset to zero before each update, so that
    its history (the recorded snapshots) does not depend on the arrival order.
    """
    model, arcs = inserted_model(make_chiba, "0.04")
    est = TissueMotionEstimator(model, EstimatorSettings(initial_std_m=2e-3))
    tl = MeasurementTimeline(est, max_delay_s=0.5)
    rng = np.random.default_rng(11)
    p0, R = model.position.copy(), model.rotation.copy()
    frames, in_flight = [], []
    K = len(delays) * every
    for k in range(K + 12):
        t = k / FPS
        model.tissue_offset = np.zeros(3)
        model.update(p0 + np.array([0.0, 0.0, 1e-4 * k]), R)
        if k < K and k % every == 0:
            tl.record_model(t)
            truth = [1e-3 * math.sin(0.5 * t), 5e-4, 0.0]
            pts = noisy_frame(model, arcs, truth, rng)
            frames.append((t, pts))
            in_flight.append((t + delays[k // every], k, t, pts))
        in_flight.sort()
        while in_flight and in_flight[0][0] <= t + 1e-9:
            _, _, tc, pts = in_flight.pop(0)
            tl.receive(tc, pts, arcs, arrival_s=t)
    return est, tl


def test_out_of_order_frames_give_the_in_order_estimate_bitwise(make_chiba):
    K = 60
    in_order, tl0 = _timeline_run(make_chiba, np.zeros(K))
    delays = np.random.default_rng(3).uniform(0.1, 0.3, K)  # 100-300 ms: frames overtake each other
    late, tl1 = _timeline_run(make_chiba, delays)
    assert tl0.stats().rewinds == 0
    st = tl1.stats()
    assert st.rewinds > 10 and st.dropped_late == 0 and st.applied == K
    assert 0.1 <= st.max_delay_s <= 0.3 + 1.0 / FPS
    # the filter is a function of the capture-ordered frames and the model history only
    assert np.array_equal(in_order.x, late.x)
    assert np.array_equal(in_order.P, late.P)


def test_late_frames_between_sparse_images_use_the_model_of_their_capture(make_chiba):
    """At 1 Hz the model is recorded at image instants only; a frame 200 ms late must not be
    applied to the live model, whose base has moved on since."""
    in_order, _ = _timeline_run(make_chiba, np.zeros(8), every=30)
    late, tl = _timeline_run(make_chiba, np.full(8, 0.2), every=30)
    assert tl.stats().rewinds == 0 and tl.stats().applied == 8
    assert np.array_equal(in_order.x, late.x) and np.array_equal(in_order.P, late.P)


def test_frames_older_than_the_window_and_duplicates_are_dropped(make_chiba):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    tl = MeasurementTimeline(est, max_delay_s=0.2)
    rng = np.random.default_rng(0)
    for k in range(20):
        tl.record_model(k / FPS)
    pts = noisy_frame(model, arcs, [0, 0, 0], rng)
    assert tl.receive(19 / FPS, pts, arcs) is not None
    assert tl.receive(19 / FPS, pts, arcs) is None  # duplicate
    assert tl.receive(2 / FPS, pts, arcs) is None  # 0.57 s old: beyond the 0.2 s window
    assert tl.receive(25 / FPS, pts, arcs) is None  # never recorded
    st = tl.stats()
    assert (st.dropped_duplicate, st.dropped_late, st.applied) == (1, 2, 1)
    with pytest.raises(ParameterError, match="max_delay_s"):
        MeasurementTimeline(est, max_delay_s=-1.0)
