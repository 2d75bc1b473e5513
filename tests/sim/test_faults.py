"""The tracking fault injector: each fault applied as specified, and the fault settings validated."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.faults import FAULT_PRESETS, FaultInjector, TrackingFaults, faults_from_names

from ..helpers import FPS


def test_injector_applies_each_fault_as_specified():
    f = TrackingFaults(dropout_every_s=2.0, dropout_s=0.5, outlier_every_s=1.0, outlier_burst_s=0.5,
                       outlier_fraction=0.2, nonfinite_fraction=0.1, spurious_fraction=0.2, latency_s=(0.1, 0.3))
    inj = FaultInjector(f, 0, 0.12, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    z = np.linspace(0.05, 0.0, 11)
    clean = np.column_stack([np.zeros(11), np.zeros(11), z])
    arcs = 0.12 - 5e-3 * np.arange(11)
    drops = displaced = spurious = nonfinite = burst_frames = 0
    latencies = []
    for k in range(3000):
        t = k / FPS
        fr = inj.apply(t, clean, arcs)
        latencies.append(fr.arrival_s - fr.capture_s)
        if f.in_dropout(t):
            assert len(fr.points_m) == 0
            drops += 1
            continue
        spurious += len(fr.points_m) == 13
        nonfinite += not np.all(np.isfinite(fr.points_m))
        finite = np.all(np.isfinite(fr.points_m[:11]), axis=1)
        d = np.linalg.norm(fr.points_m[:11][finite] - clean[finite], axis=1)
        if f.in_outlier_burst(t):
            moved = d[d > 1e-9]
            assert np.all((moved > 0.01 - 1e-12) & (moved < 0.05 + 1e-12))
            displaced += len(moved)
            burst_frames += 1
        if len(fr.points_m) == 13:
            assert fr.arc_lengths_m[11] > 0.12 and fr.points_m[12][2] < 0  # beyond the tip; above the surface
    frames = 3000 - drops
    assert abs(drops / 3000 - 0.25) < 0.01  # 0.5 s of every 2 s
    assert abs(displaced / (11 * burst_frames) - 0.2) < 0.02  # 20 % of the points of burst frames
    assert abs(spurious / frames - 0.2) < 0.03 and abs(nonfinite / frames - 0.1) < 0.03
    assert min(latencies) >= 0.1 and max(latencies) <= 0.3


def test_fault_settings_are_validated():
    with pytest.raises(ParameterError, match="dropout_s"):
        TrackingFaults(dropout_every_s=1.0, dropout_s=2.0)
    with pytest.raises(ParameterError, match="latency_s"):
        TrackingFaults(latency_s=(0.3, 0.1))
    with pytest.raises(ParameterError, match="outlier_fraction"):
        TrackingFaults(outlier_fraction=1.5)
    with pytest.raises(ParameterError, match="faults"):
        faults_from_names("dropouts,typo")
    assert faults_from_names("all") == TrackingFaults(**{k: v for p in FAULT_PRESETS.values() for k, v in p.items()})
    assert not faults_from_names("none").active
