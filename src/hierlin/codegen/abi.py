"""The interface between Python and the compiled kernels, in one place: the layout of the
``ctx`` vector that every call of the extension receives, and the status codes its functions
return.

``ctx`` (float64, C-contiguous; integers stored as exact doubles)::

    [kind, n_rp, rp[0..n_rp), tol, n_unit, (start, length) * n_unit, n_ortho, (a, b) * n_ortho,
     offP, offF, P..., F...]

- ``kind``, ``rp``: the reference's C form (:mod:`hierlin.references.c_form`); kind 0 with
  ``n_rp = 0`` for a reference without one (its jet must then be passed in).
- ``tol``, the unit-norm blocks (``x[start:start + length]`` of norm 1 within tol) and the
  orthogonal 3-vector pairs (``|(x[a:a+3], x[b:b+3])| <= tol (1 + |x[b:b+3]|)``): the state
  checks the kernel makes itself (``check = 1``).
- ``offP``, ``offF``: the indices in ``ctx`` where the eq. (13) matrices P and the gain rows F
  start (see :func:`hierlin.codegen.c_kernel.kernel_source` for their layout).

:func:`pack_ctx` writes it, :func:`unpack_ctx` reads it back, and :func:`c_source` is the C
that reads it (``parse_ctx``) together with the status codes as C constants, so that both sides
of the interface are generated from this module.
"""

from __future__ import annotations

import enum

import numpy as np

from hierlin.constraints import STATE_MAX
from hierlin.errors import InvalidInputError
from hierlin.references.c_form import ReferenceKind

__all__ = ["KernelStatus", "pack_ctx", "unpack_ctx", "c_source", "MAX_LAYERS", "MAX_STATE_CHECKS",
           "FlightStatus", "FLIGHT_LAYOUT", "FLIGHT_MAX_SUBSTEPS", "FLIGHT_N_PARAMS", "flight_c_source"]

#: Layers a kernel may have: l + 1 (singular) must stay below 50 and 50 + l below 90.
MAX_LAYERS = 40
#: Unit-norm blocks, and orthogonal pairs, the kernel may check: -(10 + k) above -20, -(20 + k) above -30.
MAX_STATE_CHECKS = 10


class KernelStatus(enum.IntEnum):
    """Status codes of the compiled kernels (``control``, ``control_batch``, ``simulate``).

    A family member is the code of index 0 of its family; :meth:`decode` splits a code into
    (member, index) and :meth:`code` builds one.

    ==================== ============ =====================================================
    member               code         meaning
    ==================== ============ =====================================================
    OK                   0            success (``simulate``: the run reached t_end)
    SINGULAR_LAYER       1 + l        layer l's decoupling matrix is singular (zero or
                                      non-finite determinant)
    DETERMINANT_MONITOR  50 + l       ``simulate``: layer l's determinant changed sign or
                                      fell below margin times its initial value
    STEP_COLLAPSED       90           ``simulate``: the step size collapsed
    BUFFER_FULL          91           ``simulate``: the output buffer is full
    STEP_CRAWL           92           ``simulate``: CRAWL_STEPS accepted steps in a row
                                      shorter than the crawl step (a stiff transient)
    INPUT_BOUND          93           an input beyond its bound (u_max of the ctx): the
                                      state is at a singular condition
    NONFINITE_LAYER      100 + l      layer l produced a non-finite value; l = number of
                                      layers: the input u is not finite
    NONFINITE_STATE      -1           the state holds NaN or Inf (``check = 1``)
    NO_REFERENCE         -2           kind 0 (no C form) and no reference jet passed in
    UNIT_NORM            -(10 + k)    unit-norm block k is off the unit sphere
    ORTHOGONALITY        -(20 + k)    orthogonal pair k is not orthogonal
    ==================== ============ =====================================================
    """

    OK = 0
    SINGULAR_LAYER = 1
    DETERMINANT_MONITOR = 50
    STEP_COLLAPSED = 90
    BUFFER_FULL = 91
    STEP_CRAWL = 92
    INPUT_BOUND = 93
    NONFINITE_LAYER = 100
    NONFINITE_STATE = -1
    NO_REFERENCE = -2
    UNIT_NORM = -10
    ORTHOGONALITY = -20

    @property
    def indexed(self) -> bool:
        """Whether the member is a family (its codes carry a layer or check index)."""
        return self in _FAMILIES

    def code(self, index: int | None = None) -> int:
        """The integer code of this member with ``index`` (a layer or check index; only for a
        family, see :attr:`indexed`).

        Parameters
        ----------
        index : int, optional
            Layer index l or check index k, from 0.

        Returns
        -------
        int
        """
        if not self.indexed:
            if index is not None:
                raise InvalidInputError(f"{self.name} carries no index; got index = {index!r}")
            return int(self)
        lo, hi = _FAMILIES[self]
        if index is None or not 0 <= index < hi - lo:
            raise InvalidInputError(f"{self.name} needs an index in [0, {hi - lo}); got {index!r}")
        return int(self) + index if self > 0 else int(self) - index

    @classmethod
    def decode(cls, code: int) -> tuple["KernelStatus", int | None]:
        """(member, index) of a code the kernel returned; index is None for a member that is
        not a family.

        Parameters
        ----------
        code : int
            What the kernel returned.

        Returns
        -------
        (KernelStatus, int or None)
        """
        code = int(code)
        for member, (lo, hi) in _FAMILIES.items():
            if lo <= abs(code) < hi and (code > 0) == (member > 0):
                return member, abs(code) - lo
        try:
            return cls(code), None
        except ValueError:
            raise InvalidInputError(f"{code} is not a status code of the compiled kernels") from None


