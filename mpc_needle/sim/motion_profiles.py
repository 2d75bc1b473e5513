"""Lateral tissue-motion profiles for the simulated phantom (the plant).

Each profile is a seeded, sampled translation of the whole phantom in the
world x-y plane, unknown to the estimator's process model:

* ``manual``: smooth hand-like moves of 2-6 mm in random directions
  (minimum-jerk, 0.8-3 s each, staying within ``max_offset_m`` of the
  start) separated by still periods of 1-4 s, like the paper's Fig. 3a;
* ``breathing``: Lujan's breathing model, offset = A_c (1 - cos⁴(π φ)) along a
  lateral direction, with period and amplitude drawn per cycle (cycle-to-cycle
  variation) around a frequency of 0.2-0.3 Hz and an amplitude of 2-4 mm;
* ``still``: no motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError, check_range

PROFILES = ("manual", "breathing", "still")
#: Sampling rate of the stored profiles, Hz (linear interpolation in between).
SAMPLE_RATE_HZ = 200.0


@dataclass(frozen=True)
class MotionProfile:
    """A sampled lateral translation of the phantom.

    Attributes
    ----------
    name : str
        Profile kind, one of :data:`PROFILES`.
    times_s : ndarray, shape (k,)
        Sample times, s.
    offsets_m : ndarray, shape (k, 3)
        Translation of the phantom at each sample, m (world; z is zero).
    parameters : dict
        The drawn parameters (for reports).
    """

    name: str
    times_s: np.ndarray
    offsets_m: np.ndarray
    parameters: dict

    def at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Translation (m) at time(s) ``t_s``; held constant outside the sampled span."""
        t = np.asarray(t_s, float)
        out = np.stack([np.interp(t, self.times_s, self.offsets_m[:, i]) for i in range(3)], axis=-1)
        return out

    @property
    def max_offset_m(self) -> float:
        """Largest distance from the start position, m."""
        return float(np.max(np.linalg.norm(self.offsets_m - self.offsets_m[0], axis=1)))


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def manual_profile(rng: np.random.Generator, duration_s: float, max_offset_m: float = 0.01,
                   active_until_s: float | None = None) -> MotionProfile:
    """Hand-like moves of the phantom between still periods.

    Parameters
    ----------
    rng : numpy.random.Generator
    duration_s : float
        Length of the profile, s.
    max_offset_m : float
        Waypoints stay within this distance of the start, m.
    active_until_s : float, optional
        No move starts after this time (default: the whole duration).

    Returns
    -------
    MotionProfile
    """
    _check_duration(duration_s)
    check_range("max_offset_m", max_offset_m, 2e-3, 0.05, "manual motion", unit="m (moves are 2-6 mm)")
    t = np.arange(0.0, duration_s + 0.5 / SAMPLE_RATE_HZ, 1.0 / SAMPLE_RATE_HZ)
    off = np.zeros((len(t), 3))
    end_active = duration_s if active_until_s is None else min(duration_s, active_until_s)
    clock = float(rng.uniform(1.0, 2.5))  # still at the start
    pos = np.zeros(2)
    moves = []
    while clock < end_active - 0.8:
        dur = min(float(rng.uniform(0.8, 3.0)), end_active - clock)
        for _ in range(50):  # a move of 2-6 mm that stays inside the disc
            ang = float(rng.uniform(0.0, 2 * math.pi))
            target = pos + float(rng.uniform(2e-3, 6e-3)) * np.array([math.cos(ang), math.sin(ang)])
            if np.linalg.norm(target) <= max_offset_m:
                break
        else:
            target = pos * 0.5
        moves.append((clock, dur, pos.copy(), target.copy()))
        pos = target
        clock += dur + float(rng.uniform(1.0, 4.0))
    for t0, dur, a, b in moves:
        tau = np.clip((t - t0) / dur, 0.0, 1.0)
        started = t >= t0
        off[started, :2] = a + _min_jerk(tau[started])[:, None] * (b - a)
    params = {"moves": len(moves), "max_offset_m": max_offset_m,
              "move_starts_s": [round(m[0], 4) for m in moves]}
    return MotionProfile("manual", t, off, params)


