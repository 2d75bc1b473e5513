"""A needle inserted for the estimator tests, with the arc lengths of its tracked points, and noisy frames of them."""

import numpy as np

from mpc_needle import run_steps

SIGMA = 2.5e-4


def inserted_model(make_chiba, depth="0.06"):
    model = make_chiba()
    run_steps(model, f"insert:{depth}")
    L = model.needle.length_m
    arcs = L - 5e-3 * np.arange(int(model.state.inserted_length_m / 5e-3) + 1)
    return model, arcs


def noisy_frame(model, arcs, offset, rng):
    pts = model.points_at(arcs, tissue_offset=np.asarray(offset, float))
    return pts + rng.normal(0.0, SIGMA, pts.shape)
