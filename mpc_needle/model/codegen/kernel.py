"""The model's per-update mechanics as generated C, compiled beside the generated solve.

:meth:`NeedleModel.update <mpc_needle.model.needle_model.NeedleModel.update>`
does, per call, a little geometry (L_free, the entry point), the bookkeeping
of the cut path (the open piece, its pending end, the nodes frozen every h_T)
and the sampling of the rest cut path and of K_T at the quadrature stations,
then one solve.  In Python that bookkeeping costs about 15 times the solve.
:func:`kernel_source` writes the same mechanics as C for one layout (its
sizes, offsets and Gauss rules are compile-time constants), to be compiled
into the library of the generated functions, so that an update is one call
from Python into C, which calls the generated solve directly.

The C follows the Python implementation of
:class:`~mpc_needle.model.needle_model.NeedleModel` operation by operation (the
same floating-point operations in the same order), and is tested against it on
recorded pose sequences.  With a plant buffer (``plant``, ``creep``: :data:`PLANT`)
it runs the mechanics of :class:`~mpc_needle.sim.plant_needle.PlantNeedle` instead:
the affine placement of the rest frame, the creep of the rest path and the
stiffening springs' fixed-point solves (tested against that class's Python, to
a stated tolerance: numpy's small matrix products there may sum in another order).
The Python implementation stays the reference, and is what runs when no
compiler is available (CasADi's VM).

Entry points (all take a :class:`KernelModel` of pointers into the model's own
numpy buffers, see :data:`SCALARS` and :data:`CONSTANTS`):

* ``mpcn_update(model, pose)`` -- validate the pose, move the base there
  (subdividing a large advance with a fixed rotation), solve;
* ``mpcn_refresh(model)`` -- solve again at the present pose (no cut);
* ``mpcn_peek(model, pose)`` -- the shape at another base pose, nothing cut (the caller saves and restores
  the inputs and outputs);
* ``mpcn_controls(model, offsets, m, controls, ...)`` -- the solved control
  points for several tissue translations (the UKF's measurement function
  over all sigma points at once);
* ``mpcn_rollout(model, poses, steps, offsets, tips, dirs, jacs)`` -- the
  predictive controller's rollout through a sequence of base poses, with a
  tip Jacobian per step;
* ``mpcn_tip_jacobian(model)`` -- the generated Jacobian, checked finite.

Return codes: :data:`OK`, or one of the ``E_*`` codes (the Python side then
re-runs the reference implementation, which raises the precise error).
"""

from __future__ import annotations

import ctypes

import numpy as np

from .layout import ShapeLayout
from .quadrature import gauss_legendre
from .spline_basis import spline_basis

__all__ = ["kernel_source", "KernelModel", "SCALARS", "CONSTANTS", "PLANT", "plant_offsets", "plant_buffer_size",
           "OK", "E_POSE", "E_SURFACE", "E_BELOW",
           "E_OPEN", "E_NONFINITE", "E_CAPACITY", "E_ROTATION", "E_JACOBIAN"]

OK = 0
#: The pose is not finite or its rotation not orthonormal with det +1.
E_POSE = 1
#: The shaft does not point into the tissue.
E_SURFACE = 2
#: The base is below the tissue surface.
E_BELOW = 3
#: The open cut piece is longer than the open rule covers.
E_OPEN = 4
#: A solve returned non-finite values.
E_NONFINITE = 5
#: The cut path needs more nodes than its buffers hold.
E_CAPACITY = 6
#: A subdivided advance with a change of rotation (interpolated in Python).
E_ROTATION = 7
#: The tip Jacobian has non-finite values.
E_JACOBIAN = 8

#: Layout of the model's scalar state buffer (``NeedleModel._scalars``), index -> meaning.
SCALARS = ("pending", "pending_l", "pending_x", "pending_y", "pending_z", "anchor_l", "end_corrected",
           "offset_x", "offset_y", "offset_z", "filled_x", "filled_y", "filled_z", "cut_count")
#: Layout of the model's constants buffer (``NeedleModel._constants``).
CONSTANTS = ("length", "cut_segment", "open_from", "offset_local_x", "offset_local_y", "offset_local_z",
             "surface_x", "surface_y", "surface_z", "normal_x", "normal_y", "normal_z", "uniform_k", "n_layers",
             "rotation_tol", "advance_tol", "cut_capacity")


class KernelModel(ctypes.Structure):
    """Pointers to a model's buffers, as the kernel's ``mpcn_model`` struct."""

    _fields_ = [("z", ctypes.c_void_p), ("out", ctypes.c_void_p), ("jac", ctypes.c_void_p),
                ("pose", ctypes.c_void_p), ("scalars", ctypes.c_void_p), ("constants", ctypes.c_void_p),
                ("cut_l", ctypes.c_void_p), ("cut_p", ctypes.c_void_p), ("cut_slope", ctypes.c_void_p),
                ("layer_bounds", ctypes.c_void_p), ("layer_k", ctypes.c_void_p), ("w", ctypes.c_void_p),
                ("iw", ctypes.c_void_p), ("plant", ctypes.c_void_p), ("creep", ctypes.c_void_p)]


