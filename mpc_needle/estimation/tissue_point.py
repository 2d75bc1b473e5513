"""A point of the tissue (a lesion, a vessel) measured in the images, averaged in the estimated tissue frame.

A target that moves with the organ, or an obstacle in it, is detected in each image frame with the tracker's
noise (σ_n per coordinate, 0.25 mm for the paper's tracker).  The point is fixed in the tissue, so its
detections agree once the tissue's motion is taken out: :class:`TissuePointTrack` keeps each detection
minus the UKF's tissue translation at its capture, averages those captured within ``window_s`` seconds of the
newest capture, and puts the average back with the translation estimated now.  The noise of the result falls as
1/√n with the n frames in the window; what the UKF's translation gets wrong over the window (its drift: in a
plant that is not the model it also absorbs the model's error) and the tissue's non-rigid motion are not taken
out, which is why the window is bounded.  Only the detections and the estimate are used: nothing a real
tracker could not know.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..errors import ParameterError, check_range

__all__ = ["TissuePointTrack", "MAX_WINDOW_S"]

#: Longest window, s: ten minutes, longer than any insertion.
MAX_WINDOW_S = 600.0


class TissuePointTrack:
    """Detections of one tissue point, averaged in the estimated tissue frame (see the module notes).

    Parameters
    ----------
    window_s : float
        Captures within this many seconds of the newest capture are averaged, s (0: the newest alone).  The
        window is counted from the newest capture, not from now: through a gap in the frames the last
        detections stay in use.
    """

    def __init__(self, window_s: float) -> None:
        check_range("tissue_point_window_s", window_s, 0.0, MAX_WINDOW_S, "tissue point", unit="s")
        self.window_s = float(window_s)
        self._samples: deque[tuple[float, np.ndarray]] = deque()  # (capture s, detection minus translation, m)

    def __len__(self) -> int:
        return len(self._samples)

    def add(self, capture_s: float, detected_m: np.ndarray, translation_m: np.ndarray) -> None:
        """Keep a detection (m, world) captured at ``capture_s`` (s), with the tissue translation estimated for
        that instant (m, world).  Captures must come in increasing order; samples older than the window go."""
        if self._samples and not capture_s > self._samples[-1][0]:
            raise ValueError(f"capture times must increase: {capture_s} after {self._samples[-1][0]}")
        detected, translation = np.asarray(detected_m, float), np.asarray(translation_m, float)
        for name, v in (("detected_m", detected), ("translation_m", translation)):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ParameterError(name, v.tolist(), "3 finite numbers (m)", "tissue point")
        rest = detected - translation
        self._samples.append((float(capture_s), rest))
        oldest = capture_s - self.window_s - 1e-9
        while self._samples[0][0] < oldest:
            self._samples.popleft()

    def estimate(self, translation_m: np.ndarray) -> np.ndarray | None:
        """The point now (m, world): the window's mean detection in the tissue frame plus the translation
        estimated now (m, world); None before the first detection."""
        if not self._samples:
            return None
        rest = np.mean([r for _, r in self._samples], axis=0)
        out = rest + np.asarray(translation_m, float)
        if not np.all(np.isfinite(out)):
            raise FloatingPointError("the tissue point's estimate is not finite")
        return out