# family -> [lo, hi) of |code|
_FAMILIES = {KernelStatus.SINGULAR_LAYER: (1, 50), KernelStatus.DETERMINANT_MONITOR: (50, 90),
             KernelStatus.NONFINITE_LAYER: (100, 100 + MAX_LAYERS + 1),
             KernelStatus.UNIT_NORM: (10, 10 + MAX_STATE_CHECKS),
             KernelStatus.ORTHOGONALITY: (20, 20 + MAX_STATE_CHECKS)}


def pack_ctx(c_form, state_checks: dict, P, F, u_max=None) -> np.ndarray:
    """The ``ctx`` vector (layout in the module docstring).

    Parameters
    ----------
    c_form : (int, array_like) or None
        The reference's :meth:`~hierlin.references.base.Reference.c_form`; None: kind 0.
    state_checks : dict
        ``{"unit": [(start, length), ...], "ortho": [(a, b), ...], "tol": float}``.
    P, F : array_like
        The eq. (13) matrices and the gain rows, flattened.
    u_max : array_like, optional
        Bound on |u_i| per input (inf: none): a larger input is refused (INPUT_BOUND), it is
        the sign of a state at a singular condition (default: no bound).

    Returns
    -------
    numpy.ndarray
    """
    u_max = np.zeros(0) if u_max is None else np.asarray(u_max, dtype=float).ravel()
    if np.any(np.isnan(u_max)) or np.any(u_max <= 0):
        raise InvalidInputError(f"u_max must be positive (inf: no bound); got {u_max.tolist()}")
    if c_form is None:
        kind, rp = int(ReferenceKind.JET_FROM_PYTHON), np.zeros(0)
    else:
        kind, rp = c_form
        rp = np.asarray(rp, dtype=float).ravel()
        if kind not in {int(k) for k in ReferenceKind} or kind == ReferenceKind.JET_FROM_PYTHON:
            raise InvalidInputError(f"unknown reference kind {kind!r} in a C form")
        if not np.all(np.isfinite(rp)):
            raise InvalidInputError("a reference's C form must hold finite parameters")
    unit = [tuple(int(v) for v in pair) for pair in state_checks.get("unit", ())]
    ortho = [tuple(int(v) for v in pair) for pair in state_checks.get("ortho", ())]
    if len(unit) > MAX_STATE_CHECKS or len(ortho) > MAX_STATE_CHECKS:
        raise InvalidInputError(f"the compiled kernel checks at most {MAX_STATE_CHECKS} unit-norm blocks "
                                f"and {MAX_STATE_CHECKS} orthogonal pairs; got {len(unit)} and {len(ortho)}")
    head = [float(kind), float(rp.size), *rp.tolist(), float(state_checks.get("tol", 0.0)), float(len(unit))]
    for pair in unit:
        head += [float(v) for v in pair]
    head.append(float(len(ortho)))
    for pair in ortho:
        head += [float(v) for v in pair]
    head.append(float(u_max.size))
    head += np.minimum(u_max, 1e300).tolist()
    P = np.asarray(P, dtype=float).ravel()
    F = np.asarray(F, dtype=float).ravel()
    offP = len(head) + 2
    head += [float(offP), float(offP + P.size)]
    return np.concatenate([np.array(head), P, F])