#: Layout of a plant needle's buffer (``PlantNeedle``'s, :mod:`mpc_needle.sim.plant_needle`; NULL for the
#: estimator's model): the affine placement x_world = M x_rest + b (M and its inverse row-major), the surface
#: plane in the world, the stiffening (d₀, solves per update, whether factors are held), the relaxation (τ, f),
#: then per regular station the stiffening factors and the arc lengths s of the last fill.
PLANT = (("m", 9), ("minv", 9), ("b", 3), ("surface", 3), ("normal", 3), ("d0", 1), ("iterations", 1),
         ("has_factors", 1), ("tau", 1), ("fraction", 1))


def plant_offsets() -> dict[str, int]:
    """Name -> first index in a plant buffer of the fields of :data:`PLANT` (``factors`` and ``s_regular``
    follow, one value per regular station each)."""
    out, i = {}, 0
    for name, size in PLANT:
        out[name] = i
        i += size
    out["factors"] = i
    return out


def plant_buffer_size(layout: ShapeLayout) -> int:
    """Length of a plant buffer for ``layout``: the fields of :data:`PLANT`, then two per regular station."""
    return plant_offsets()["factors"] + 2 * layout.n_regular


def _array(name: str, values: np.ndarray) -> str:
    body = ", ".join(repr(float(v)) for v in values)
    return f"static const casadi_real {name}[{len(values)}] = {{{body}}};"


def kernel_source(layout: ShapeLayout) -> str:
    """C source of the kernel for ``layout`` (appended to the generated ``model.c``)."""
    key = layout.key()
    zi, zo = layout.inputs, layout.outputs
    xr, _ = gauss_legendre(layout.regular_points)
    xo, _ = gauss_legendre(layout.open_points)
    basis = spline_basis(layout.segments, layout.order)
    po = plant_offsets()
    defines = {
        "NSEG": layout.segments, "NOPEN": layout.open_segments, "QREG": layout.regular_points,
        "QOPEN": layout.open_points, "NREG": layout.n_regular, "NOPENPTS": layout.n_open, "NCTRL": layout.size,
        "ORDER": layout.order, "ZSIZE": layout.input_size, "OSIZE": layout.output_size,
        "SPLITS": layout.layer_splits, "RSTAT": layout.regular_stations,
        **{f"P_{k.upper()}": v for k, v in po.items()}, "P_SREG": po["factors"] + layout.n_regular,
        **{f"Z_{k.upper()}": s.start for k, s in zi.items()}, **{f"O_{k.upper()}": s.start for k, s in zo.items()},
        **{f"S_{k.upper()}": i for i, k in enumerate(SCALARS)},
        **{f"K_{k.upper()}": i for i, k in enumerate(CONSTANTS)},
        "E_POSE": E_POSE, "E_SURFACE": E_SURFACE, "E_BELOW": E_BELOW, "E_OPEN": E_OPEN, "E_NONFINITE": E_NONFINITE,
        "E_CAPACITY": E_CAPACITY, "E_ROTATION": E_ROTATION, "E_JACOBIAN": E_JACOBIAN,
    }
    head = "\n".join(f"#define MPCN_{k} {v}" for k, v in defines.items())
    consts = "\n".join([_array("mpcn_xreg", xr), _array("mpcn_xopen", xo),
                        _array("mpcn_blocal", basis.local.ravel()),
                        f"static const int mpcn_bstart[{layout.segments}] = "
                        f"{{{', '.join(str(int(v)) for v in basis.start)}}};"])
    return _TEMPLATE.replace("@DEFINES@", head).replace("@CONSTS@", consts).replace("@KEY@", key)


