"""The measurement timeline's documented contract: settings bounds, window, counters, and the in-order filter.

The filter reference (``_in_order``) is a plain :class:`TissueMotionEstimator` on its own model, driven through
the same base poses, that takes each frame at its capture instant: first with ``first_dt_s``, then with the
difference of the capture times.  The module promises that the timeline gives that result "to the last bit", so
filter states are compared with ``np.array_equal`` (no tolerance); counters are compared exactly for scripted
arrivals.  Two tests guard bugs these tests found (now fixed): the timeline kept a view of a float64 frame
buffer, and a late frame that the filter rejected had already rewound the timeline.
"""

import json

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.timeline import MeasurementTimeline, TimelineStats, time_key
from mpc_needle.estimation.ukf import TissueMotionEstimator

from .helpers import inserted_model

#: Camera period of the scripted runs, s (a capture instant every tick).
TICK = 0.1
#: Base insertion per tick, m: the model differs at every capture instant.
ADVANCE_M = 2e-4
#: Prediction interval before the first frame, s: neither the filter's 1/30 s nor the 0.1 s frame spacing, so
#: using the wrong interval shows in P.
FIRST_DT_S = 0.25


class _Path:
    """A needle inserted 4 cm, then pushed ``ADVANCE_M`` further along its shaft at every tick."""

    def __init__(self, model):
        self.model, self.p0, self.R = model, model.position.copy(), model.rotation.copy()

    def move(self, k):
        self.model.update(self.p0 + self.R[:, 2] * (ADVANCE_M * k), self.R)


def _start(make_chiba, settings=None):
    """(path, arc lengths of the tracked points (tip first, 5 mm apart), estimator on the path's model)."""
    model, arcs = inserted_model(make_chiba, "0.04")
    return _Path(model), arcs, TissueMotionEstimator(model, settings or EstimatorSettings())


def _frames(make_chiba, captures):
    """Measured points per capture tick: the model's points at that tick, a tissue translation and noise.

    Frame k tracks 3 + k % 3 points, so that the filter reports of different frames differ."""
    path, arcs, _ = _start(make_chiba)
    rng = np.random.default_rng(5)
    out = {}
    for k in range(max(captures) + 1):
        path.move(k)
        if k in captures:
            a = arcs[:3 + k % 3]
            out[k] = (path.model.points(a) + [4e-4 * k * TICK, -3e-4, 0.0] + rng.normal(0.0, 2.5e-4, (len(a), 3)), a)
    return out


def _in_order(make_chiba, frames, settings=None, first_dt=FIRST_DT_S):
    """The reference: each frame applied at its capture tick to the model of that tick (None: predict only)."""
    path, _, est = _start(make_chiba, settings)
    reports, t_prev = {}, None
    for k in range(max(frames) + 1):
        path.move(k)
        if k in frames:
            t = k * TICK
            pts, arcs = frames[k]
            reports[k] = est.step(pts, arcs, dt=first_dt if t_prev is None else t - t_prev)
            t_prev = t
    return est, reports


def _same_report(a, b):
    return (a.used, a.rejected_nonfinite, a.rejected_gate, a.repaired) == \
        (b.used, b.rejected_nonfinite, b.rejected_gate, b.repaired) and np.array_equal(a.mahalanobis2, b.mahalanobis2)


def test_time_key_is_whole_microseconds():
    assert time_key(1.0) == 1_000_000
    assert time_key(0.1 + 0.2) == time_key(0.3) == 300_000  # free of float round-off
    assert time_key(-0.5) == -500_000
    assert time_key(7 * TICK) == 700_000


@pytest.fixture
def estimator(make_chiba):
    return _start(make_chiba)[2]


@pytest.mark.parametrize("value", [0.0, 10.0])
def test_max_delay_bounds_are_accepted(estimator, value):
    assert MeasurementTimeline(estimator, max_delay_s=value).max_delay_s == value


@pytest.mark.parametrize("value", [np.nextafter(0.0, -1.0), np.nextafter(10.0, 11.0), float("nan")])
def test_max_delay_beyond_its_bounds_names_field_range_and_unit(estimator, value):
    with pytest.raises(ParameterError) as err:
        MeasurementTimeline(estimator, max_delay_s=float(value))
    e = err.value
    assert (e.field, e.source, e.allowed) == ("max_delay_s", "timeline", "0 <= max_delay_s <= 10 s")
    assert str(e).startswith("timeline: invalid max_delay_s = ")


