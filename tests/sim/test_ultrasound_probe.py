"""The simulated 3-D ultrasound probe: geometry, speckle statistics, attenuation, the needle's echo, the sweep."""

import math

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.ultrasound_settings import EchoSettings, ProbeSettings
from tests.ultrasound.helpers import StraightNeedle, amplitude, probe

#: A needle 8 cm deep from the probe face, along the lateral axis (world z), perpendicular to the beam.
NEEDLE_TIP = np.array([0.0, 0.0, 0.08])


def test_probe_frame_is_a_right_handed_rotation_and_the_face_centre_sits_on_the_beam():
    p = ProbeSettings()
    R = p.direction
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    ni, nj, nk = p.shape_ijk
    assert (ni, nj, nk) == (61, 221, 81)  # 30 mm x 110 mm x 40 mm at 0.5 mm
    # the voxel at the centre of the first depth row lies on the beam through the face centre, at depth_range[0]
    centre = p.origin_m + R @ (p.voxel_m * np.array([0, (nj - 1) / 2, (nk - 1) / 2]))
    np.testing.assert_allclose(centre, np.asarray(p.position_m) + p.depth_range_m[0] * R[:, 0], atol=1e-12)


@pytest.mark.parametrize("field, value", [("voxel_m", 5e-3), ("volume_rate_hz", 0.0), ("latency_s", -1.0),
                                          ("beam_direction", (0.0, 0.0, 0.0))])
def test_bad_probe_settings_name_the_field(field, value):
    with pytest.raises(ParameterError, match=field):
        ProbeSettings(**{field: value})


def test_tissue_speckle_is_rayleigh_and_attenuation_follows_the_settings():
    """Fully developed speckle: the envelope of a complex Gaussian field is Rayleigh, whose mean² / mean-square
    is π/4 (0.785).  The two-way attenuation makes the amplitude fall by 2 α f dB per cm of depth."""
    p = probe(seed=3)
    vol = p.volume_at(0.0, StraightNeedle(NEEDLE_TIP, inserted_m=0.0))  # no needle in the tissue
    e = EchoSettings()
    amp = amplitude(vol.data[:, 30:, :])  # below the surface (lateral index >= 10 is tissue), all depths
    gain = e.gain(p.depths_m)
    a = amp / gain[None, None, :]  # undo the attenuation: a homogeneous speckle field
    ratio = a.mean() ** 2 / (a ** 2).mean()
    # ~3e5 voxels in ~1e4 independent speckle cells: the ratio's scatter is ~0.003; the receiver noise (5 % of
    # the tissue RMS) and the 0.2 dB quantisation move it by less than 0.01
    assert ratio == pytest.approx(math.pi / 4, abs=0.02)
    depth_db = 20 * np.log10(np.median(amp, axis=(0, 1)))
    slope = np.polyfit(100 * p.depths_m, depth_db, 1)[0]  # dB per cm
    assert slope == pytest.approx(-2 * e.attenuation_db_per_cm_mhz * e.frequency_mhz, rel=0.05)


def test_same_seed_same_volume_other_seed_other_volume():
    needle = StraightNeedle(NEEDLE_TIP)
    a, b, c = (probe(seed=s).volume_at(0.0, needle).data for s in (5, 5, 6))
    assert np.array_equal(a, b)
    assert np.mean(a != c) > 0.5


def _peak_db(vol, needle) -> tuple[float, float]:
    """The brightest echo within 1 mm of the needle 2 cm from its tip (dB of the display), and the two-way
    attenuation there relative to the focus (dB)."""
    mid = needle.points([needle.model.needle.length_m - 0.02])[0]
    i, j, k = np.round(vol.index(mid)).astype(int)
    depth = (mid - ProbeSettings().position_m) @ ProbeSettings().direction[:, 0]
    return (20 * math.log10(amplitude(vol.data[k - 2:k + 3, j - 2:j + 3, i - 2:i + 3]).max()),
            20 * math.log10(float(EchoSettings().gain(depth))))


