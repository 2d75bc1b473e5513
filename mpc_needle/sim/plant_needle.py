"""The plant's needle in tissue that is not the model's: a displacement field, relaxing and stiffening springs.

:class:`PlantNeedle` is the needle-tissue model with three of the plant effects of
:mod:`mpc_needle.sim.plant_settings` built in (the estimator's :class:`~mpc_needle.model.needle_model.NeedleModel`
has none of them):

* **Non-rigid motion.** The rest frame is carried into the world by the affine map of a
  :class:`~mpc_needle.sim.tissue_field.TissueField` (:meth:`PlantNeedle.move_tissue`), not by a translation: the
  rest cut path, its slopes, the entry point and the surface plane all move with it.
* **Viscoelastic relaxation.** Every frozen cut-path node carries a creep q (rest frame): a standard linear
  solid, q̇ = (f·(x − P)⊥ − q)/τ, with x the needle's point at the node's depth, P the node, ⊥ the part normal
  to the path, τ the time constant and f the relaxed fraction (:meth:`PlantNeedle.relax`, an exact step for x
  held over the step).  The needle is pulled toward P + q: once relaxed, by (1 − f) of its deflection.
* **Stiffening springs.** K(d) = K_T (1 + (d/d₀)²), d the needle's distance from its rest target at each
  regular quadrature station normal to the path, by fixed-point iteration: each update solves
  ``iterations`` times, each solve with the stiffnesses of the shape before, starting from the last update's.
  The open stations (the piece being cut, where the needle lies on its path) keep K_T.

The mechanics run in the compiled kernel (:mod:`mpc_needle.model.codegen.kernel`) where the functions have one,
as the estimator's model's do: the placement, the creep of the rest path, the per-station stiffnesses and their
fixed-point iterations are in C, and one update is one call.  The Python implementation here is the reference
(``mechanics="python"``), tested against the kernel, and what runs with CasADi's VM.  The creep's own step
(:meth:`PlantNeedle.relax`, every 0.1 s of a trial) stays in Python.
"""

from __future__ import annotations

import math

import numpy as np

from ..model.codegen import kernel as K
from ..model.needle_model import NeedleModel, ShapeState

__all__ = ["PlantNeedle"]