def test_a_fresh_timeline_has_no_time_and_counts_nothing(estimator):
    """Before any record_model, no frame can be applied (no model of its capture); with no arrival time known,
    no delay is measured."""
    tl = MeasurementTimeline(estimator)
    assert tl.stats() == TimelineStats(0, 0, 0, 0, 0, 0, 0.0)
    assert tl.time_s is None
    prior = estimator.offset.copy()
    assert np.array_equal(tl.offset_at(3.0), prior)  # no frame yet: the filter's own estimate, no prediction
    assert tl.receive(0.0, np.zeros((1, 3)), [0.1]) is None
    assert tl.stats() == TimelineStats(received=1, applied=0, rewinds=0, reapplied=0, dropped_late=1,
                                       dropped_duplicate=0, max_delay_s=0.0)


def test_scripted_arrivals_give_the_in_order_filter_and_exact_counters(make_chiba):
    """Frames 0-7 captured every 0.1 s, arriving late, out of order, twice, or never recorded; window 0.3 s."""
    captures = range(9)
    frames = _frames(make_chiba, captures)
    frames[7] = (None, None)  # a frame without points: a prediction step
    ref, ref_reports = _in_order(make_chiba, {k: frames[k] for k in range(8)})

    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est, max_delay_s=0.3, first_dt_s=FIRST_DT_S)
    # tick of arrival -> captures arriving then, in this order (a float: a capture time never recorded)
    arrivals = {1: [1], 2: [2], 3: [0, 3],  # frame 0 is 0.3 s late, exactly the window: it goes first, rewinding
                5: [5], 6: [4, 6],          # frame 4 overtaken by frame 5: one frame re-applied
                7: [7, 5], 8: [6, 7.5],     # duplicates of frames 5 and 6; 0.75 s was never a capture instant
                12: [8]}                    # frame 8 arrives 0.4 s after its capture: beyond the window
    results = {}
    for k in range(13):
        t = k * TICK
        path.move(k)
        tl.record_model(t)
        for c in arrivals.get(k, []):
            pts, arcs = frames.get(c, (np.zeros((1, 3)), [0.1]))
            rep = tl.receive(c * TICK, pts, arcs, arrival_s=t)
            results.setdefault(c, []).append(rep)
        if k == 8:  # all of frames 0-7 are in: the filter is the in-order one, bit for bit
            assert np.array_equal(est.x, ref.x) and np.array_equal(est.P, ref.P)
    # each applied frame returns the report of its own filter step, also when it made the filter rewind (0, 4);
    # frames 1, 2 and 5 were first applied before an older frame arrived, so their reports are not the in-order ones
    for c in (0, 3, 4, 6, 7):
        assert _same_report(results[c][0], ref_reports[c]), c
    assert results[7][0].used == 0  # no points: predict only
    assert results[5][1] is None and results[6][1] is None and results[7.5] == [None] and results[8] == [None]
    assert np.array_equal(est.x, ref.x) and np.array_equal(est.P, ref.P)  # drops change nothing
    assert tl.time_s == 7 * TICK  # the newest applied capture
    st = tl.stats()
    assert (st.received, st.applied, st.rewinds, st.reapplied, st.dropped_late, st.dropped_duplicate) == \
        (12, 8, 2, 3, 2, 2)
    # the longest delay seen counts dropped frames too: frame 8, (1.2 - 0.8) s, computed from whole microseconds
    # (4e5 * 1e-6), so within one ulp of 0.4
    assert st.max_delay_s == pytest.approx(0.4, abs=1e-15)
    d = st.to_dict()
    # JSON-ready: counters stay integers, the delay is given to the microsecond the timeline resolves
    assert d == {"received": 12, "applied": 8, "rewinds": 2, "reapplied": 3, "dropped_late": 2,
                 "dropped_duplicate": 2, "max_delay_s": 0.4}
    assert all(type(d[k]) is int for k in d if k != "max_delay_s")
    assert json.loads(json.dumps(d)) == d


def test_the_default_window_is_half_a_second_bound_included(make_chiba):
    frames = _frames(make_chiba, [0])
    pts, arcs = frames[0]
    for last, applied in ((0.5, True), (0.500001, False)):
        path, _, est = _start(make_chiba)
        tl = MeasurementTimeline(est)  # default max_delay_s
        for t in (0.0, 0.1, 0.2, 0.3, 0.4, last):
            tl.record_model(t)
        rep = tl.receive(0.0, pts, arcs)
        assert (rep is not None) == applied, last
        assert tl.stats().dropped_late == (0 if applied else 1)


