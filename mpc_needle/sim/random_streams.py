"""The named random streams of the simulations: one registry, one seed.

Every random draw of a simulation comes from a stream named here, seeded by
the run's seed and the stream's own salt (``numpy.random.default_rng([seed,
salt])``).  The streams are independent, so switching one source of
randomness on or off (faults, say) never changes what another draws: the
phantom and the camera noise of a seed are the same with or without faults.

The salts are part of the reproducibility contract: changing one changes
every seeded result that uses its stream.
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError, check_seed

#: Stream name -> salt.
STREAMS: dict[str, int] = {
    "phantom": 0xFA7,            # the phantom's K_T and its motion profile
    "tracking-camera": 0xCA3,    # image noise of the tracking experiment
    "targeting-camera": 0x7A5,   # image noise of closed-loop targeting runs
    "soak-camera": 0x50A,        # image noise of soak runs
    "faults": 0xFA17,            # injected tracking faults
    "renderer": 0x1E6,           # rendered images: gel texture, illumination, the sensor-noise bank
    "renderer-frames": 0x1E7,    # rendered images: which noise frame and shift each image takes
    "calibration": 0xCA1,        # the lab calibration: chessboard poses and their images
    "plant-motion": 0x9D1,       # plant effects: the non-rigid motion's gradient, rotations and axial motion
    "plant-viscoelastic": 0x9D2,  # plant effects: relaxation time and fraction
    "plant-nonlinear": 0x9D3,    # plant effects: d0 of the stiffening springs
    "plant-layers": 0x9D4,       # plant effects: layer count, boundaries and stiffnesses
    "plant-errors": 0x9D5,       # plant effects: needle parameter and registration errors
    "odometry": 0x0D0,           # odometry noise on the reported base pose
    "target-camera": 0x7A6,      # the measured position of a target that moves with the tissue
    "obstacle-camera": 0x7A7,    # the measured centre of an obstacle in the tissue
    "ultrasound-scene": 0x05C,   # ultrasound: the tissue's scatterers and the distractors
    "ultrasound-noise": 0x05D,   # ultrasound: the receiver noise of every slice
    "ultrasound-detect": 0x05E,  # ultrasound: the needle detector's RANSAC samples
}


def stream(name: str, seed: int) -> np.random.Generator:
    """The random generator of stream ``name`` for a run seeded with ``seed``.

    Parameters
    ----------
    name : str
        One of :data:`STREAMS`.
    seed : int
        The run's seed, an integer in [0, 2^63).

    Returns
    -------
    numpy.random.Generator
    """
    if name not in STREAMS:
        raise ParameterError("stream", name, " | ".join(STREAMS))
    check_seed(seed, f"random stream {name!r}")
    return np.random.default_rng([int(seed), STREAMS[name]])