def unpack_ctx(ctx) -> dict:
    """The fields of a ``ctx`` vector (for tests and debugging): kind, rp, tol, unit, ortho,
    P, F.

    Parameters
    ----------
    ctx : array_like
        As written by :func:`pack_ctx`.

    Returns
    -------
    dict
    """
    c = np.asarray(ctx, dtype=float)
    kind, n_rp = int(c[0]), int(c[1])
    o = 2
    rp = c[o:o + n_rp]
    o += n_rp
    tol = float(c[o])
    n_unit = int(c[o + 1])
    o += 2
    unit = [tuple(int(v) for v in c[o + 2 * k:o + 2 * k + 2]) for k in range(n_unit)]
    o += 2 * n_unit
    n_ortho = int(c[o])
    o += 1
    ortho = [tuple(int(v) for v in c[o + 2 * k:o + 2 * k + 2]) for k in range(n_ortho)]
    o += 2 * n_ortho
    n_umax = int(c[o])
    u_max = c[o + 1:o + 1 + n_umax].copy()
    o += 1 + n_umax
    offP, offF = int(c[o]), int(c[o + 1])
    return dict(kind=kind, rp=rp.copy(), tol=tol, unit=unit, ortho=ortho, u_max=u_max,
                P=c[offP:offF].copy(), F=c[offF:].copy())


#: A run whose accepted steps stay below ``CRAWL_FRACTION`` of its length this many times in a
#: row is stopped (every loop: a stiff transient that would otherwise take hours).
CRAWL_STEPS = 500
CRAWL_FRACTION = 1e-6