def test_a_frame_at_the_window_edge_is_still_known_as_applied(make_chiba):
    """A frame that is not older than the window stays a duplicate; once it has left the window it is late."""
    frames = _frames(make_chiba, [0])
    pts, arcs = frames[0]
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est, max_delay_s=0.2)
    tl.record_model(1.0)
    assert tl.receive(1.0, pts, arcs) is not None
    tl.record_model(1.2)
    assert tl.receive(1.0, pts, arcs) is None
    assert (tl.stats().dropped_duplicate, tl.stats().dropped_late) == (1, 0)
    tl.record_model(1.200001)
    assert tl.receive(1.0, pts, arcs) is None
    assert (tl.stats().dropped_duplicate, tl.stats().dropped_late) == (1, 1)


def test_a_frame_from_before_the_kept_history_is_dropped_even_if_its_instant_is_recorded_again(make_chiba):
    """Once a frame has left the window the filter cannot go back before it; applying an older frame, or the
    same one, would break capture order, so it is dropped as late whatever snapshots exist."""
    frames = _frames(make_chiba, [0])
    pts, arcs = frames[0]
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est, max_delay_s=0.1)
    tl.record_model(1.0)
    assert tl.receive(1.0, pts, arcs) is not None
    tl.record_model(1.2)  # the frame of 1.0 s leaves the window
    x, P = est.state()
    tl.record_model(1.0)  # the instant recorded again (e.g. a replayed clock)
    assert tl.receive(1.0, pts, arcs) is None
    assert tl.receive(0.95, pts, arcs) is None  # never recorded
    st = tl.stats()
    assert (st.applied, st.dropped_late, st.dropped_duplicate) == (1, 2, 0)
    assert np.array_equal(est.x, x) and np.array_equal(est.P, P)


def test_arrival_defaults_to_the_last_recorded_instant(make_chiba):
    frames = _frames(make_chiba, [1])
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est)
    for k in range(3):
        path.move(k)
        tl.record_model(k * TICK)
    assert tl.receive(1 * TICK, *frames[1]) is not None  # no arrival_s: it arrives at 0.2 s
    # (200000 - 100000) µs * 1e-6: within one ulp of 0.1 s
    assert tl.stats().max_delay_s == pytest.approx(0.1, abs=1e-15)


def test_offset_at_is_the_motion_model_prediction_from_the_newest_frame(make_chiba):
    settings = EstimatorSettings(motion_model="constant-velocity")
    frames = _frames(make_chiba, [0, 1, 2])  # the translation drifts 0.4 mm/s along x
    ref, _ = _in_order(make_chiba, frames, settings, first_dt=1 / 30)
    path, _, est = _start(make_chiba, settings)
    tl = MeasurementTimeline(est)
    for k in range(3):
        path.move(k)
        tl.record_model(k * TICK)
        tl.receive(k * TICK, *frames[k])
    x = ref.x
    assert np.array_equal(est.x, x)
    assert abs(x[2]) > 1e-5  # a velocity the prediction must use (m/s)
    # constant velocity: position + (t - t_last) * velocity, t_last = 0.2 s, the last capture; the same float
    # operations as the filter's motion model, so within a few ulps of the metre-scale values (1e-15 m)
    for t in (0.2, 0.5, 1.3):
        tau = t - 2 * TICK
        expected = np.array([x[0] + tau * x[2], x[1] + tau * x[3], 0.0])
        np.testing.assert_allclose(tl.offset_at(t), expected, rtol=0, atol=1e-15)


def test_the_first_prediction_interval_defaults_to_the_filter_period(make_chiba):
    frames = _frames(make_chiba, [0])
    ref, _ = _in_order(make_chiba, frames, first_dt=1 / 30)
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est)
    assert tl.first_dt_s == est.dt == 1 / 30
    path.move(0)
    tl.record_model(0.0)
    tl.receive(0.0, *frames[0])
    assert np.array_equal(est.P, ref.P)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("reused", ["points", "arcs"])