def breathing_profile(rng: np.random.Generator, duration_s: float,
                      amplitude_m: tuple[float, float] = (2e-3, 4e-3),
                      frequency_hz: tuple[float, float] = (0.2, 0.3)) -> MotionProfile:
    """Periodic breathing-like translation (Lujan model, n = 2) with cycle-to-cycle variation.

    The mean frequency is drawn in ``frequency_hz`` (default 0.2-0.3 Hz) and the
    mean peak-to-peak amplitude A_c in ``amplitude_m`` (default 2-4 mm); each cycle's period varies by 10 % and its
    amplitude by 15 %
    (standard deviations), and the direction of motion by 10°.  The phase
    at t = 0 is random and the translation is taken from the position at
    t = 0.

    Parameters
    ----------
    rng : numpy.random.Generator
    duration_s : float
        Length of the profile, s.
    amplitude_m : (float, float)
        Range of the mean peak-to-peak amplitude A_c, m.
    frequency_hz : (float, float)
        Range of the mean frequency, Hz.

    Returns
    -------
    MotionProfile
    """
    _check_duration(duration_s)
    t = np.arange(0.0, duration_s + 0.5 / SAMPLE_RATE_HZ, 1.0 / SAMPLE_RATE_HZ)
    f0 = float(rng.uniform(*frequency_hz))
    a0 = float(rng.uniform(*amplitude_m))
    heading = float(rng.uniform(0.0, 2 * math.pi))
    start = -float(rng.uniform(0.0, 1.0 / f0))  # random phase at t = 0
    off = np.zeros((len(t), 3))
    cycles = []
    c0 = start
    while c0 < duration_s:
        period = (1.0 / f0) * float(np.clip(1.0 + 0.1 * rng.standard_normal(), 0.7, 1.3))
        amp = a0 * float(np.clip(1.0 + 0.15 * rng.standard_normal(), 0.5, 1.5))
        ang = heading + math.radians(10.0) * float(rng.standard_normal())
        sel = (t >= c0) & (t < c0 + period)
        phase = (t[sel] - c0) / period
        mag = amp * (1.0 - np.cos(math.pi * phase) ** 4)
        off[sel, 0] = mag * math.cos(ang)
        off[sel, 1] = mag * math.sin(ang)
        cycles.append((round(period, 4), round(amp, 6)))
        c0 += period
    off -= off[0]  # a translation from where the phantom was when the needle entered
    params = {"frequency_hz": f0, "amplitude_m": a0, "heading_rad": heading, "cycles": cycles}
    return MotionProfile("breathing", t, off, params)


def still_profile(duration_s: float) -> MotionProfile:
    """No tissue motion."""
    _check_duration(duration_s)
    t = np.array([0.0, duration_s])
    return MotionProfile("still", t, np.zeros((2, 3)), {})


def make_profile(name: str, rng: np.random.Generator, duration_s: float, **kwargs) -> MotionProfile:
    """Profile ``name`` (one of :data:`PROFILES`) drawn from ``rng``.

    Parameters
    ----------
    name : {"manual", "breathing", "still"}
    rng : numpy.random.Generator
    duration_s : float
        Length of the profile, s.
    **kwargs
        Passed to :func:`manual_profile` (``max_offset_m``, ``active_until_s``) or :func:`breathing_profile`
        (``amplitude_m``, ``frequency_hz``).

    Returns
    -------
    MotionProfile
    """
    if name == "manual":
        return manual_profile(rng, duration_s, **kwargs)
    if name == "breathing":
        return breathing_profile(rng, duration_s, **kwargs)
    if name == "still":
        return still_profile(duration_s)
    raise ParameterError("motion", name, " | ".join(PROFILES))


def _check_duration(duration_s: float) -> None:
    check_range("duration_s", duration_s, 0.0, 86400.0, "motion profile", unit="s", low_open=True)