class PlantNeedle(NeedleModel):
    """A :class:`~mpc_needle.model.needle_model.NeedleModel` in a deforming, relaxing, stiffening tissue.

    Parameters
    ----------
    *args, **kwargs
        As for :class:`~mpc_needle.model.needle_model.NeedleModel` (``mechanics="python"`` runs the reference
        mechanics of this module instead of the kernel).
    cut_offset_m : float, optional
        The bevel's cutting offset, m (default: the needle's OD/2).
    stiffening_d0_m : float
        d₀ of the stiffening springs, m (0: linear).
    iterations : int
        Solves per update of the stiffening springs.
    relaxation_time_s, relaxed_fraction : float
        τ (s) and f of the viscoelastic springs (0: elastic).
    """

    def __init__(self, *args, cut_offset_m: float | None = None, stiffening_d0_m: float = 0.0,
                 iterations: int = 3, relaxation_time_s: float = 0.0, relaxed_fraction: float = 0.0,
                 **kwargs) -> None:
        self.d0 = float(stiffening_d0_m)
        self.iterations = int(iterations) if self.d0 > 0 else 1
        self.tau = float(relaxation_time_s)
        self.fraction = float(relaxed_fraction)
        self._plant: np.ndarray | None = None  # the state the kernel shares (kernel.PLANT), made by reset()
        self._creep = np.zeros((256, 3))  # creep per cut-path node (rest frame), as many rows as the path holds
        super().__init__(*args, **kwargs)
        if cut_offset_m is not None:
            self._offset_local = float(cut_offset_m) * self._bevel
            self._z[self._sl["cut_offset"]] = self._offset_local
            i = K.CONSTANTS.index("offset_local_x")
            self._constants[i:i + 3] = self._offset_local
            self.reset()

    # -------------------------------------------------------------- the field
    def move_tissue(self, M: np.ndarray, b: np.ndarray) -> None:
        """Place the rest frame in the world by x' = M x + b (see :class:`~mpc_needle.sim.tissue_field.TissueField`).

        Parameters
        ----------
        M : array_like, shape (3, 3)
            Linear part (invertible).
        b : array_like, shape (3,)
            Translation, m.
        """
        self._M[:] = np.asarray(M, float)
        self._b[:] = np.asarray(b, float)
        self._Minv[:] = np.linalg.inv(self._M)
        self._place_surface()
        self.tissue_offset = self._b + (self._M - np.eye(3)) @ self.surface_point  # the entry point's displacement

    def _place_surface(self) -> None:
        """The surface plane where the placement carries it (world point, unit normal), kept for the kernel."""
        o = self._po
        self._plant[o["surface"]:o["surface"] + 3] = self._to_world(self.surface_point)
        normal = self._Minv.T @ self.surface_normal
        self._plant[o["normal"]:o["normal"] + 3] = normal / np.linalg.norm(normal)

    def rest_point(self, world_m: np.ndarray) -> np.ndarray:
        """The rest-frame point (m) that the tissue has carried to ``world_m`` (m)."""
        return self._to_rest(np.asarray(world_m, float))

    def _to_world(self, rest_m: np.ndarray) -> np.ndarray:
        return rest_m @ self._M.T + self._b

    def _to_rest(self, world_m: np.ndarray) -> np.ndarray:
        return (world_m - self._b) @ self._Minv.T

    def _tangents_to_world(self, rest: np.ndarray) -> np.ndarray:
        return rest @ self._M.T

    def _surface_plane(self) -> tuple[np.ndarray, np.ndarray]:
        o = self._po
        return self._plant[o["surface"]:o["surface"] + 3].copy(), self._plant[o["normal"]:o["normal"] + 3].copy()

    def _fill(self, p: np.ndarray, R: np.ndarray, L_free: float, l_open: float) -> None:
        super()._fill(p, R, L_free, l_open)
        self._s_regular[:] = self._stations.s_regular.ravel()
        point, normal = self._surface_plane()
        self._z[self._sl["surface_point"]] = point
        self._z[self._sl["surface_normal"]] = normal

    def _rest_nodes(self) -> np.ndarray:
        return self.cut_path.points + self._creep_at_nodes()

    def reset(self, position: np.ndarray | None = None, rotation: np.ndarray | None = None):
        """As :meth:`NeedleModel.reset`, forgetting the creep and the springs' stiffening too."""
        if self._plant is None:  # the first reset (the layout is known from here): at rest, x_world = x_rest
            self._po = o = K.plant_offsets()
            self._plant = np.zeros(K.plant_buffer_size(self.layout))
            self._M = self._plant[o["m"]:o["m"] + 9].reshape(3, 3)
            self._Minv = self._plant[o["minv"]:o["minv"] + 9].reshape(3, 3)
            self._b = self._plant[o["b"]:o["b"] + 3]
            self._M[:] = np.eye(3)
            self._Minv[:] = np.eye(3)
            n = self.layout.n_regular
            self._factors = self._plant[o["factors"]:o["factors"] + n]
            self._s_regular = self._plant[o["factors"] + n:o["factors"] + 2 * n]
            self._plant[[o["d0"], o["iterations"], o["tau"], o["fraction"]]] = (self.d0, self.iterations, self.tau,
                                                                                 self.fraction)
            self._place_surface()
        self._creep[:] = 0.0
        self._plant[self._po["has_factors"]] = 0.0
        return super().reset(position, rotation)

    @property
    def regular_stations_m(self) -> np.ndarray:
        """Arc lengths s (m, from the base) of the regular quadrature stations of the last solve, where the
        springs' stiffnesses (``stiffness_regular`` of the inputs) apply; shape (n_regular,)."""
        return self._s_regular.copy()

    def _kernel_plant(self) -> tuple[int | None, int | None]:
        self._creep_rows(self.cut_path.capacity)
        return self._plant.ctypes.data, self._creep.ctypes.data

    def _creep_rows(self, rows: int) -> None:
        """Room for the creep of ``rows`` nodes (new nodes creep from zero)."""
        if len(self._creep) < rows:
            grown = np.zeros((max(rows, 2 * len(self._creep)), 3))
            grown[:len(self._creep)] = self._creep
            self._creep = grown
            self._kbound = None  # the kernel holds the old rows: bind again before its next call

    def points_for_offsets(self, s_m: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
        """Not for the plant: its tissue moves by an affine field (:meth:`move_tissue`), not by translations."""
        raise NotImplementedError("PlantNeedle: the tissue moves by move_tissue(M, b), not by translations")

    def rollout_poses(self, poses: np.ndarray, offsets_m: np.ndarray | None = None):
        """Not for the plant (see :meth:`points_for_offsets`)."""
        raise NotImplementedError("PlantNeedle: the tissue moves by move_tissue(M, b), not by translations")

    # -------------------------------------------------------------- creep
    def _last_node(self) -> tuple[float, np.ndarray]:
        l_open, node = self.cut_path.last()
        q = self._creep_at_nodes()
        return l_open, node + q[-1] if len(q) else node

    def _creep_at_nodes(self) -> np.ndarray:
        k = self.cut_path.count
        self._creep_rows(k)
        return self._creep[:k]

    def _rest_path(self, l_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts, tans = self.cut_path.sample(l_m)
        if self.tau <= 0 or self.cut_path.count < 2:
            return pts, tans
        q = self._creep_at_nodes()
        ls = self.cut_path.l
        j = np.clip(np.searchsorted(ls, l_m, side="right") - 1, 0, len(ls) - 2)
        slope = (q[j + 1] - q[j]) / (ls[j + 1] - ls[j])[:, None]
        t = np.clip(l_m - ls[j], 0.0, (ls[j + 1] - ls[j]))[:, None]
        return pts + q[j] + slope * t, tans + slope * ((l_m >= ls[0]) & (l_m <= ls[-1]))[:, None]

    def relax(self, dt_s: float) -> None:
        """Let the rest path creep toward the needle for ``dt_s`` seconds (see the module notes)."""
        if self.tau <= 0 or dt_s <= 0 or self.cut_path.count < 2:
            return
        cp = self.cut_path
        q = self._creep_at_nodes()
        l_free = self.state.free_length_m
        s = np.clip(l_free + cp.l, 0.0, self.needle.length_m)
        x = self._to_rest(self.points(s))
        d = _normal_part(x - cp.points, _unit_rows(cp.sample(cp.l)[1]))
        q += (1.0 - math.exp(-dt_s / self.tau)) * (self.fraction * d - q)

    # -------------------------------------------------------------- stiffening
    def _evaluate(self) -> ShapeState:
        if self.d0 <= 0:
            return super()._evaluate()
        sl = self._sl
        k_lin = self._z[sl["stiffness_regular"]].copy()
        has = self._po["has_factors"]
        if self._plant[has]:
            self._z[sl["stiffness_regular"]] = k_lin * self._factors
        state = super()._evaluate()
        s = np.clip(self._s_regular, 0.0, self.needle.length_m)
        target = self._z[sl["cut_points"]].reshape(-1, 3)
        tan = _unit_rows(self._z[sl["cut_tangents"]].reshape(-1, 3))
        for _ in range(self.iterations - 1):
            d = _normal_part(self.basis.evaluate(state.control, s, self.needle.length_m) - target, tan)
            self._factors[:] = 1.0 + np.sum(d * d, axis=1) / self.d0 ** 2
            self._plant[has] = 1.0
            self._z[sl["stiffness_regular"]] = k_lin * self._factors
            state = super()._evaluate()
        return state


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """The rows of ``v`` (k, 3) scaled to unit length (zero rows stay zero)."""
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def _normal_part(d: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """The parts of the vectors ``d`` (k, 3) normal to the unit (or zero) vectors ``unit`` (k, 3)."""
    return d - np.sum(d * unit, axis=1, keepdims=True) * unit