def c_source() -> str:
    """C of the status codes (``HL_STATUS_<member>``), ``HL_REF_JET_FROM_PYTHON`` and
    ``ctx_t`` / ``bad_ctx()`` / ``getbuf(obj, &buf, writable, n, name)`` (a C-contiguous float64
    buffer of at least n items, else a TypeError naming it) / ``check_state(x, &s)`` (the ctx's state checks on ``NX`` entries: 0 or the
    status of the first that fails) / ``parse_ctx(ctx, n, &s)``: 0, or -1 when the n doubles do not hold a valid ctx
    (counts out of range, offsets out of order, or fewer than ``NP`` entries of P and ``NXI``
    of F: the extension defines both macros, the kernel's sizes)."""
    defines = "\n".join(f"#define HL_STATUS_{m.name} ({int(m)})" for m in KernelStatus)
    return f"""/* generated by hierlin/codegen/abi.py: the status codes and the ctx layout */
{defines}
#define HL_REF_JET_FROM_PYTHON {int(ReferenceKind.JET_FROM_PYTHON)}
#define HL_CRAWL_STEPS {CRAWL_STEPS}
#define HL_STATE_MAX {STATE_MAX!r}

/* ctx: [kind, n_rp, rp..., tol, n_unit, (start, len)*, n_ortho, (a, b)*, n_umax, umax...,
        offP, offF, P..., F...] */
typedef struct {{ int kind; const double *rp; double tol; int nunit; const double *unit;
                 int northo; const double *ortho; int numax; const double *umax;
                 const double *P; const double *F; }} ctx_t;

/* |u_i| beyond its bound: the state is at a singular condition (no vehicle applies it) */
static int input_bound(const double *u, const ctx_t *s)
{{
    int i;
    for (i = 0; i < s->numax; i++) if (!(fabs(u[i]) <= s->umax[i])) return HL_STATUS_INPUT_BOUND;
    return 0;
}}

/* the Python side of a call: a ctx that does not parse, a float64 buffer of n items */
static PyObject *bad_ctx(void)
{{
    PyErr_SetString(PyExc_ValueError, "ctx does not hold a valid context (hierlin.codegen.abi.pack_ctx)");
    return NULL;
}}

static int getbuf(PyObject *o, Py_buffer *b, int writable, Py_ssize_t n, const char *name)
{{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (b->itemsize != 8 || !b->format || strcmp(b->format, "d") != 0 || b->len < n * 8) {{
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer of at least %zd items", name, n);
        PyBuffer_Release(b);
        return -1;
    }}
    return 0;
}}

/* the state checks of the ctx (NX entries): 0, or the status of the first that fails */
static int check_state(const double *x, const ctx_t *s)
{{
    int i, k;
    double acc = 0.0;
    for (i = 0; i < NX; i++) acc += 0.0 * x[i];   /* NaN iff some entry is NaN or infinite */
    if (acc != 0.0) return HL_STATUS_NONFINITE_STATE;
    /* entries beyond HL_STATE_MAX are not states of a vehicle; their squares overflow */
    for (i = 0; i < NX; i++) if (fabs(x[i]) > HL_STATE_MAX) return HL_STATUS_NONFINITE_STATE;
    for (k = 0; k < s->nunit; k++) {{
        int a = (int)s->unit[2 * k], n = (int)s->unit[2 * k + 1];
        double q = 0.0;
        for (i = 0; i < n; i++) q += x[a + i] * x[a + i];
        /* | sqrt(q) - 1 | <= tol without the square root */
        if (!(q >= (1.0 - s->tol) * (1.0 - s->tol) && q <= (1.0 + s->tol) * (1.0 + s->tol))) return HL_STATUS_UNIT_NORM - k;
    }}
    for (k = 0; k < s->northo; k++) {{
        int a = (int)s->ortho[2 * k], b = (int)s->ortho[2 * k + 1];
        double d = x[a] * x[b] + x[a + 1] * x[b + 1] + x[a + 2] * x[b + 2];
        double nb = sqrt(x[b] * x[b] + x[b + 1] * x[b + 1] + x[b + 2] * x[b + 2]);
        if (fabs(d) > s->tol * (1.0 + nb)) return HL_STATUS_ORTHOGONALITY - k;
    }}
    return 0;
}}

static int parse_ctx(const double *c, Py_ssize_t n, ctx_t *s)
{{
    Py_ssize_t o = 0, nrp;
    if (n < 6) return -1;
    s->kind = (int)c[o++]; nrp = (Py_ssize_t)c[o++];
    if (nrp < 0 || o + nrp + 2 > n) return -1;
    s->rp = c + o; o += nrp; s->tol = c[o++];
    s->nunit = (int)c[o++];
    if (s->nunit < 0 || s->nunit > {MAX_STATE_CHECKS} || o + 2 * s->nunit + 1 > n) return -1;
    s->unit = c + o; o += 2 * s->nunit;
    s->northo = (int)c[o++];
    if (s->northo < 0 || s->northo > {MAX_STATE_CHECKS} || o + 2 * s->northo + 3 > n) return -1;
    s->ortho = c + o; o += 2 * s->northo;
    s->numax = (int)c[o++];
    if (s->numax < 0 || s->numax > NU || o + s->numax + 2 > n) return -1;
    s->umax = c + o; o += s->numax;
    if (c[o] < (double)(o + 2) || c[o] + NP > c[o + 1] || c[o + 1] + NXI > (double)n) return -1;
    s->P = c + (Py_ssize_t)c[o]; s->F = c + (Py_ssize_t)c[o + 1];
    return 0;
}}
"""


# ---------------------------------------------------------------------- the flight context
#: The flight context's ``monitors`` codes (flight.c's fl_monitors): which of the law's monitors
#: the C loop computes. NONE: the law has none of its own (a SampledDataController);
#: LINEARIZING: a LinearizingController's layer determinants; HIERARCHICAL: those and the
#: HierarchicalController's physical monitors.
FLIGHT_MONITORS_NONE, FLIGHT_MONITORS_LINEARIZING, FLIGHT_MONITORS_HIERARCHICAL = 0, 1, 2
#: Most RK4 steps of a SampledDataController's prediction the compiled flight takes.
FLIGHT_MAX_SUBSTEPS = 64
#: Entries of the vehicle's parameters in the flight context: m_B, m_L, l, g, J (row-major),
#: J^-1 (row-major).
FLIGHT_N_PARAMS = 22

