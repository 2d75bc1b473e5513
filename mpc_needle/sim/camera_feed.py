"""The sensing chain of a simulation: cameras filming the plant, injected faults, latency.

Every period the cameras film the plant (:class:`~mpc_needle.sim.tracker.StereoTracker`);
the faults of :class:`~mpc_needle.sim.faults.TrackingFaults` corrupt what is
sent; the images sent at the imaging rate reach the estimator after their
latency, through a :class:`~mpc_needle.sim.frames.FrameQueue`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .faults import FaultInjector, TrackingFaults
from .frames import Frame, FrameQueue
from .random_streams import stream
from .tracker import StereoTracker

__all__ = ["CameraFeed", "FeedStep"]


@dataclass(frozen=True)
class FeedStep:
    """What one :meth:`CameraFeed.step` produced.

    Attributes
    ----------
    clean : Frame
        The cameras' measurement of this period, without faults (the reference the errors are taken against).
    sent : Frame or None
        The frame as sent to the estimator (faults injected), if this period is an image.
    arrived : tuple of Frame
        The frames that reached the estimator in this period (latency delays them; they may be older).
    """

    clean: Frame
    sent: Frame | None
    arrived: tuple[Frame, ...]


class CameraFeed:
    """The sensing chain: cameras filming the plant, faults, latency.

    Parameters
    ----------
    tracker : StereoTracker
        The cameras and the point tracker.
    camera_stream : str
        Name of the image-noise stream (:mod:`mpc_needle.sim.random_streams`).
    seed : int
        The run's seed (camera noise and faults).
    faults : TrackingFaults, optional
        Faults injected into the sent frames (none by default).
    needle_length_m : float
        L, m (false detections beyond the tip).
    surface_point_m, surface_normal : array_like, shape (3,)
        The tissue surface at rest (false detections above it).
    processing_s : float
        Time from capture until the tracker's points are ready, s: 0 for the point tracker; one camera period
        for the image pipeline, which processes a frame while the next is exposed (its measured processing time,
        reported by the pipeline, must stay below that).
    """

    def __init__(self, tracker: StereoTracker, camera_stream: str, seed: int, faults: TrackingFaults | None = None,
                 *, needle_length_m: float, surface_point_m: np.ndarray, surface_normal: np.ndarray,
                 processing_s: float = 0.0) -> None:
        self.tracker = tracker
        self.processing_s = float(processing_s)
        self.rng = stream(camera_stream, seed)
        faults = faults or TrackingFaults()
        self.injector = FaultInjector(faults, seed, needle_length_m, surface_point_m, surface_normal) \
            if faults.active else None
        self.queue = FrameQueue()

    def step(self, t_s: float, phantom, image: bool = True, prediction=None) -> FeedStep:
        """Film ``phantom`` at time ``t_s`` (s); send the frame if ``image``; return what arrived by then.

        The cameras draw their noise every period, image or not, so that the
        measurement of a seed does not depend on the imaging rate.  Faults are
        applied to every captured frame (a dropout is a time window, whatever
        is sent), and only images enter the queue.  ``prediction`` (the
        predicted needle points and covariances) guides an image tracker's
        search; the point tracker ignores it.
        """
        clean, sent = self.capture(t_s, phantom, image, prediction)
        return FeedStep(clean, sent, self.arrivals(t_s))

    def capture(self, t_s: float, phantom, image: bool = True, prediction=None) -> tuple[Frame, Frame | None]:
        """Film and send (as :meth:`step`) without handing out arrivals: (the clean frame, the sent one)."""
        blind = self.injector is not None and self.injector.faults.in_dropout(t_s)
        if getattr(self.tracker, "films_images", False):
            # a dropout blinds the image pipeline itself (no images), so it must find the needle again after it
            pts, arcs = self.tracker.step(phantom, self.rng, prediction=prediction, blind=blind)
        else:
            pts, arcs = self.tracker.step(phantom, self.rng)
        clean = Frame(t_s, t_s + self.processing_s, pts, arcs)
        frame = clean
        if self.injector is not None:
            frame = self.injector.apply(t_s, pts, arcs)
            if self.processing_s:
                frame = Frame(frame.capture_s, frame.arrival_s + self.processing_s, frame.points_m,
                              frame.arc_lengths_m)
        sent = frame if image else None
        if sent is not None:
            self.queue.push(sent)
        return clean, sent

    def arrivals(self, t_s: float) -> tuple[Frame, ...]:
        """The sent frames that have reached the estimator by ``t_s`` (s), in arrival order."""
        return self.queue.step(t_s)
