"""The needle-tissue model: state, insertion mechanics and calls into generated code.

A :class:`NeedleModel` holds the rest cut path and the last solved needle
shape.  :meth:`NeedleModel.update` takes a new base pose (from robot
odometry), grows the cut path where the tip advances, and solves the shape;
:meth:`NeedleModel.tip_jacobian` returns the exact 6×6 tip Jacobian at the
current state.

Insertion mechanics
-------------------
* L_free / L_ins: see :mod:`mpc_needle.model.geometry`.
* Cut path: nodes (l, P) in the tissue frame.  While the tip advances beyond
  the last node, the piece from the last frozen node to the tip's cutting
  point is solved for together with the needle (see
  :mod:`mpc_needle.model.codegen.symbolic_model`); whenever that piece reaches the cut-path
  segment length h_T a node is frozen on it, so frozen segments are h_T long.
  An update that does not advance the tip (lateral motion, rotation,
  withdrawal) first freezes the current end, so the already-cut path never
  changes afterwards.  Updates are subdivided so that the tip advances at
  most h_T per solve.
* Cutting point: the tip position plus the bevel offset (OD/2 toward the
  bevel side, in the base frame: the bevel turns with the base, no lag);
  zero for a symmetric tip.
* Tissue motion: :attr:`NeedleModel.tissue_offset` translates the whole rest
  cut path and the surface (paper Section II-B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from .codegen import kernel as K
from .codegen.build import ModelFunctions, load_functions
from .codegen.layout import ShapeLayout
from .codegen.quadrature import NUMPY, gauss_legendre, stations
from .codegen.spline_basis import SplineBasis, spline_basis
from .cut_path import CutPath
from .geometry import (
    ROTATION_TOL,
    axis_distance_to_surface,
    check_pose,
    frame_with_z,
    interpolate_poses,
    norm3,
    rotate,
    screw_poses,
)
from .params import Discretisation, NeedleParams, TissueParams

#: Advance (m) below which the tip is considered not to cut.
ADVANCE_TOL = 1e-12

_BEVEL_DIRECTIONS = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}


class ShapeState:
    """Solved needle shape after an update (read-only; SI units).

    Attributes
    ----------
    control : ndarray, shape (N, 3)
        B-spline control points, m.
    tip : ndarray, shape (3,)
        Tip position, m.
    tip_direction : ndarray, shape (3,)
        Unit tangent at the tip.
    free_length_m, inserted_length_m : float
        L_free and L_ins, m.
    cut_point : ndarray, shape (3,)
        Where the tip cuts (tip + bevel offset), m.

    Notes
    -----
    It holds one read-only copy of the solve's packed output and reads its
    fields out of it on access, so that a model update makes one copy and no
    more (an update takes a few microseconds).
    """

    __slots__ = ("_values", "_slices")

    def __init__(self, values: np.ndarray, slices: dict[str, slice]) -> None:
        values.flags.writeable = False
        self._values, self._slices = values, slices

    @property
    def control(self) -> np.ndarray:
        return self._values[self._slices["control"]].reshape(-1, 3)

    @property
    def tip(self) -> np.ndarray:
        return self._values[self._slices["tip"]]

    @property
    def tip_direction(self) -> np.ndarray:
        return self._values[self._slices["tip_direction"]]

    @property
    def free_length_m(self) -> float:
        return float(self._values[self._slices["free_length"].start])

    @property
    def inserted_length_m(self) -> float:
        return float(self._values[self._slices["inserted_length"].start])

    @property
    def cut_point(self) -> np.ndarray:
        return self._values[self._slices["cut_point"]]

    def __repr__(self) -> str:
        return (f"ShapeState(tip={self.tip.tolist()}, free_length_m={self.free_length_m}, "
                f"inserted_length_m={self.inserted_length_m})")


@dataclass(frozen=True)
class ModelSnapshot:
    """Everything :meth:`NeedleModel.restore` needs to return to an earlier state (see :meth:`NeedleModel.snapshot`)."""

    cut_path: CutPath
    pending: tuple[float, np.ndarray] | None
    anchor_l: float
    end_corrected: bool
    position: np.ndarray
    rotation: np.ndarray
    state: ShapeState
    tissue_offset: np.ndarray
    filled_offset: np.ndarray
    inputs: np.ndarray
    outputs: np.ndarray


def bevel_vector(direction: str | np.ndarray) -> np.ndarray:
    """Unit bevel direction in the base frame from ``"+x"``, ``"-y"``, ... or a vector ⟂ the shaft."""
    if isinstance(direction, str):
        if direction not in _BEVEL_DIRECTIONS:
            raise ParameterError("bevel_dir", direction, " ".join(_BEVEL_DIRECTIONS))
        return np.array(_BEVEL_DIRECTIONS[direction])
    v = np.asarray(direction, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or abs(v[2]) > 1e-9 or np.linalg.norm(v) < 1e-9:
        raise ParameterError("bevel_dir", direction, "a non-zero vector perpendicular to the base z axis")
    return v / np.linalg.norm(v)


class NeedleModel:
    """Needle in tissue: Rayleigh-Ritz spline model (Chevrie, Krupa & Babel 2016, Section II-A).

    Parameters
    ----------
    needle : NeedleParams
    tissue : TissueParams
    discretisation : Discretisation
    bevel_direction : str or array_like
        Side of the shaft where the sharp tip lies, in the base frame, at the
        start ("+x", "-x", "+y", "-y" or a vector ⟂ base z).  Default "+y".
    surface_point, surface_normal : array_like
        Tissue surface plane (m) and its unit normal pointing into the tissue.
    backend : {"auto", "compiled", "vm"}
        How the generated functions are evaluated (see :mod:`mpc_needle.model.codegen.build`).
    functions : ModelFunctions, optional
        Pre-loaded functions for this discretisation (shared between models).
    mechanics : {"auto", "kernel", "python"}
        Where :meth:`update` runs its mechanics: in the compiled kernel
        (:mod:`mpc_needle.model.codegen.kernel`; "auto" uses it when the
        functions are compiled) or in Python (the reference; what runs with
        CasADi's VM).  The results are the same.
    layer_splits : int
        Split the tissue quadrature at the tissue's first ``layer_splits`` layer boundaries, so that no Gauss
        rule straddles a jump in K_T (0: no splits, the default; a layout with splits has its own generated
        code and kernel).

    Notes
    -----
    The initial state has the needle straight along the surface normal with
    its tip on the surface point.

    Examples
    --------
    Insert the paper's needle 5 cm into the phantom: the bevel (toward +y) bends it by about 2.7 mm.

    >>> import mpc_needle as mn
    >>> model = mn.NeedleModel(mn.load_needle("chiba-22g"), mn.load_tissue("gelatin-phantom"))
    >>> p, R = model.initial_pose()              # tip on the surface z = 0, shaft along +z
    >>> state = model.update(p + 0.05 * R[:, 2], R)
    >>> print(f"tip depth {1e3 * state.tip[2]:.1f} mm, deflection {1e3 * state.tip[1]:.1f} mm")
    tip depth 50.0 mm, deflection 2.7 mm
    >>> model.tip_jacobian().shape               # base screw (v, w) -> tip screw (v, w)
    (6, 6)
    """

    def __init__(self, needle: NeedleParams, tissue: TissueParams, discretisation: Discretisation | None = None,
                 *, bevel_direction: str | np.ndarray = "+y", surface_point=(0.0, 0.0, 0.0),
                 surface_normal=(0.0, 0.0, 1.0), backend: str = "auto",
                 functions: ModelFunctions | None = None, mechanics: str = "auto", layer_splits: int = 0) -> None:
        self.needle = needle
        self.tissue = tissue
        self.discretisation = discretisation or Discretisation()
        L = needle.length_m
        n = self.discretisation.segment_count(L)
        h = L / n
        h_t = self.discretisation.cut_segment_length_m
        if not h / 50 <= h_t <= h:
            raise ParameterError("cut_segment_length_m", h_t,
                                 f"between h/50 = {h / 50:.3g} m and the needle segment length h = {h:.3g} m")
        self.layout = ShapeLayout.for_needle(n, self.discretisation.order, L, h_t, layer_splits)
        if functions is not None and functions.layout != self.layout:
            raise ValueError("functions were built for another discretisation")
        self.functions = functions or load_functions(self.layout, backend)
        self.basis: SplineBasis = spline_basis(n, self.discretisation.order)
        self._h = h
        self._open_from = (n - self.layout.open_segments) * h  # arc length where the open rules start
        self._rules = (gauss_legendre(self.layout.regular_points), gauss_legendre(self.layout.open_points))
        self._bounds = (np.arange(n) * h, np.arange(1, n + 1) * h)  # segment ends in s, m
        sp = np.asarray(surface_point, float)
        sn = np.asarray(surface_normal, float)
        if sp.shape != (3,) or not np.all(np.isfinite(sp)):
            raise ParameterError("surface_point", surface_point, "3 finite numbers (m)")
        if sn.shape != (3,) or not np.all(np.isfinite(sn)) or np.linalg.norm(sn) < 1e-12:
            raise ParameterError("surface_normal", surface_normal, "a non-zero finite 3-vector")
        self.surface_point = sp
        self.surface_normal = sn / np.linalg.norm(sn)
        self._bevel = bevel_vector(bevel_direction)
        self._offset_local = needle.cut_offset_m * self._bevel

        lay = self.layout
        self._sl = lay.inputs
        self._osl = lay.outputs
        self._z = np.zeros(lay.input_size)
        self._out = np.zeros(lay.output_size)
        self._jac = np.zeros(36)
        self._scratch_z, self._scratch_out = np.zeros(lay.input_size), np.zeros(lay.output_size)
        self._z[self._sl["length"]] = L
        self._z[self._sl["bending_stiffness"]] = needle.bending_stiffness_nm2
        self._z[self._sl["cut_offset"]] = self._offset_local
        self._z[self._sl["surface_normal"]] = self.surface_normal
        self._calls = self.functions.bind(self._z, self._out, self._jac)
        self._layer_bounds = tissue.boundaries_m
        self._layer_k = tissue.stiffnesses
        # the quadrature splits at the first layer_splits boundaries (the others, if any, are not split; unused
        # splits lie beyond the needle)
        self._splits = None
        self._stations = None  # the quadrature stations of the last fill (Stations)
        if layer_splits:
            b = np.full(layer_splits, 2.0 * L + 1.0)
            b[:min(layer_splits, len(self._layer_bounds))] = self._layer_bounds[:layer_splits]
            self._splits = b
            self._z[self._sl["layer_boundaries"]] = b
        self._uniform_k = float(self._layer_k[0]) if len(self._layer_k) == 1 else None
        # the state the compiled kernel shares (see mpc_needle.model.codegen.kernel): the base pose, the
        # scalars (pending cut end, anchor, tissue offsets, node count) and the constants
        self._pose = np.zeros(12)
        self._position, self._rotation = self._pose[:3], self._pose[3:].reshape(3, 3)
        self._new_pose = np.zeros(12)  # the pose handed to the kernel
        self._kernel_pose = K.ctypes.c_void_p(self._new_pose.ctypes.data)
        self._scalars = np.zeros(len(K.SCALARS))
        s = {name: i for i, name in enumerate(K.SCALARS)}
        self._tissue_offset = self._scalars[s["offset_x"]:s["offset_x"] + 3]
        self._filled_offset = self._scalars[s["filled_x"]:s["filled_x"] + 3]  # offset the cut inputs were filled with
        self._counter = self._scalars[s["cut_count"]:s["cut_count"] + 1]
        self._constants = np.array([L, h_t, self._open_from, *self._offset_local, *self.surface_point,
                                    *self.surface_normal, math.nan if self._uniform_k is None else self._uniform_k,
                                    len(self._layer_k), ROTATION_TOL, ADVANCE_TOL, 0.0])
        self._layer_bounds_c = np.array(self._layer_bounds, dtype=float) if len(self._layer_bounds) else np.zeros(1)
        self._layer_k_c = np.array(self._layer_k, dtype=float)
        if mechanics not in ("auto", "kernel", "python"):
            raise ParameterError("mechanics", mechanics, "auto | kernel | python")
        if mechanics == "kernel" and self.functions.kernel is None:
            raise ParameterError("mechanics", mechanics, "auto or python: these functions have no compiled kernel "
                                 f"({self.functions.report.backend})")
        # None with CasADi's VM (or by request): the Python mechanics below run instead
        self._kernel = None if mechanics == "python" else self.functions.kernel
        self._kstruct, self._kbound = None, None
        self.tissue_offset = np.zeros(3)
        self.reset()

    # ------------------------------------------------------------------ state
    def initial_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Base pose with the needle straight along the surface normal, tip on the surface point."""
        R = frame_with_z(self.surface_normal)
        return self.surface_point - self.needle.length_m * self.surface_normal, R

    def reset(self, position: np.ndarray | None = None, rotation: np.ndarray | None = None) -> ShapeState:
        """Forget the cut path and start again from :meth:`initial_pose`.

        If a pose is given, the base then moves there as in :meth:`update`
        (an inserted pose is reached by inserting along the way, cutting a path).
        """
        self.cut_path = CutPath(max(64, int(2 * self.needle.length_m / self.discretisation.cut_segment_length_m)),
                                counter=self._counter)
        self._pending = None
        self._anchor_l = 0.0  # l of the node placed by the last measured-tip correction, m
        self._end_corrected = False  # the pending end was moved by correct_cut_end since the last solve
        p0, R0 = self.initial_pose()
        self._set_pose(p0, R0)
        self._state = self._solve(p0, R0, self.free_length(p0, R0))
        if position is None and rotation is None:
            return self._state
        return self.update(p0 if position is None else position, R0 if rotation is None else rotation)

    # the scalar state, kept in the buffer the compiled kernel shares
    @property
    def _pending(self) -> tuple[float, np.ndarray] | None:
        """The open end of the cut path (l, P in the tissue frame), not yet a node, or None."""
        s = self._scalars
        return (float(s[1]), s[2:5].copy()) if s[0] != 0.0 else None

    @_pending.setter
    def _pending(self, value: tuple[float, np.ndarray] | None) -> None:
        s = self._scalars
        if value is None:
            s[0] = 0.0
        else:
            s[0], s[1], s[2:5] = 1.0, value[0], value[1]

    @property
    def _anchor_l(self) -> float:
        return float(self._scalars[5])

    @_anchor_l.setter
    def _anchor_l(self, value: float) -> None:
        self._scalars[5] = value

    @property
    def _end_corrected(self) -> bool:
        return bool(self._scalars[6])

    @_end_corrected.setter
    def _end_corrected(self, value: bool) -> None:
        self._scalars[6] = 1.0 if value else 0.0

    def _set_pose(self, p: np.ndarray, R: np.ndarray) -> None:
        self._pose[:3] = p
        self._pose[3:] = np.reshape(R, 9)

    @property
    def position(self) -> np.ndarray:
        """Current base position, m."""
        return self._position.copy()

    @property
    def rotation(self) -> np.ndarray:
        """Current base rotation (third column: shaft direction)."""
        return self._rotation.copy()

    @property
    def state(self) -> ShapeState:
        """The last solved shape."""
        return self._state

    @property
    def tissue_offset(self) -> np.ndarray:
        """Translation of the rest cut path and the surface from where they were cut, m (world)."""
        return self._tissue_offset.copy()

    @tissue_offset.setter
    def tissue_offset(self, value) -> None:
        v = np.asarray(value, float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ParameterError("tissue_offset", value, "3 finite numbers (m)")
        self._tissue_offset[:] = v
        self._z[self._sl["surface_point"]] = self.surface_point + v

    # ----------------------------------------------------------------- update
    def free_length(self, position: np.ndarray, rotation: np.ndarray) -> float:
        """L_free (m) for a base pose, clamped to [0, L]; raises if the base is inside the tissue."""
        point, normal = self._surface_plane()
        lam = axis_distance_to_surface(position, rotation[:, 2], point, normal)
        if lam < -1e-12:
            raise ParameterError("base_position", position.tolist(),
                                 f"outside the tissue (base {-lam:.4g} m below the surface)")
        return min(max(lam, 0.0), self.needle.length_m)

    def update(self, position: np.ndarray, rotation: np.ndarray) -> ShapeState:
        """Move the base to a new pose and solve the needle shape.

        Parameters
        ----------
        position : array_like, shape (3,)
            Base position p_b, m (world frame).
        rotation : array_like, shape (3, 3)
            Base rotation R_b; its third column is the shaft direction d_b.

        Returns
        -------
        ShapeState
        """
        if self._kernel is not None:
            p, R = np.asarray(position, dtype=float), np.asarray(rotation, dtype=float)
            if p.shape == (3,) and R.shape == (3, 3):
                new = self._new_pose
                new[:3] = p
                new[3:] = R.reshape(9)
                rc = self._kernel_update()
                if rc == K.OK:
                    self._state = self._state_from_out()
                    return self._state
                if rc != K.E_ROTATION:  # nothing was changed: the Python checks raise the precise error
                    self._raise(rc, position, rotation)
        return self._update_python(position, rotation)

    def _update_python(self, position: np.ndarray, rotation: np.ndarray) -> ShapeState:
        """:meth:`update` in Python: the reference of the compiled kernel, and what runs with CasADi's VM."""
        p, R = check_pose(position, rotation)
        L = self.needle.length_m
        L_free = self.free_length(p, R)
        advance = L - L_free - self._state.inserted_length_m
        h_t = self.discretisation.cut_segment_length_m
        if advance > h_t:
            steps = int(math.ceil(advance / h_t - 1e-9))
            poses = interpolate_poses(self._position.copy(), self._rotation.copy(), p, R, steps)
            for pi, Ri in poses[:-1]:
                self._set_pose(pi, Ri)
                self._solve(pi, Ri, self.free_length(pi, Ri))
        self._set_pose(p, R)
        return self._solve(p, R, L_free)

    # ------------------------------------------------------------- the kernel
    def _bind_kernel(self) -> None:
        """Point the kernel's struct at this model's buffers (again after the cut path reallocated them)."""
        cp = self.cut_path
        cut_l, cut_p, cut_slope = cp.buffers
        self._constants[-1] = cp.capacity
        bufs = (self._z, self._out, self._jac, self._pose, self._scalars, self._constants, cut_l, cut_p, cut_slope,
                self._layer_bounds_c, self._layer_k_c, self._kernel.w, self._kernel.iw)
        self._kstruct = K.KernelModel(*(b.ctypes.data for b in bufs), *self._kernel_plant())
        self._kref = K.ctypes.byref(self._kstruct)
        self._kbound = (id(cp), cp.generation)

    def _kernel_plant(self) -> tuple[int | None, int | None]:
        """The kernel's plant and creep pointers: none for this model (a plant needle overrides it)."""
        return None, None

    def _kernel_update(self) -> int:
        return self._kernel_call(self._kernel.update, self._kernel_pose)

    def _kernel_call(self, fun, *args) -> int:
        """A kernel call on this model's buffers (rebinding them first if the cut path reallocated its own)."""
        cp = self.cut_path
        if self._kbound != (id(cp), cp.generation):
            self._bind_kernel()
        rc = fun(self._kref, *args)
        if rc == K.E_CAPACITY:  # nothing was changed: make room and try again
            cp.reserve(2 * cp.capacity + int(self.needle.length_m / self.discretisation.cut_segment_length_m))
            self._bind_kernel()
            rc = fun(self._kref, *args)
        return rc

    def _raise(self, rc: int, position, rotation) -> None:
        """Raise the error of a failed kernel call, as the Python implementation words it."""
        if rc in (K.E_POSE, K.E_SURFACE, K.E_BELOW):
            p, R = check_pose(position, rotation)
            self.free_length(p, R)  # raises for E_SURFACE / E_BELOW
        if rc == K.E_OPEN:
            raise RuntimeError("open cut piece is longer than the open rule covers; updates should be subdivided")
        if rc == K.E_NONFINITE:
            raise FloatingPointError("shape solve returned non-finite values")
        if rc == K.E_JACOBIAN:
            raise FloatingPointError("tip Jacobian has non-finite values")
        raise RuntimeError(f"the model kernel failed (code {rc})")

    def _state_from_out(self) -> ShapeState:
        return ShapeState(self._out.copy(), self._osl)  # one copy; the state reads its fields from it

    def _stiffness(self, l_m: np.ndarray) -> np.ndarray | float:
        if self._uniform_k is not None:
            return self._uniform_k
        return self._layer_k[np.searchsorted(self._layer_bounds, l_m, side="right")]

    # The tissue's placement in the Python mechanics.  Here the rest frame is translated by the tissue offset; a
    # plant with another tissue motion (mpc_needle.sim.plant_needle) overrides these four.
    def _to_world(self, rest_m: np.ndarray) -> np.ndarray:
        """Rest-frame points (..., 3) in the world, m."""
        return rest_m + self._tissue_offset

    def _to_rest(self, world_m: np.ndarray) -> np.ndarray:
        """World points (..., 3) in the rest frame, m."""
        return world_m - self._tissue_offset

    def _tangents_to_world(self, rest: np.ndarray) -> np.ndarray:
        """Derivatives d c_T / d l (..., 3) of the rest path, carried into the world."""
        return rest

    def _surface_plane(self) -> tuple[np.ndarray, np.ndarray]:
        """A point of the tissue surface (m) and its unit normal, in the world."""
        return self.surface_point + self._tissue_offset, self.surface_normal

    def _rest_path(self, l_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rest cut path and its slope at tissue coordinates ``l_m`` (rest frame)."""
        return self.cut_path.sample(l_m)

    def _rest_nodes(self) -> np.ndarray:
        """The frozen cut-path nodes (k, 3) in the rest frame, m."""
        return self.cut_path.points

    def _last_node(self) -> tuple[float, np.ndarray]:
        """The last frozen cut-path node (l, rest-frame point), where the open piece starts."""
        return self.cut_path.last()

    def rest_path_world(self, l_m: np.ndarray) -> np.ndarray:
        """The rest cut path at tissue coordinates ``l_m`` (m) in the world, shape (k, 3), m: what the tissue
        springs pull the needle toward."""
        return self._to_world(self._rest_path(np.asarray(l_m, float))[0])

    def _solve(self, p: np.ndarray, R: np.ndarray, L_free: float) -> ShapeState:
        """Solve at a pose, growing the cut path (see the module notes)."""
        L_ins = self.needle.length_m - L_free
        cp = self.cut_path
        if cp.count == 0 and L_ins > ADVANCE_TOL:
            cp.append(0.0, self._to_rest(p + L_free * R[:, 2] + rotate(R, self._offset_local)))
        l_end = self._pending[0] if self._pending is not None else (cp.length if cp.count else math.inf)
        advancing = cp.count > 0 and L_ins > l_end + ADVANCE_TOL
        if not advancing and self._pending is not None:
            cp.append(*self._pending)
            self._pending = None
        if advancing:
            l_open, node = self._last_node()
            if L_free + l_open < self._open_from - 1e-12:
                raise RuntimeError(f"open cut piece of {L_ins - l_open:.4g} m is longer than the open rule covers; "
                                   "updates should be subdivided")
            self._z[self._sl["open_node"]] = self._to_world(node)
        else:
            l_open = self.needle.length_m + 1.0
            self._z[self._sl["open_node"]] = 0.0
        self._z[self._sl["open_start"]] = l_open
        self._fill(p, R, L_free, l_open)
        self._end_corrected = False
        state = self._evaluate()
        if advancing:
            self._grow(l_open, self._last_node()[1].copy(), L_ins, self._to_rest(state.cut_point))
        self._state = state
        return state

    def _fill(self, p: np.ndarray, R: np.ndarray, L_free: float, l_open: float) -> None:
        """Write the pose and the pose-dependent samples of the cut path into the input vector."""
        z, sl = self._z, self._sl
        z[sl["base_position"]] = p
        z[sl["base_rotation"]] = R.ravel()
        st = stations(self.needle.length_m, L_free, l_open, self.layout.segments, self.layout.open_segments,
                      self._rules[0], self._rules[1], NUMPY, self._bounds, self._splits)
        l_reg = st.s_regular.ravel() - L_free
        if self.cut_path.count:
            pts, tans = self._rest_path(l_reg)
        else:  # nothing cut yet: the path is the entry point (rest frame), not the world origin
            entry = self._to_rest(p + L_free * R[:, 2] + rotate(R, self._offset_local))
            pts, tans = np.broadcast_to(entry, (len(l_reg), 3)), np.zeros((len(l_reg), 3))
        z[sl["cut_points"]] = self._to_world(pts).ravel()
        self._filled_offset[:] = self._tissue_offset
        z[sl["cut_tangents"]] = self._tangents_to_world(tans).ravel()
        z[sl["stiffness_regular"]] = self._stiffness(l_reg)
        z[sl["stiffness_open"]] = self._stiffness(st.s_open.ravel() - L_free)
        self._stations = st

    def _evaluate(self) -> ShapeState:
        self._calls.shape()
        if not math.isfinite(self._out.sum()):
            raise FloatingPointError("shape solve returned non-finite values")
        return self._state_from_out()

    def peek(self, position: np.ndarray | None = None, rotation: np.ndarray | None = None,
             tissue_offset: np.ndarray | None = None) -> ShapeState:
        """Shape at another base pose and/or tissue translation, without changing the model.

        The cut path and the open piece (if the tip is cutting) are those of
        the current state, as in :meth:`tip_jacobian`, so central differences
        of ``peek`` converge to the Jacobian.  Defaults: the current pose and
        translation.
        """
        p, R = check_pose(self._position if position is None else position,
                          self._rotation if rotation is None else rotation)
        saved_z, saved_out = self._z.copy(), self._out.copy()
        saved_off, saved_filled = self._tissue_offset.copy(), self._filled_offset.copy()
        try:
            if tissue_offset is not None:
                self.tissue_offset = tissue_offset
            if self._kernel is not None:
                new = self._new_pose
                new[:3] = p
                new[3:] = R.reshape(9)
                rc = self._kernel_call(self._kernel.peek, self._kernel_pose)
                if rc == K.OK:
                    return self._state_from_out()
                if rc == K.E_NONFINITE:
                    raise FloatingPointError("shape solve returned non-finite values")
                # E_SURFACE / E_BELOW, returned before anything changed: the Python below raises the error
            self._z[self._sl["open_node"]] += self._tissue_offset - self._filled_offset
            self._fill(p, R, self.free_length(p, R), float(self._z[self._sl["open_start"]][0]))
            return self._evaluate()
        finally:
            self._z[:] = saved_z
            self._out[:] = saved_out
            self._tissue_offset[:], self._filled_offset[:] = saved_off, saved_filled

    def refresh(self) -> ShapeState:
        """Solve again at the current pose after :attr:`tissue_offset` or the cut-path end changed.

        Nothing is cut.  After :meth:`correct_cut_end` the needle is solved
        against the corrected path up to the tip (as in a pause of the
        insertion); otherwise the open piece of the last solve, if any, is
        kept and translated with the tissue.
        """
        if self._kernel is not None:
            rc = self._kernel_call(self._kernel.refresh)
            if rc != K.OK:
                self._raise(rc, self._position.copy(), self._rotation.copy())
            self._state = self._state_from_out()
            return self._state
        sl, L = self._sl, self.needle.length_m
        p, R = self._position, self._rotation
        cp = self.cut_path
        count = cp.count
        if self._pending is not None and not self._end_corrected:
            self._z[sl["open_node"]] += self._tissue_offset - self._filled_offset
        else:
            if self._pending is not None:  # solve against the corrected end without freezing it
                cp.append(*self._pending)
            self._z[sl["open_start"]] = L + 1.0
            self._z[sl["open_node"]] = 0.0
        try:
            self._fill(p, R, self.free_length(p, R), float(self._z[sl["open_start"]][0]))
        finally:
            cp.truncate(count)
        self._state = self._evaluate()
        return self._state

    def correct_cut_end(self, tip_m: np.ndarray) -> bool:
        """Move the end of the cut path to a measured tip position (paper Section III-B, case 3).

        The new end is the measured tip plus the bevel offset at the current
        pose.  It becomes a cut node (once it is at least h_T beyond the
        previous corrected node; until then it is the path's open end), and
        the path cut since that node, which the model extended from its own
        tip, is replaced by the straight segment between the two measured
        ends.  So the cut path follows the measured
        tip trajectory, piecewise linearly between images, whatever the
        imaging rate.  The shape is not re-solved: call :meth:`refresh` (or
        the next :meth:`update`).

        Parameters
        ----------
        tip_m : array_like, shape (3,)
            Measured tip position, m (world).

        Returns
        -------
        bool
            False (and nothing changes) when the tip is not at the end of the
            cut path: not yet in the tissue, or withdrawn.
        """
        t = np.asarray(tip_m, float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ParameterError("tip_m", tip_m, "3 finite numbers (m)")
        cp = self.cut_path
        L_ins = self._state.inserted_length_m
        if self._pending is not None:
            l_end = self._pending[0]
        elif cp.count:
            l_end = cp.length
        else:
            return False
        if L_ins <= ADVANCE_TOL or L_ins < l_end - ADVANCE_TOL or l_end <= ADVANCE_TOL:
            return False
        point = t + self._rotation @ self._offset_local - self._tissue_offset
        h_t = self.discretisation.cut_segment_length_m
        anchor = self._anchor_l
        if self._pending is None:  # a node sits at the tip
            cp.replace_last(l_end, point)
        elif cp.length > anchor + ADVANCE_TOL and l_end - cp.length < h_t:
            cp.replace_last(l_end, point)  # the model's last node moves forward to the measured end
        elif l_end - cp.length >= h_t:
            cp.append(l_end, point)
        else:  # too close to the previous corrected node: keep the correction as the open end
            self._pending = (l_end, point)
            self._end_corrected = True
            return True
        cp.straighten(anchor)
        self._pending = None
        self._anchor_l = l_end
        self._end_corrected = True
        return True

    def snapshot(self) -> ModelSnapshot:
        """Save the model's state (cut path, pose, shape, tissue offset) for :meth:`restore`."""
        return ModelSnapshot(self.cut_path.copy(), self._pending, self._anchor_l, self._end_corrected,
                             self._position.copy(), self._rotation.copy(), self._state,
                             self._tissue_offset.copy(), self._filled_offset.copy(), self._z.copy(),
                             self._out.copy())

    def restore(self, snap: ModelSnapshot) -> None:
        """Return to a state saved by :meth:`snapshot` (e.g. after a look-ahead prediction)."""
        self.cut_path.assign(snap.cut_path)
        self._pending = snap.pending
        self._anchor_l, self._end_corrected = snap.anchor_l, snap.end_corrected
        self._set_pose(snap.position, snap.rotation)
        self._state = snap.state
        self._tissue_offset[:] = snap.tissue_offset
        self._filled_offset[:] = snap.filled_offset
        self._z[:] = snap.inputs
        self._out[:] = snap.outputs

    def points_for_offsets(self, s_m: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
        """Needle points at arc lengths ``s_m`` for each of several tissue translations.

        The measurement function of the tissue-motion estimator for all its
        sigma points at once: one solve per translation, at the current base
        pose and with the current open piece, as in :meth:`peek`.  The model
        does not change.

        Parameters
        ----------
        s_m : array_like, shape (k,)
            Arc lengths from the base, m.
        offsets_m : array_like, shape (m, 3)
            Tissue translations, m (world).

        Returns
        -------
        ndarray, shape (m, k, 3)
        """
        s = np.atleast_1d(np.asarray(s_m, float))
        offs = np.asarray(offsets_m, float).reshape(-1, 3)
        if not np.all(np.isfinite(offs)):
            raise ParameterError("offsets_m", "non-finite", "finite tissue translations (m)")
        out = np.empty((len(offs), len(s), 3))
        n = self.surface_normal
        lateral = np.abs((offs - self._filled_offset) @ n) < 1e-15
        B = self.basis.matrix(s, self.needle.length_m)
        if lateral.all() and self._kernel is not None:  # all the solves in one call
            offs = np.ascontiguousarray(offs)
            controls = np.empty((len(offs), self.layout.size, 3))
            rc = self._kernel_call(self._kernel.controls, offs.ctypes.data, len(offs), controls.ctypes.data,
                                   self._scratch_z.ctypes.data, self._scratch_out.ctypes.data)
            if rc != K.OK:
                raise FloatingPointError("shape solve returned non-finite values")
            for i in range(len(offs)):
                out[i] = B @ controls[i]
            return out
        if not lateral.all():  # a translation along the normal changes L_free: solve each in full
            for i, off in enumerate(offs):
                out[i] = B @ self.peek(tissue_offset=off).control
            return out
        sl, z = self._sl, self._z
        saved_z, saved_out = z.copy(), self._out.copy()
        cut0 = saved_z[sl["cut_points"]].reshape(-1, 3) - self._filled_offset
        node0 = saved_z[sl["open_node"]] - self._filled_offset
        control = self._out[self._osl["control"]].reshape(-1, 3)  # view into the output buffer
        try:
            for i, off in enumerate(offs):
                z[sl["cut_points"]] = (cut0 + off).ravel()
                z[sl["open_node"]] = node0 + off
                z[sl["surface_point"]] = self.surface_point + off
                self._calls.shape()
                out[i] = B @ control
        finally:
            z[:] = saved_z
            self._out[:] = saved_out
        if not np.all(np.isfinite(out)):
            raise FloatingPointError("shape solve returned non-finite values")
        return out

    def points_at(self, s_m: np.ndarray, tissue_offset: np.ndarray | None = None) -> np.ndarray:
        """Needle points (m) at arc lengths ``s_m`` for the current base pose and a tissue translation.

        This is the measurement function of the tissue-motion estimator: one
        solve with the rest cut path translated by ``tissue_offset`` (m).
        """
        state = self._state if tissue_offset is None else self.peek(tissue_offset=tissue_offset)
        return self.basis.evaluate(state.control, np.atleast_1d(s_m), self.needle.length_m)

    @property
    def inputs(self) -> np.ndarray:
        """Copy of the packed input vector of the last solve (:class:`~mpc_needle.model.codegen.layout.ShapeLayout`)."""
        return self._z.copy()

    def _grow(self, l_open: float, node: np.ndarray, l_tip: float, cut: np.ndarray) -> None:
        """Freeze nodes every h_T along the open piece (node at l_open → cut at l_tip)."""
        h_t = self.discretisation.cut_segment_length_m
        cp = self.cut_path
        while l_tip - cp.length >= h_t - ADVANCE_TOL:
            l_new = cp.length + h_t
            frac = (l_new - l_open) / (l_tip - l_open)
            cp.append(l_new, node + frac * (cut - node))
        self._pending = (l_tip, cut) if l_tip - cp.length > ADVANCE_TOL else None

    # ---------------------------------------------------------------- outputs
    def tip_jacobian(self) -> np.ndarray:
        """Exact 6×6 tip Jacobian at the current state.

        Rows: tip linear velocity (m/s) and tip angular velocity (rad/s);
        columns: base velocity screw (v, ω) in the world frame, ω about the
        base point.  The angular part is d_t × ḋ_t plus the base roll rate
        about its shaft, carried to the tip about d_t (no torsion).  It
        includes the effect of the cut made while inserting.
        """
        if self._kernel is not None:
            if self._kernel_call(self._kernel.tip_jacobian) != K.OK:
                raise FloatingPointError("tip Jacobian has non-finite values")
            return self._jac.reshape(6, 6).copy()
        self._calls.tip_jacobian()
        if not math.isfinite(self._jac.sum()):
            raise FloatingPointError("tip Jacobian has non-finite values")
        return self._jac.reshape(6, 6).copy()

    def rollout(self, plan: np.ndarray, dt_s: float | np.ndarray, offsets_m: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Drive the model along a plan of base screws and return the tip, its direction and its Jacobian
        at every step; the model is left as it was.

        Parameters
        ----------
        plan : array_like, shape (N, 6) or (6 N,)
            Base velocity screws (v, ω) held for ``dt_s`` each, m/s and rad/s (world frame, ω about the base).
        dt_s : float or array_like, shape (N,)
            Duration of each step (one for all, or one per step), s.
        offsets_m : array_like, shape (N, 3), optional
            The tissue translation after each step, m (None: unchanged).

        Returns
        -------
        tips, directions : ndarray, shape (N + 1, 3)
            Tip positions (m) and unit tip directions at steps 0 .. N.
        jacobians : ndarray, shape (N, 6, 6)
            :meth:`tip_jacobian` at steps 0 .. N - 1.

        Notes
        -----
        The pose after step k is p + v dt and exp([ω dt]×) R; each step is an :meth:`update` (it cuts).
        With the compiled kernel the updates and Jacobians are one call (:meth:`rollout_poses`).
        """
        u = np.asarray(plan, dtype=float).reshape(-1, 6)
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (len(u),))
        return self.rollout_poses(screw_poses(self.position, self.rotation, u, dt), offsets_m)

    def rollout_poses(self, poses: np.ndarray, offsets_m: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`rollout` through given base poses: row k is the position (m) and the row-major rotation
        after step k, shape (N, 12); the model is left as it was.  Returns as :meth:`rollout`."""
        poses = np.ascontiguousarray(poses, dtype=float)
        N = len(poses)
        offs = None if offsets_m is None else np.ascontiguousarray(offsets_m, dtype=float).reshape(N, 3)
        tips, dirs, jacs = np.empty((N + 1, 3)), np.empty((N + 1, 3)), np.empty((N, 6, 6))
        snap = self.snapshot()
        try:
            rc = K.E_ROTATION
            if self._kernel is not None:
                rc = self._kernel_call(self._kernel.rollout, poses.ctypes.data, N,
                                       None if offs is None else offs.ctypes.data, tips.ctypes.data,
                                       dirs.ctypes.data, jacs.ctypes.data)
                if rc not in (K.OK, K.E_ROTATION):
                    self._raise(rc, self._position.copy(), self._rotation.copy())
            if rc == K.E_ROTATION:  # the Python reference (a subdivided step with a rotation, or no kernel)
                self.restore(snap)
                for k in range(N + 1):
                    tips[k], dirs[k] = self.state.tip, self.state.tip_direction
                    if k == N:
                        break
                    jacs[k] = self.tip_jacobian()
                    if offs is not None:
                        self.tissue_offset = offs[k]
                    self.update(poses[k, :3], poses[k, 3:].reshape(3, 3))
        finally:
            self.restore(snap)
        for d in dirs:  # one norm per row, as np.linalg.norm of a vector computes it
            d /= norm3(d)
        return tips, dirs, jacs

    def points(self, s_m: np.ndarray) -> np.ndarray:
        """Needle points at arc lengths ``s_m`` from the base (m), shape (k, 3)."""
        return self.basis.evaluate(self._state.control, np.atleast_1d(s_m), self.needle.length_m)

    def polynomial_coefficients(self) -> np.ndarray:
        """Paper eq. 2 coefficients M_i, shape (n, 3, r + 1), in powers of (s - s_i) in metres."""
        b, h = self.basis, self._h
        C = self._state.control
        out = np.empty((b.segments, 3, b.order + 1))
        scale = h ** -np.arange(b.order + 1)
        for i in range(b.segments):
            out[i] = (b.local[i] @ C[b.start[i]: b.start[i] + b.order + 1]).T * scale
        return out

    def cut_path_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest cut path (l, P) in the world frame (the tissue's placement applied), including the open end."""
        l, P = self.cut_path.l.copy(), self._rest_nodes()
        if self._pending is not None:
            l = np.r_[l, self._pending[0]]
            P = np.vstack([P, self._pending[1]])
        return l, self._to_world(P)
