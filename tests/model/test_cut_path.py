"""The rest cut path (:class:`mpc_needle.model.cut_path.CutPath`) on hand-built polylines.

Every polyline here has dyadic node coordinates and dyadic segment lengths, so
piecewise-linear interpolation and extrapolation are exact in floating point:
positions and slopes are compared with ``==`` (no tolerance) against values
worked out by hand.  The first node is at l = 0.5, not 0, so that a formula
that confuses l - l0 with l + l0 shows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_needle.model.cut_path import CutPath

# nodes (l, P) of a polyline with three different segment slopes
L4 = [0.5, 1.0, 2.0, 3.0]
P4 = [[0.0, 0.0, 0.0], [0.5, -0.25, 0.5], [1.5, -0.25, 1.5], [1.5, 0.75, 2.5]]
# slope of each segment, by hand: (P[j+1] - P[j]) / (l[j+1] - l[j])
S4 = [[1.0, -0.5, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]


def _path(ls=L4, ps=P4, capacity=256) -> CutPath:
    cp = CutPath(capacity)
    for l, p in zip(ls, ps):
        cp.append(l, np.array(p, float))
    return cp


def _expected(l: float, ls=L4, ps=P4, slopes=S4) -> tuple[np.ndarray, np.ndarray]:
    """c_T(l) and its slope on the polyline, by hand: the segment containing l, the end ones extended;
    at a node, the segment that starts there."""
    j = 0
    while j + 1 < len(ls) - 1 and l >= ls[j + 1]:
        j += 1
    s = np.array(slopes[j], float)
    return np.array(ps[j], float) + s * (l - ls[j]), s


def _assert_samples(cp: CutPath, at, ls=L4, ps=P4, slopes=S4) -> None:
    pts, tans = cp.sample(np.array(at, float))
    assert pts.shape == tans.shape == (len(at), 3)
    for i, l in enumerate(at):
        p, s = _expected(l, ls, ps, slopes)
        assert np.array_equal(pts[i], p), (l, pts[i], p)
        assert np.array_equal(tans[i], s), (l, tans[i], s)


# within each segment, at every node, and beyond both ends
SAMPLE_AT = [-0.5, 0.0, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 5.0]


def test_a_new_path_is_empty():
    cp = CutPath()
    assert cp.count == 0 and cp.length == 0.0
    assert cp.capacity == 256  # the documented default of the constructor
    assert cp.generation == 0  # no reallocation yet
    assert cp.l.shape == (0,) and cp.points.shape == (0, 3)
    pts, tans = cp.sample(np.array([0.0, 0.1, 2.0]))
    assert pts.shape == tans.shape == (3, 3)
    assert not pts.any() and not tans.any()


def test_a_shared_counter_holds_the_node_count():
    counter = np.array([7.0])  # a stale value: the new path starts empty and says so in the counter
    cp = CutPath(8, counter=counter)
    assert counter[0] == 0.0 and cp.count == 0
    cp.append(0.0, np.zeros(3))
    cp.append(1.0, np.ones(3))
    assert counter[0] == 2.0 and cp.count == 2


def test_piecewise_linear_sample_with_extended_end_segments():
    cp = _path()
    assert cp.count == 4 and cp.length == 3.0
    assert np.array_equal(cp.l, L4) and np.array_equal(cp.points, P4)
    l_last, p_last = cp.last()
    assert l_last == 3.0 and np.array_equal(p_last, P4[-1])
    # at a node the slope is that of the segment starting there (at 1.0 and 2.0 the slopes change)
    _assert_samples(cp, SAMPLE_AT)
    assert not cp.l.flags.writeable and not cp.points.flags.writeable


def test_a_single_node_is_a_constant_path():
    cp = _path(L4[:1], P4[:1])
    pts, tans = cp.sample(np.array([-1.0, 0.5, 4.0]))
    assert np.array_equal(pts, np.tile(P4[0], (3, 1))) and not tans.any()


def test_append_requires_increasing_l_and_leaves_the_path_unchanged():
    cp = _path(L4[:2], P4[:2])
    for bad in (1.0, 0.75, -1.0):  # equal to the last l; between the last two; before the first
        with pytest.raises(ValueError) as exc:
            cp.append(bad, np.ones(3))
        assert str(exc.value) == f"cut-path nodes must have increasing l (got {bad} after 1.0)"
        assert cp.count == 2
    cp.append(2.0, np.array(P4[2], float))
    _assert_samples(cp, SAMPLE_AT, L4[:3], P4[:3], S4[:2])


def test_growth_keeps_the_nodes_and_counts_each_reallocation():
    cp = CutPath(2)
    for l, p in zip(L4, P4):
        before_gen, before_bufs = cp.generation, cp.buffers
        cp.append(l, np.array(p, float))
        moved = any(a is not b for a, b in zip(cp.buffers, before_bufs))
        assert cp.generation == before_gen + moved  # one count per reallocation, none otherwise
        assert cp.capacity >= cp.count
    assert cp.generation >= 1  # 4 nodes in room for 2: at least one reallocation happened
    _assert_samples(cp, SAMPLE_AT)
    l, p, slope = cp.buffers  # the stored arrays the kernel reads: the nodes and the segment slopes
    assert np.array_equal(l[:4], L4) and np.array_equal(p[:4], P4) and np.array_equal(slope[:3], S4)


def test_growth_is_amortised():
    cp = CutPath(1)
    n, moves = 1000, 0
    for i in range(n):
        bufs = cp.buffers
        cp.append(float(i), np.array([0.0, 0.0, float(i)]))
        moves += cp.buffers[0] is not bufs[0]
    assert cp.count == n and cp.capacity >= n
    assert cp.generation == moves  # generation counts the reallocations
    # geometric growth: O(log n) reallocations (doubling needs 10), not one per append
    assert 1 <= cp.generation <= math.ceil(math.log2(n)) + 1
    pts, tans = cp.sample(np.array([0.5, 998.5]))
    assert np.array_equal(pts[:, 2], [0.5, 998.5]) and np.array_equal(tans[:, 2], [1.0, 1.0])


def test_reserve_grows_only_when_needed():
    cp = _path(capacity=4)
    bufs = cp.buffers
    for room in (0, 3, 4):  # already there: the same buffers, no reallocation counted
        cp.reserve(room)
        assert cp.capacity == 4 and cp.generation == 0
        assert all(a is b for a, b in zip(cp.buffers, bufs))
    cp.reserve(100)
    assert cp.capacity >= 100 and cp.generation == 1
    assert cp.count == 4 and np.array_equal(cp.l, L4) and np.array_equal(cp.points, P4)
    _assert_samples(cp, SAMPLE_AT)
    cp.reserve(cp.capacity)
    assert cp.generation == 1


def test_assign_copies_in_place_and_grows_only_when_it_must():
    src = _path(capacity=8)
    dst = _path(L4[:2], [[9.0, 9.0, 9.0], [8.0, 8.0, 8.0]], capacity=64)
    bufs = dst.buffers
    dst.assign(src)  # a source with a smaller capacity: the buffers stay
    assert all(a is b for a, b in zip(dst.buffers, bufs)) and dst.generation == 0
    assert dst.count == 4
    _assert_samples(dst, SAMPLE_AT)
    small = CutPath(2)
    small.assign(src)  # it must grow
    assert small.capacity >= 4 and small.generation == 1
    _assert_samples(small, SAMPLE_AT)
    src.truncate(1)  # the copies are independent of the source
    _assert_samples(dst, SAMPLE_AT)
    same = _path(capacity=4)
    bufs = same.buffers
    same.assign(_path(capacity=4))  # equal capacities: no reallocation
    assert all(a is b for a, b in zip(same.buffers, bufs)) and same.generation == 0


def test_copy_is_independent_and_round_trips_without_reallocation():
    cp = _path(capacity=4)
    dup = cp.copy()
    assert dup.count == 4 and dup.capacity == cp.capacity
    _assert_samples(dup, SAMPLE_AT)
    dup.replace_last(4.0, np.array([9.0, 9.0, 9.0]))
    _assert_samples(cp, SAMPLE_AT)
    # snapshot and restore (NeedleModel.snapshot / restore): copy, then assign back into the same buffers
    for path in (cp, _path(L4[:1], P4[:1], capacity=1)):
        snap, bufs, gen = path.copy(), path.buffers, path.generation
        path.assign(snap)
        assert path.generation == gen and all(a is b for a, b in zip(path.buffers, bufs))
    empty = CutPath(0).copy()
    assert empty.count == 0
    empty.append(0.0, np.zeros(3))
    assert empty.count == 1


def test_replace_last_moves_the_end_node():
    cp = _path()
    cp.replace_last(4.0, np.array([1.5, 0.75, 4.5]))  # the last segment becomes (0, 0.5, 1.5) per unit l
    assert cp.count == 4 and np.array_equal(cp.l, [0.5, 1.0, 2.0, 4.0])
    _assert_samples(cp, SAMPLE_AT, [0.5, 1.0, 2.0, 4.0], P4[:3] + [[1.5, 0.75, 4.5]], S4[:2] + [[0.0, 0.5, 1.5]])
    single = _path(L4[:1], P4[:1])
    single.replace_last(2.0, np.array([1.0, 2.0, 3.0]))
    assert single.count == 1 and single.length == 2.0 and np.array_equal(single.points, [[1.0, 2.0, 3.0]])


def test_replace_last_errors_leave_the_path_unchanged():
    with pytest.raises(ValueError, match=r"^the cut path has no node to replace$"):
        CutPath().replace_last(0.0, np.zeros(3))
    cp = _path()
    with pytest.raises(ValueError, match="increasing l"):
        cp.replace_last(1.0, np.zeros(3))  # not beyond the node before the last
    assert cp.count == 4 and np.array_equal(cp.l, L4) and np.array_equal(cp.points, P4)
    _assert_samples(cp, SAMPLE_AT)


# a path that wanders off the chord between its node at l = 1 and its end at l = 5 (chord length 4: dyadic weights)
LW = [0.5, 1.0, 2.0, 3.0, 5.0]
PW = [[0.25, 0.0, 0.0], [0.5, 0.0, 1.0], [3.0, -1.0, 2.0], [-2.0, 4.0, 3.0], [4.5, 2.0, 5.0]]


def test_straighten_puts_the_nodes_after_l_from_on_the_chord():
    cp = _path(LW, PW)
    cp.straighten(1.0)
    chord = (np.array(PW[4]) - np.array(PW[1])) / 4.0  # (1, 0.5, 1) per unit l
    on_chord = [np.array(PW[1]) + chord * (l - 1.0) for l in LW[1:]]
    assert np.array_equal(cp.l, LW)
    assert np.array_equal(cp.points[:2], PW[:2])  # before and at l_from: unchanged
    assert np.array_equal(cp.points[1:], on_chord)  # after it, up to the unchanged end: on the chord
    first = ((np.array(PW[1]) - np.array(PW[0])) / 0.5).tolist()
    _assert_samples(cp, [-1.0, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0],
                    LW, cp.points.tolist(), [first] + [chord.tolist()] * 3)


def test_straighten_a_single_interior_node():
    ls, ps = [LW[1], LW[3], LW[4]], [PW[1], PW[3], PW[4]]  # l = 1, 3, 5: the node at 3 goes onto the chord
    cp = _path(ls, ps)
    cp.straighten(1.0)
    chord = (np.array(PW[4]) - np.array(PW[1])) / 4.0
    assert np.array_equal(cp.points, [PW[1], np.array(PW[1]) + 2.0 * chord, PW[4]])
    _assert_samples(cp, [0.0, 1.0, 2.0, 3.0, 4.0, 6.0], ls, cp.points.tolist(), [chord.tolist()] * 2)


def test_straighten_with_nothing_between_changes_nothing():
    for l_from in (3.0, 5.0, 7.0):  # the node before the end, the end, beyond the end
        cp = _path(LW, PW)
        cp.straighten(l_from)
        assert np.array_equal(cp.points, PW)
        _assert_samples(cp, [0.75, 1.5, 2.5, 4.0, 6.0], LW, PW,
                        [((np.array(PW[j + 1]) - np.array(PW[j])) / (LW[j + 1] - LW[j])).tolist() for j in range(4)])


def test_operations_on_a_full_buffer():
    """A path filled to its capacity: nothing reads or writes past the buffers."""
    cp = _path(LW, PW, capacity=5)
    assert cp.count == cp.capacity == 5
    cp.straighten(1.0)
    cp.straighten(7.0)  # beyond the end: nothing to do
    assert cp.count == 5 and cp.capacity == 5
    for keep in (5, 4, 3):
        cp.truncate(keep)
        assert cp.count == keep
    one = _path(L4[:1], P4[:1], capacity=1)
    one.truncate(1)
    assert one.count == 1 and np.array_equal(one.points, P4[:1])
    none = CutPath(0)  # no room at all
    none.straighten(0.0)
    none.truncate(0)
    assert none.count == 0 and none.sample(np.array([1.0]))[0].shape == (1, 3)


def test_truncate_undoes_appends():
    cp = _path(L4[:2], P4[:2])
    ref = cp.sample(np.array(SAMPLE_AT))
    for extra in (1, 2):
        for l, p in zip(L4[2:2 + extra], P4[2:2 + extra]):
            cp.append(l, np.array(p, float))
        cp.truncate(2)
        assert cp.count == 2 and cp.length == 1.0
        got = cp.sample(np.array(SAMPLE_AT))
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])
    cp.truncate(1)
    pts, tans = cp.sample(np.array([0.0, 2.0]))
    assert np.array_equal(pts, np.tile(P4[0], (2, 1))) and not tans.any()
    cp.truncate(0)
    assert cp.count == 0 and cp.length == 0.0


def test_truncate_rejects_counts_outside_the_path():
    cp = _path()
    for bad in (5, -1):
        with pytest.raises(ValueError) as exc:
            cp.truncate(bad)
        assert str(exc.value) == f"cannot truncate 4 nodes to {bad}"
    assert cp.count == 4