def test_needle_echo_is_bright_and_falls_with_its_angle_to_the_beam():
    p = probe(seed=1)
    flat = StraightNeedle(NEEDLE_TIP)
    tilt = math.radians(20.0)  # towards the beam (world -x), 20 degrees from perpendicular
    tilted = StraightNeedle(NEEDLE_TIP, direction=(-math.sin(tilt), 0.0, math.cos(tilt)))
    e = EchoSettings()
    tissue_db = -e.tissue_level_db  # the tissue's RMS echo at the focus, dB of the display
    (flat_db, flat_gain), (tilted_db, tilted_gain) = (_peak_db(p.volume_at(0.0, n), n) for n in (flat, tilted))
    # perpendicular: the set echo over the tissue's RMS, give or take the speckle it adds to (a few dB)
    assert flat_db - flat_gain - tissue_db == pytest.approx(20 * math.log10(e.needle_echo), abs=4.0)
    # tilted: the specular factor exp(-φ²/2w²), -7.7 dB at 20° for w = 15°, once the attenuation is taken out
    # (that point of the tilted needle is 7 mm shallower); the speckle moves a peak by up to ~3 dB
    expected = 20 * math.log10(math.exp(-0.5 * (20.0 / e.specular_width_deg) ** 2))
    assert (tilted_db - tilted_gain) - (flat_db - flat_gain) == pytest.approx(expected, abs=3.0)


class _MovingNeedle(StraightNeedle):
    """A needle along the elevation axis (world y), whose depth grows at ``speed`` m/s: set by :meth:`at`."""

    def __init__(self, speed: float) -> None:
        super().__init__([0.0, 0.03, 0.05], direction=(0.0, 1.0, 0.0), inserted_m=0.06)
        self.speed, self.start = speed, self.tip.copy()

    def at(self, t: float) -> None:
        self.tip = self.start + np.array([-self.speed * t, 0.0, 0.0])  # deeper: the beam is world -x


def test_each_slice_images_the_needle_where_it_is_at_that_slices_time():
    """A needle across the slices, moving along the beam: in the swept volume its depth changes slice by slice
    as it moved during the sweep (the plant held between the caller's steps)."""
    period = 1 / 30
    p = probe(seed=2, period_s=period)
    needle = _MovingNeedle(speed=0.01)  # 10 mm/s: 5 mm over a 0.5 s sweep
    volumes = []
    for n in range(1, 40):
        t = n * period
        needle.at(t)
        volumes += p.sweep(t, needle)
    vol = volumes[1]  # the first full sweep after the start (captured at 0.5 s)
    T = 1 / ProbeSettings().volume_rate_hz
    assert vol.capture_s == pytest.approx(T, abs=1e-12)
    assert vol.arrival_s == pytest.approx(1.5 * T + ProbeSettings().latency_s, abs=1e-9)
    np.testing.assert_allclose(np.diff(vol.slice_times_s), T / vol.data.shape[0], rtol=1e-9)
    rows = []
    for k in range(10, 71, 10):  # slices across the needle
        held = max(period, round(vol.slice_times_s[k] / period) * period)  # the step that imaged this slice
        expected_depth = ProbeSettings().position_m[0] - (needle.start[0] - needle.speed * held)
        col = amplitude(vol.data[k, 110, :])  # the lateral line through the needle (z = 50 mm)
        depth = ProbeSettings().depth_range_m[0] + 5e-4 * np.argmax(col)
        rows.append((depth, expected_depth))
    d, e = np.array(rows).T
    np.testing.assert_allclose(d, e, atol=5e-4)  # within a voxel, the reverberations below it
    assert d[-1] - d[0] == pytest.approx(e[-1] - e[0], abs=5e-4)  # and the distortion is there (3.6 mm)
    assert e[-1] - e[0] > 3e-3


def test_sweep_refuses_time_going_back():
    p = probe()
    n = StraightNeedle(NEEDLE_TIP)
    p.sweep(0.1, n)
    with pytest.raises(ParameterError, match="t_s"):
        p.sweep(0.1, n)