_FLIGHT_FIELDS = (("n_int", 1), ("dt", 1), ("t_end", 1), ("max_substep", 1), ("delay", 1), ("plant", 1),
                  ("noise", 1), ("limits", 1), ("f_min", 1), ("f_max", 1), ("M_max", 3), ("disturbance", 1),
                  ("load", 3), ("drone", 3), ("gust_load", 3), ("gust_drone", 3), ("gust_start", 1),
                  ("gust_duration", 1), ("random_load", 1), ("random_drone", 1), ("random_hold", 1),
                  ("n_table", 1), ("substeps", 1), ("h_pred", 1), ("weights", FLIGHT_MAX_SUBSTEPS + 1),
                  ("params", FLIGHT_N_PARAMS), ("model", 1), ("model_params", FLIGHT_N_PARAMS), ("monitors", 1), ("tension", 1),
                  ("n_monitors", 1), ("margin", 1),
                  # the rotors (plant 2, RotorQuadLoad): A, A^-1 (row-major), limits (flag, t_min, t_max), tau
                  ("alloc", 16), ("alloc_inv", 16), ("rotor_limits", 1), ("t_min", 1), ("t_max", 1), ("tau", 1),
                  # drag and wind (Aerodynamics): rho, (C_d A) of load and drone, k_r; the wind's mean, gust
                  # (peak, start, duration), turbulence (flag, axes row-major, first table row, points, dt)
                  ("aero", 1), ("rho", 1), ("load_cda", 1), ("drone_cda", 1), ("rotor_drag", 1), ("wind", 1),
                  ("wind_mean", 3), ("wind_gust", 3), ("wind_gust_start", 1), ("wind_gust_duration", 1),
                  ("turbulence", 1), ("wind_axes", 9), ("turb_row", 1), ("turb_n", 1), ("turb_dt", 1),
                  # a supervisor's hand-back test after each step of its primary (flag, the 7 exit floors)
                  ("hand_back", 1), ("exit_floors", 7),
                  ("std", 0))


def _flight_layout() -> dict:
    out, o = {}, 0
    for name, n in _FLIGHT_FIELDS:
        out[name] = o
        o += n
    return out


#: Offsets of the fields of the flight context (the float64 vector that describes one
#: sample-and-hold flight to ``fly`` / ``fly_batch``; :mod:`hierlin.sim.flight` packs it):
#: counts and flags as exact doubles; ``std`` (the noise's n standard deviations) is last, so a
#: context holds ``FLIGHT_LAYOUT["std"] + n`` entries.
FLIGHT_LAYOUT = _flight_layout()


class FlightStatus(enum.IntEnum):
    """How the compiled flight loop (``fly``) ended: the flight's Python side decides the
    run's status from it (and hands an instant that needs explaining to the Python loop)."""

    COMPLETED = 0       #: every control period flown
    REFUSED = 1         #: the kernel refused the measured state at the stop instant
    NONFINITE_STATE = 2  #: the state became non-finite in the stop instant's period
    NO_TABLE_ROW = 3    #: the random force table does not reach a time the loop met (a bug)
    EVENT = 4           #: a monitor computed in C changed sign, vanished, became non-finite or
                        #: fell below the margin at the stop instant (the Watch decides)


def flight_c_source() -> str:
    """C of the flight context's offsets (``FL_<FIELD>``), its size and the flight status
    codes (``FL_STATUS_<member>``)."""
    offs = "\n".join(f"#define FL_{name.upper()} {o}" for name, o in FLIGHT_LAYOUT.items())
    codes = "\n".join(f"#define FL_STATUS_{m.name} ({int(m)})" for m in FlightStatus)
    return (f"/* generated by hierlin/codegen/abi.py: the flight context and its status codes */\n{offs}\n"
            f"#define FL_MAX_SUBSTEPS {FLIGHT_MAX_SUBSTEPS}\n#define FL_N_PARAMS {FLIGHT_N_PARAMS}\n{codes}\n")
