"""An insertion recomputed with the dense KKT solve of eq. 8 (``reference_kkt.solve_kkt``) and a cut path kept here.

Used by ``test_insertion_mechanics.py`` as an independent reference for the bevel's deflection.  It runs in a
child process (``python -m tests.model.reference_insertion NAME STEPS OUT.npy``) with single-threaded BLAS: its
100 dense 270 x 270 solves take 1 s on one thread, but up to 20 s with OpenBLAS's threads on a loaded machine.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from mpc_needle import NeedleModel, load_needle, load_tissue
from mpc_needle.model.codegen.quadrature import NUMPY, gauss_legendre, stations
from mpc_needle.model.reference_kkt import solve_kkt

ROOT = Path(__file__).resolve().parents[2]


def flexural_rigidity(needle) -> float:
    """E I with I = π (OD⁴ − ID⁴) / 64 of the tube, computed here from the needle file (N m²)."""
    return needle.youngs_modulus_pa * math.pi * (needle.outer_diameter_m ** 4 - needle.inner_diameter_m ** 4) / 64.0


def dense_kkt_insertion(model: NeedleModel, steps: int) -> np.ndarray:
    """Tips of a straight insertion of ``model``'s needle in its (uniform) tissue, 1 mm per step, m, shape (steps, 3).

    Independent of :class:`NeedleModel` except for the packed input layout: the bending stiffness and the bevel
    offset (OD/2 toward +y, the base frame being the world frame) come from the needle file, and the cut path
    follows the paper's rule written out again: the base goes straight down +z, the tip 1 mm deeper at each
    step; the first node is where the tip enters (on the surface, offset by the bevel); the open piece runs from
    the last node to the tip's own cutting point (solved as a fixed point by ``solve_kkt``) and is frozen into a
    node at each millimetre.
    """
    needle, layout = model.needle, model.layout
    L, K = needle.length_m, float(model.tissue.stiffnesses[0])
    sl = layout.inputs
    delta = np.array([0.0, 0.5 * needle.outer_diameter_m if needle.tip == "bevel" else 0.0, 0.0])
    z = np.zeros(layout.input_size)
    z[sl["length"]], z[sl["bending_stiffness"]] = L, flexural_rigidity(needle)
    z[sl["cut_offset"]], z[sl["surface_normal"]], z[sl["base_rotation"]] = delta, [0.0, 0.0, 1.0], np.eye(3).ravel()
    z[sl["stiffness_regular"]], z[sl["stiffness_open"]] = K, K
    rules = gauss_legendre(layout.regular_points), gauss_legendre(layout.open_points)
    node_l, node_p, tips = [0.0], [delta.copy()], []  # the entry point: origin + bevel offset
    for k in range(1, steps + 1):
        depth = k * 1e-3
        L_free = L - depth
        z[sl["base_position"]] = [0.0, 0.0, -L_free]
        z[sl["open_start"]], z[sl["open_node"]] = node_l[-1], node_p[-1]
        st = stations(L, L_free, node_l[-1], layout.segments, layout.open_segments, *rules, NUMPY)
        l_reg = st.s_regular.ravel() - L_free
        lj, pj = np.array(node_l), np.array(node_p)
        if len(lj) == 1:
            cut = np.broadcast_to(pj[0], (len(l_reg), 3))
        else:  # the polyline, extended linearly beyond its last node (stations of the open piece's segment)
            j = np.clip(np.searchsorted(lj, l_reg, side="right") - 1, 0, len(lj) - 2)
            cut = pj[j] + ((pj[j + 1] - pj[j]) / (lj[j + 1] - lj[j])[:, None]) * (l_reg - lj[j])[:, None]
        z[sl["cut_points"]] = np.asarray(cut).ravel()
        tip = solve_kkt(layout, z).tip
        node_l.append(depth)
        node_p.append(tip + delta)
        tips.append(tip)
    return np.array(tips)


def _model(name: str) -> NeedleModel:
    return NeedleModel(load_needle(name), load_tissue("gelatin-phantom"), backend="vm")


def reference_tips(name: str, steps: int) -> np.ndarray:
    """:func:`dense_kkt_insertion` of a shipped needle in the gelatin phantom, computed in a child process with
    single-threaded BLAS (same interpreter, same environment otherwise, so the same package)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tips.npy"
        subprocess.run([sys.executable, "-m", "tests.model.reference_insertion", name, str(steps), str(out)],
                       cwd=ROOT, env=env, check=True, timeout=600)
        return np.load(out)


if __name__ == "__main__":
    np.save(sys.argv[3], dense_kkt_insertion(_model(sys.argv[1]), int(sys.argv[2])))