_TEMPLATE = r"""
/* ------------------------------------------------------------------------------------------------
 * mpc_needle kernel: the model's update mechanics (generated by mpc_needle.model.codegen.kernel).
 * Every operation mirrors NeedleModel's Python implementation, in the same order.
 * ---------------------------------------------------------------------------------------------- */
#include <math.h>
#include <string.h>
@DEFINES@
@CONSTS@

typedef struct {
  casadi_real *z, *out, *jac, *pose, *sc, *k, *cut_l, *cut_p, *cut_slope, *layer_bounds, *layer_k, *w;
  casadi_int *iw;
  casadi_real *plant, *creep; /* a plant needle's placement, stiffening and creep (PlantNeedle); NULL otherwise */
} mpcn_model;

typedef int (*mpcn_generated)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);

/* a generated function of z into ``out`` (``size`` values), checked finite; 0 or the code ``err`` */
static int mpcn_eval(mpcn_model* m, mpcn_generated f, casadi_real* out, int size, int err) {
  const casadi_real* arg[1];
  casadi_real* res[1];
  arg[0] = m->z;
  res[0] = out;
  if (f(arg, res, m->iw, m->w, 0)) return err;
  casadi_real sum = 0.0;
  for (int i = 0; i < size; ++i) sum += out[i];
  return isfinite(sum) ? 0 : err;
}

static int mpcn_shape(mpcn_model* m) { return mpcn_eval(m, shape_@KEY@, m->out, MPCN_OSIZE, MPCN_E_NONFINITE); }

/* R (row-major) times v, as numpy's R @ v for a 3 x 3 matrix: one row at a time */
static void mpcn_rv(const casadi_real* R, const casadi_real* v, casadi_real* out) {
  for (int i = 0; i < 3; ++i) out[i] = R[3 * i] * v[0] + R[3 * i + 1] * v[1] + R[3 * i + 2] * v[2];
}

static casadi_real mpcn_dot(const casadi_real* a, const casadi_real* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* a rest-frame point in the world: x + offset, or the plant's M x + b */
static void mpcn_to_world(const mpcn_model* m, const casadi_real* x, casadi_real* out) {
  if (m->plant) {
    mpcn_rv(m->plant + MPCN_P_M, x, out);
    for (int i = 0; i < 3; ++i) out[i] += m->plant[MPCN_P_B + i];
  } else {
    for (int i = 0; i < 3; ++i) out[i] = x[i] + m->sc[MPCN_S_OFFSET_X + i];
  }
}

/* a world point in the rest frame: x - offset, or the plant's M^-1 (x - b) */
static void mpcn_to_rest(const mpcn_model* m, const casadi_real* x, casadi_real* out) {
  if (m->plant) {
    casadi_real d[3];
    for (int i = 0; i < 3; ++i) d[i] = x[i] - m->plant[MPCN_P_B + i];
    mpcn_rv(m->plant + MPCN_P_MINV, d, out);
  } else {
    for (int i = 0; i < 3; ++i) out[i] = x[i] - m->sc[MPCN_S_OFFSET_X + i];
  }
}

/* the last frozen node (rest frame), with the plant's creep */
static void mpcn_last_node(const mpcn_model* m, long count, casadi_real* out) {
  if (m->plant) for (int i = 0; i < 3; ++i) out[i] = m->cut_p[3 * (count - 1) + i] + m->creep[3 * (count - 1) + i];
  else for (int i = 0; i < 3; ++i) out[i] = m->cut_p[3 * (count - 1) + i];
}

/* the needle spline at arc length s (m) from the control points (NCTRL x 3): SplineBasis.evaluate */
static void mpcn_spline_point(const casadi_real* control, casadi_real s, casadi_real L, casadi_real* out) {
  casadi_real h = L / MPCN_NSEG;
  casadi_real x = fmin(fmax(s / h, 0.0), (casadi_real) MPCN_NSEG);
  int seg = (int) floor(x);
  if (seg > MPCN_NSEG - 1) seg = MPCN_NSEG - 1;
  casadi_real u = x - (casadi_real) seg;
  casadi_real mono[MPCN_ORDER + 1], w[MPCN_ORDER + 1];
  for (int p = 0; p <= MPCN_ORDER; ++p) mono[p] = p == 0 ? 1.0 : (p == 1 ? u : (p == 2 ? u * u : pow(u, p)));
  const casadi_real* local = mpcn_blocal + seg * (MPCN_ORDER + 1) * (MPCN_ORDER + 1);
  for (int j = 0; j <= MPCN_ORDER; ++j) {
    casadi_real acc = mono[0] * local[j];
    for (int p = 1; p <= MPCN_ORDER; ++p) acc += mono[p] * local[p * (MPCN_ORDER + 1) + j];
    w[j] = acc;
  }
  const casadi_real* c = control + 3 * mpcn_bstart[seg];
  for (int i = 0; i < 3; ++i) {
    casadi_real acc = w[0] * c[i];
    for (int j = 1; j <= MPCN_ORDER; ++j) acc += w[j] * c[3 * j + i];
    out[i] = acc;
  }
}

/* d minus its part along the unit (or zero) vector of v: PlantNeedle's _normal_part of _unit_rows */
static void mpcn_normal_part(const casadi_real* d, const casadi_real* v, casadi_real* out) {
  casadi_real n = sqrt(mpcn_dot(v, v)), u[3];
  n = fmax(n, 1e-12);
  for (int i = 0; i < 3; ++i) u[i] = v[i] / n;
  casadi_real a = mpcn_dot(d, u);
  for (int i = 0; i < 3; ++i) out[i] = d[i] - a * u[i];
}

/* L_free (clamped) of a pose; 0 or an error code */
static int mpcn_free_length(mpcn_model* m, const casadi_real* p, const casadi_real* R, casadi_real* lf) {
  const casadi_real* k = m->k;
  casadi_real d[3] = {R[2], R[5], R[8]};
  const casadi_real* normal = m->plant ? m->plant + MPCN_P_NORMAL : k + MPCN_K_NORMAL_X;
  casadi_real cosv = mpcn_dot(normal, d);
  if (!(cosv > 1e-3)) return MPCN_E_SURFACE;
  casadi_real q[3];
  if (m->plant) for (int i = 0; i < 3; ++i) q[i] = m->plant[MPCN_P_SURFACE + i] - p[i];
  else for (int i = 0; i < 3; ++i) q[i] = (k[MPCN_K_SURFACE_X + i] + m->sc[MPCN_S_OFFSET_X + i]) - p[i];
  casadi_real lam = mpcn_dot(normal, q) / cosv;
  if (lam < -1e-12) return MPCN_E_BELOW;
  casadi_real L = k[MPCN_K_LENGTH];
  *lf = fmin(fmax(lam, 0.0), L);
  return 0;
}

static int mpcn_check_pose(mpcn_model* m, const casadi_real* pose) {
  casadi_real s = 0.0;
  for (int i = 0; i < 3; ++i) s += pose[i];
  if (!isfinite(s)) return MPCN_E_POSE;
  s = 0.0;
  for (int i = 3; i < 12; ++i) s += pose[i];
  if (!isfinite(s)) return MPCN_E_POSE;
  const casadi_real* R = pose + 3;
  casadi_real worst = 0.0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      casadi_real e = R[i] * R[j] + R[3 + i] * R[3 + j] + R[6 + i] * R[6 + j] - (i == j ? 1.0 : 0.0);
      if (fabs(e) > worst) worst = fabs(e);
    }
  casadi_real a = R[0], b = R[1], c = R[2], d = R[3], e = R[4], f = R[5], g = R[6], h = R[7], ii = R[8];
  casadi_real det = a * (e * ii - f * h) - b * (d * ii - f * g) + c * (d * h - e * g);
  if (worst > m->k[MPCN_K_ROTATION_TOL] || det < 0) return MPCN_E_POSE;
  return 0;
}

static casadi_real mpcn_stiffness(mpcn_model* m, casadi_real l) {
  casadi_real uk = m->k[MPCN_K_UNIFORM_K];
  if (!isnan(uk)) return uk;
  long n = (long) m->k[MPCN_K_N_LAYERS];
  long j = 0; /* searchsorted(bounds, l, side="right") over n - 1 bounds */
  while (j < n - 1 && m->layer_bounds[j] <= l) ++j;
  return m->layer_k[j];
}

/* cut-path sample at l (positions and slopes), as CutPath.sample */
static void mpcn_sample(mpcn_model* m, casadi_real l, casadi_real* pt, casadi_real* tan) {
  long k = (long) m->sc[MPCN_S_CUT_COUNT];
  const casadi_real* ls = m->cut_l;
  if (k == 1) {
    for (int i = 0; i < 3; ++i) { pt[i] = m->cut_p[i]; tan[i] = 0.0; }
    return;
  }
  long lo = 0, hi = k; /* first index with ls[j] > l */
  while (lo < hi) { long mid = (lo + hi) / 2; if (ls[mid] <= l) lo = mid + 1; else hi = mid; }
  long j = lo - 1;
  if (j < 0) j = 0;
  if (j > k - 2) j = k - 2;
  casadi_real dl = l - ls[j];
  for (int i = 0; i < 3; ++i) {
    tan[i] = m->cut_slope[3 * j + i];
    pt[i] = m->cut_p[3 * j + i] + tan[i] * dl;
  }
  if (m->plant && m->plant[MPCN_P_TAU] > 0.0) { /* PlantNeedle._rest_path: the creep, linear between nodes */
    const casadi_real* q = m->creep;
    casadi_real span = ls[j + 1] - ls[j];
    casadi_real t = fmin(fmax(dl, 0.0), span);
    casadi_real inside = (l >= ls[0] && l <= ls[k - 1]) ? 1.0 : 0.0;
    for (int i = 0; i < 3; ++i) {
      casadi_real slope = (q[3 * (j + 1) + i] - q[3 * j + i]) / span;
      pt[i] = (pt[i] + q[3 * j + i]) + slope * t;
      tan[i] = tan[i] + slope * inside;
    }
  }
}

/* one regular station of NeedleModel._fill at arc length st (m): the rest cut path there in the world, its
 * slope and K_T; ``entry`` is the entry point (rest frame) when nothing is cut yet */
static void mpcn_fill_station(mpcn_model* m, int idx, casadi_real st, casadi_real Lf, long count,
                              const casadi_real* entry) {
  casadi_real* z = m->z;
  casadi_real l = st - Lf;
  casadi_real pt[3], tan[3];
  if (count) mpcn_sample(m, l, pt, tan);
  else for (int i = 0; i < 3; ++i) { pt[i] = entry[i]; tan[i] = 0.0; }
  if (m->plant) {
    casadi_real w[3], tw[3];
    mpcn_to_world(m, pt, w);
    mpcn_rv(m->plant + MPCN_P_M, tan, tw);
    for (int i = 0; i < 3; ++i) {
      z[MPCN_Z_CUT_POINTS + 3 * idx + i] = w[i];
      z[MPCN_Z_CUT_TANGENTS + 3 * idx + i] = tw[i];
    }
    m->plant[MPCN_P_SREG + idx] = st;
  } else {
    const casadi_real* off = m->sc + MPCN_S_OFFSET_X;
    for (int i = 0; i < 3; ++i) {
      z[MPCN_Z_CUT_POINTS + 3 * idx + i] = pt[i] + off[i];
      z[MPCN_Z_CUT_TANGENTS + 3 * idx + i] = tan[i];
    }
  }
  z[MPCN_Z_STIFFNESS_REGULAR + idx] = mpcn_stiffness(m, l);
}

/* NeedleModel._fill: the pose and the pose-dependent samples of the cut path into z */
static void mpcn_fill(mpcn_model* m, const casadi_real* p, const casadi_real* R, casadi_real Lf, casadi_real l_open) {
  casadi_real* z = m->z;
  const casadi_real* k = m->k;
  casadi_real* off = m->sc + MPCN_S_OFFSET_X;
  casadi_real L = k[MPCN_K_LENGTH];
  casadi_real h = L / MPCN_NSEG;
  for (int i = 0; i < 3; ++i) z[MPCN_Z_BASE_POSITION + i] = p[i];
  for (int i = 0; i < 9; ++i) z[MPCN_Z_BASE_ROTATION + i] = R[i];
  long count = (long) m->sc[MPCN_S_CUT_COUNT];
  casadi_real entry[3];
  if (count == 0) {
    casadi_real ro[3], e[3];
    mpcn_rv(R, k + MPCN_K_OFFSET_LOCAL_X, ro);
    for (int i = 0; i < 3; ++i) e[i] = (p[i] + Lf * R[3 * i + 2]) + ro[i];
    mpcn_to_rest(m, e, entry);
  }
  casadi_real split[MPCN_NSEG];
  for (int s = 0; s < MPCN_NSEG; ++s) {
    casadi_real s_lo = (casadi_real) s * h, s_hi = (casadi_real) (s + 1) * h;
    casadi_real lo = fmin(fmax(Lf, s_lo), s_hi);
    casadi_real sp = fmin(fmax(Lf + l_open, lo), s_hi);
    split[s] = sp;
#if MPCN_SPLITS
    /* quadrature.stations with layer boundaries: the regular piece in parts, each with the regular rule */
    casadi_real edge[MPCN_SPLITS + 2];
    edge[0] = lo;
    for (int b = 0; b < MPCN_SPLITS; ++b) edge[b + 1] = fmin(fmax(Lf + z[MPCN_Z_LAYER_BOUNDARIES + b], lo), sp);
    edge[MPCN_SPLITS + 1] = sp;
    for (int part = 0; part <= MPCN_SPLITS; ++part) {
      casadi_real a = edge[part], span = edge[part + 1] - a;
      for (int q = 0; q < MPCN_QREG; ++q)
        mpcn_fill_station(m, s * MPCN_RSTAT + part * MPCN_QREG + q, a + span * mpcn_xreg[q], Lf, count, entry);
    }
#else
    casadi_real span = sp - lo;
    for (int q = 0; q < MPCN_QREG; ++q)
      mpcn_fill_station(m, s * MPCN_QREG + q, lo + span * mpcn_xreg[q], Lf, count, entry);
#endif
  }
  for (int s = MPCN_NSEG - MPCN_NOPEN; s < MPCN_NSEG; ++s) {
    casadi_real lo_o = split[s], s_hi = (casadi_real) (s + 1) * h;
    casadi_real span_o = s_hi - lo_o;
    for (int q = 0; q < MPCN_QOPEN; ++q) {
      int idx = (s - (MPCN_NSEG - MPCN_NOPEN)) * MPCN_QOPEN + q;
      z[MPCN_Z_STIFFNESS_OPEN + idx] = mpcn_stiffness(m, (lo_o + span_o * mpcn_xopen[q]) - Lf);
    }
  }
  if (m->plant) /* PlantNeedle._fill: the surface plane where the tissue has carried it */
    for (int i = 0; i < 3; ++i) {
      z[MPCN_Z_SURFACE_POINT + i] = m->plant[MPCN_P_SURFACE + i];
      z[MPCN_Z_SURFACE_NORMAL + i] = m->plant[MPCN_P_NORMAL + i];
    }
  for (int i = 0; i < 3; ++i) m->sc[MPCN_S_FILLED_X + i] = off[i];
}

static int mpcn_append(mpcn_model* m, casadi_real l, const casadi_real* pt) {
  long k = (long) m->sc[MPCN_S_CUT_COUNT];
  if (k >= (long) m->k[MPCN_K_CUT_CAPACITY]) return MPCN_E_CAPACITY;
  m->cut_l[k] = l;
  for (int i = 0; i < 3; ++i) m->cut_p[3 * k + i] = pt[i];
  if (k) {
    casadi_real dl = l - m->cut_l[k - 1];
    for (int i = 0; i < 3; ++i) {
      m->cut_slope[3 * (k - 1) + i] = (m->cut_p[3 * k + i] - m->cut_p[3 * (k - 1) + i]) / dl;
      m->cut_slope[3 * k + i] = m->cut_slope[3 * (k - 1) + i];
    }
  }
  m->sc[MPCN_S_CUT_COUNT] = (casadi_real) (k + 1);
  return 0;
}

/* NeedleModel._evaluate, and PlantNeedle's with the stiffening springs K(d) = K_T (1 + (d/d0)^2): each solve
 * with the stiffnesses of the shape before, the first with the factors of the last update */
static int mpcn_evaluate(mpcn_model* m) {
  casadi_real* P = m->plant;
  if (!P || !(P[MPCN_P_D0] > 0.0)) return mpcn_shape(m);
  casadi_real* z = m->z;
  casadi_real* factors = P + MPCN_P_FACTORS;
  casadi_real k_lin[MPCN_NREG];
  memcpy(k_lin, z + MPCN_Z_STIFFNESS_REGULAR, MPCN_NREG * sizeof(casadi_real));
  if (P[MPCN_P_HAS_FACTORS] != 0.0)
    for (int i = 0; i < MPCN_NREG; ++i) z[MPCN_Z_STIFFNESS_REGULAR + i] = k_lin[i] * factors[i];
  int rc = mpcn_shape(m);
  if (rc) return rc;
  casadi_real L = m->k[MPCN_K_LENGTH], d0 = P[MPCN_P_D0];
  long iterations = (long) P[MPCN_P_ITERATIONS];
  for (long it = 1; it < iterations; ++it) {
    for (int i = 0; i < MPCN_NREG; ++i) {
      casadi_real x[3], d[3], dn[3];
      mpcn_spline_point(m->out + MPCN_O_CONTROL, fmin(fmax(P[MPCN_P_SREG + i], 0.0), L), L, x);
      for (int c = 0; c < 3; ++c) d[c] = x[c] - z[MPCN_Z_CUT_POINTS + 3 * i + c];
      mpcn_normal_part(d, z + MPCN_Z_CUT_TANGENTS + 3 * i, dn);
      factors[i] = 1.0 + mpcn_dot(dn, dn) / (d0 * d0);
      z[MPCN_Z_STIFFNESS_REGULAR + i] = k_lin[i] * factors[i];
    }
    P[MPCN_P_HAS_FACTORS] = 1.0;
    if ((rc = mpcn_shape(m))) return rc;
  }
  return 0;
}

/* NeedleModel._solve at the model's present pose */
static int mpcn_solve(mpcn_model* m, casadi_real Lf) {
  const casadi_real* k = m->k;
  casadi_real* sc = m->sc;
  casadi_real* z = m->z;
  const casadi_real* p = m->pose;
  const casadi_real* R = m->pose + 3;
  casadi_real L = k[MPCN_K_LENGTH], tol = k[MPCN_K_ADVANCE_TOL];
  casadi_real* off = sc + MPCN_S_OFFSET_X;
  casadi_real Lins = L - Lf;
  int rc;
  long count = (long) sc[MPCN_S_CUT_COUNT];
  if (count == 0 && Lins > tol) {
    casadi_real ro[3], e[3], er[3];
    mpcn_rv(R, k + MPCN_K_OFFSET_LOCAL_X, ro);
    for (int i = 0; i < 3; ++i) e[i] = (p[i] + Lf * R[3 * i + 2]) + ro[i];
    mpcn_to_rest(m, e, er);
    if ((rc = mpcn_append(m, 0.0, er))) return rc;
    count = 1;
  }
  casadi_real l_end = sc[MPCN_S_PENDING] != 0.0 ? sc[MPCN_S_PENDING_L]
                      : (count ? m->cut_l[count - 1] : INFINITY);
  int advancing = count > 0 && Lins > l_end + tol;
  if (!advancing && sc[MPCN_S_PENDING] != 0.0) {
    if ((rc = mpcn_append(m, sc[MPCN_S_PENDING_L], sc + MPCN_S_PENDING_X))) return rc;
    sc[MPCN_S_PENDING] = 0.0;
    count = (long) sc[MPCN_S_CUT_COUNT];
  }
  casadi_real l_open;
  if (advancing) {
    l_open = m->cut_l[count - 1];
    if (Lf + l_open < k[MPCN_K_OPEN_FROM] - 1e-12) return MPCN_E_OPEN;
    casadi_real node[3];
    mpcn_last_node(m, count, node);
    mpcn_to_world(m, node, z + MPCN_Z_OPEN_NODE);
  } else {
    l_open = L + 1.0;
    for (int i = 0; i < 3; ++i) z[MPCN_Z_OPEN_NODE + i] = 0.0;
  }
  z[MPCN_Z_OPEN_START] = l_open;
  mpcn_fill(m, p, R, Lf, l_open);
  sc[MPCN_S_END_CORRECTED] = 0.0;
  if ((rc = mpcn_evaluate(m))) return rc;
  if (advancing) { /* NeedleModel._grow */
    casadi_real node[3], cut[3];
    mpcn_last_node(m, count, node);
    mpcn_to_rest(m, m->out + MPCN_O_CUT_POINT, cut);
    casadi_real l_tip = Lins, ht = k[MPCN_K_CUT_SEGMENT];
    for (;;) {
      long c = (long) sc[MPCN_S_CUT_COUNT];
      casadi_real length = m->cut_l[c - 1];
      if (!(l_tip - length >= ht - tol)) break;
      casadi_real l_new = length + ht;
      casadi_real frac = (l_new - l_open) / (l_tip - l_open);
      casadi_real pt[3];
      for (int i = 0; i < 3; ++i) pt[i] = node[i] + frac * (cut[i] - node[i]);
      if ((rc = mpcn_append(m, l_new, pt))) return rc;
    }
    long c = (long) sc[MPCN_S_CUT_COUNT];
    if (l_tip - m->cut_l[c - 1] > tol) {
      sc[MPCN_S_PENDING] = 1.0;
      sc[MPCN_S_PENDING_L] = l_tip;
      for (int i = 0; i < 3; ++i) sc[MPCN_S_PENDING_X + i] = cut[i];
    } else {
      sc[MPCN_S_PENDING] = 0.0;
    }
  }
  return 0;
}

/* NeedleModel.update without the Python checks (the pose is validated here) */
CASADI_SYMBOL_EXPORT int mpcn_update_@KEY@(mpcn_model* m, const casadi_real* pose) {
  int rc;
  if ((rc = mpcn_check_pose(m, pose))) return rc;
  casadi_real Lf;
  if ((rc = mpcn_free_length(m, pose, pose + 3, &Lf))) return rc;
  const casadi_real* k = m->k;
  casadi_real L = k[MPCN_K_LENGTH], ht = k[MPCN_K_CUT_SEGMENT];
  casadi_real advance = (L - Lf) - m->out[MPCN_O_INSERTED_LENGTH];
  if (advance > ht) {
    for (int i = 0; i < 9; ++i)
      if (pose[3 + i] != m->pose[3 + i]) return MPCN_E_ROTATION;
    long steps = (long) ceil(advance / ht - 1e-9);
    casadi_real p0[3], dp[3];
    for (int i = 0; i < 3; ++i) { p0[i] = m->pose[i]; dp[i] = pose[i] - p0[i]; }
    for (long s = 1; s < steps; ++s) {
      casadi_real f = (casadi_real) s / (casadi_real) steps;
      for (int i = 0; i < 3; ++i) m->pose[i] = p0[i] + f * dp[i];
      casadi_real lfi;
      if ((rc = mpcn_free_length(m, m->pose, m->pose + 3, &lfi))) return rc;
      if ((rc = mpcn_solve(m, lfi))) return rc;
    }
  }
  memcpy(m->pose, pose, 12 * sizeof(casadi_real));
  return mpcn_solve(m, Lf);
}

/* NeedleModel.refresh: solve again at the present pose, nothing cut */
CASADI_SYMBOL_EXPORT int mpcn_refresh_@KEY@(mpcn_model* m) {
  casadi_real* sc = m->sc;
  casadi_real* z = m->z;
  casadi_real L = m->k[MPCN_K_LENGTH];
  long count = (long) sc[MPCN_S_CUT_COUNT];
  int rc;
  if (sc[MPCN_S_PENDING] != 0.0 && sc[MPCN_S_END_CORRECTED] == 0.0) {
    for (int i = 0; i < 3; ++i)
      z[MPCN_Z_OPEN_NODE + i] += sc[MPCN_S_OFFSET_X + i] - sc[MPCN_S_FILLED_X + i];
  } else {
    if (sc[MPCN_S_PENDING] != 0.0) /* solve against the corrected end without freezing it */
      if ((rc = mpcn_append(m, sc[MPCN_S_PENDING_L], sc + MPCN_S_PENDING_X))) return rc;
    z[MPCN_Z_OPEN_START] = L + 1.0;
    for (int i = 0; i < 3; ++i) z[MPCN_Z_OPEN_NODE + i] = 0.0;
  }
  casadi_real Lf;
  rc = mpcn_free_length(m, m->pose, m->pose + 3, &Lf);
  if (!rc) mpcn_fill(m, m->pose, m->pose + 3, Lf, z[MPCN_Z_OPEN_START]);
  /* CutPath.truncate(count) */
  sc[MPCN_S_CUT_COUNT] = (casadi_real) count;
  if (count >= 2) for (int i = 0; i < 3; ++i) m->cut_slope[3 * (count - 1) + i] = m->cut_slope[3 * (count - 2) + i];
  else if (count == 1) for (int i = 0; i < 3; ++i) m->cut_slope[i] = 0.0;
  if (rc) return rc;
  return mpcn_evaluate(m);
}

/* NeedleModel.peek after its Python part (the pose checked, the tissue placed, z and out saved): the shape at
 * another base pose, with the cut path and open piece of the present state; the caller restores z and out */
CASADI_SYMBOL_EXPORT int mpcn_peek_@KEY@(mpcn_model* m, const casadi_real* pose) {
  int rc;
  casadi_real Lf;
  if ((rc = mpcn_free_length(m, pose, pose + 3, &Lf))) return rc; /* before anything is changed */
  casadi_real* z = m->z;
  for (int i = 0; i < 3; ++i) z[MPCN_Z_OPEN_NODE + i] += m->sc[MPCN_S_OFFSET_X + i] - m->sc[MPCN_S_FILLED_X + i];
  mpcn_fill(m, pose, pose + 3, Lf, z[MPCN_Z_OPEN_START]);
  return mpcn_evaluate(m);
}

/* the generated tip Jacobian at the present inputs, checked finite */
CASADI_SYMBOL_EXPORT int mpcn_tip_jacobian_@KEY@(mpcn_model* m) {
  return mpcn_eval(m, tipjac_@KEY@, m->jac, 36, MPCN_E_JACOBIAN);
}

/* NeedleModel.points_for_offsets for lateral translations: the control points (NCTRL x 3 each) of the solves
 * with each of n tissue translations; z and out restored */
CASADI_SYMBOL_EXPORT int mpcn_controls_@KEY@(mpcn_model* m, const casadi_real* offsets, long long n,
                                            casadi_real* controls, casadi_real* save_z, casadi_real* save_out) {
  casadi_real* z = m->z;
  const casadi_real* filled = m->sc + MPCN_S_FILLED_X;
  const casadi_real* surface = m->k + MPCN_K_SURFACE_X;
  int rc = 0;
  memcpy(save_z, z, MPCN_ZSIZE * sizeof(casadi_real));
  memcpy(save_out, m->out, MPCN_OSIZE * sizeof(casadi_real));
  for (long long o = 0; o < n && !rc; ++o) {
    const casadi_real* off = offsets + 3 * o;
    for (int q = 0; q < MPCN_NREG; ++q)
      for (int i = 0; i < 3; ++i)
        z[MPCN_Z_CUT_POINTS + 3 * q + i] = (save_z[MPCN_Z_CUT_POINTS + 3 * q + i] - filled[i]) + off[i];
    for (int i = 0; i < 3; ++i) {
      z[MPCN_Z_OPEN_NODE + i] = (save_z[MPCN_Z_OPEN_NODE + i] - filled[i]) + off[i];
      z[MPCN_Z_SURFACE_POINT + i] = surface[i] + off[i];
    }
    if ((rc = mpcn_shape(m))) break;
    memcpy(controls + 3 * MPCN_NCTRL * o, m->out + MPCN_O_CONTROL, 3 * MPCN_NCTRL * sizeof(casadi_real));
  }
  memcpy(z, save_z, MPCN_ZSIZE * sizeof(casadi_real));
  memcpy(m->out, save_out, MPCN_OSIZE * sizeof(casadi_real));
  return rc;
}

/* the predictive controller's rollout: from the present state, through N base poses (p, R row-major; 12
 * each), with the tissue translation of each (offsets, or NULL: unchanged); the tips and (not normalised) tip
 * directions at steps 0..N, the tip Jacobians at steps 0..N-1.  The model is left at the last pose. */
CASADI_SYMBOL_EXPORT int mpcn_rollout_@KEY@(mpcn_model* m, const casadi_real* poses, long long N,
                                           const casadi_real* offsets, casadi_real* tips, casadi_real* dirs,
                                           casadi_real* jacs) {
  int rc;
  for (long long s = 0; s <= N; ++s) {
    for (int i = 0; i < 3; ++i) {
      tips[3 * s + i] = m->out[MPCN_O_TIP + i];
      dirs[3 * s + i] = m->out[MPCN_O_TIP_DIRECTION + i];
    }
    if (s == N) break;
    if ((rc = mpcn_tip_jacobian_@KEY@(m))) return rc;
    memcpy(jacs + 36 * s, m->jac, 36 * sizeof(casadi_real));
    if (offsets) {
      for (int i = 0; i < 3; ++i) {
        m->sc[MPCN_S_OFFSET_X + i] = offsets[3 * s + i];
        m->z[MPCN_Z_SURFACE_POINT + i] = m->k[MPCN_K_SURFACE_X + i] + offsets[3 * s + i];
      }
    }
    if ((rc = mpcn_update_@KEY@(m, poses + 12 * s))) return rc;
  }
  return 0;
}
"""