def test_a_caller_may_reuse_its_frame_buffers(make_chiba, reused, dtype):
    """A tracker that writes each frame into the same array: a later rewind must re-apply what the frame held
    when it was received, not what the buffer holds now."""
    path, arcs0, _ = _start(make_chiba)
    data = {}
    for k in range(3):  # 4 points per frame, at arc lengths that differ per frame
        path.move(k)
        a = (arcs0[:4] - 1e-3 * k).astype(dtype)
        data[k] = ((path.model.points(a.astype(float)) + [2e-4 * k, 1e-4, 0.0]).astype(dtype), a)
    ref, _ = _in_order(make_chiba, data, first_dt=1 / 30)
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est)
    buf_pts, buf_arcs = np.empty((4, 3), dtype), np.empty(4, dtype)
    for k in range(3):
        path.move(k)
        tl.record_model(k * TICK)
    for k in (1, 2, 0):  # frame 0 last: the filter rewinds and re-applies frames 1 and 2
        pts, arcs = data[k]
        if reused == "points":
            buf_pts[:] = pts
            pts = buf_pts
        else:
            buf_arcs[:] = arcs
            arcs = buf_arcs
        tl.receive(k * TICK, pts, arcs, arrival_s=2 * TICK)
    assert tl.stats().rewinds == 1
    assert np.array_equal(est.x, ref.x) and np.array_equal(est.P, ref.P)


def _two_applied(make_chiba):
    """A timeline that has applied the frames of 0.1 and 0.2 s (recorded 0, 0.1, 0.2 s), the data of frame 0."""
    frames = _frames(make_chiba, [0, 1, 2])
    path, _, est = _start(make_chiba)
    tl = MeasurementTimeline(est)
    for k in range(3):
        path.move(k)
        tl.record_model(k * TICK)
        if k:
            tl.receive(k * TICK, *frames[k])
    return path, est, tl, frames


def _state(path, est, tl):
    return tl.stats(), tl.time_s, est.x.copy(), est.P.copy(), path.model.state.tip.copy()


def _unchanged_but_received(path, est, tl, before):
    """Nothing changed since ``before`` but one more frame received, 0.2 s after its capture: counters, newest
    time, filter, live model."""
    stats, time_s, x, P, tip = before
    seen = {"received": stats.received + 1, "max_delay_s": max(stats.max_delay_s, (200_000 - 0) * 1e-6)}
    return (tl.stats() == TimelineStats(**{**stats.__dict__, **seen})
            and tl.time_s == time_s and np.array_equal(est.x, x) and np.array_equal(est.P, P)
            and np.array_equal(path.model.state.tip, tip))


def test_a_late_frame_whose_points_are_not_3_vectors_raises_and_changes_nothing_but_the_count(make_chiba):
    path, est, tl, frames = _two_applied(make_chiba)
    _, arcs = frames[0]
    before = _state(path, est, tl)
    with pytest.raises(ValueError):
        tl.receive(0.0, np.zeros(3 * len(arcs) + 1), arcs, arrival_s=2 * TICK)
    assert _unchanged_but_received(path, est, tl, before)


def test_a_late_frame_the_filter_rejects_leaves_the_timeline_and_the_model_as_they_were(make_chiba):
    path, est, tl, frames = _two_applied(make_chiba)
    pts, arcs = frames[0]
    before = _state(path, est, tl)
    with pytest.raises(ParameterError, match="arc_lengths_m"):
        tl.receive(0.0, pts, arcs[:-1], arrival_s=2 * TICK)
    assert _unchanged_but_received(path, est, tl, before)


def test_a_failure_while_re_applying_later_frames_restores_the_timeline_and_the_filter(make_chiba, monkeypatch):
    """The late frame of 0 s rewinds the filter and re-applies the frames of 0.1 and 0.2 s; the filter fails on
    the second of those.  The failure reaches the caller unchanged, and the timeline, the filter and the live
    model are as before, so the same late frame can be received again and gives what it gives without the
    failure."""
    path, est, tl, frames = _two_applied(make_chiba)
    before = _state(path, est, tl)
    step, calls = est.step, []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("injected failure")
        return step(*args, **kwargs)

    monkeypatch.setattr(est, "step", failing)
    with pytest.raises(RuntimeError, match="injected failure"):
        tl.receive(0.0, *frames[0], arrival_s=2 * TICK)
    assert _unchanged_but_received(path, est, tl, before)
    monkeypatch.setattr(est, "step", step)
    tl.receive(0.0, *frames[0], arrival_s=2 * TICK)
    _, ref, ref_tl, _ = _two_applied(make_chiba)
    ref_tl.receive(0.0, *frames[0], arrival_s=2 * TICK)
    assert tl.stats().rewinds == 1 and np.array_equal(est.x, ref.x) and np.array_equal(est.P, ref.P)
