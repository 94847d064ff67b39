"""The C99 export of the robust hierarchical law (:func:`export_robust_c99`): the sampled-data
step of :class:`~hierlin.control.robust.RobustController` as dependency-free C99 with its state
in a caller-owned struct.

The law is the compiled kernel of the paper's law called with shifted reference jets
(docs/robust.md), so the export is the static export's kernel and reference
(:func:`~hierlin.codegen.c_kernel.kernel_source`, :func:`~hierlin.codegen.c_kernel.reference_c_source`),
the quad-load plant generated from the model's one owner of the equations
(:func:`~hierlin.codegen.c_kernel.quadload_plant_c_source`) for the prediction's RK4 hold, the
design's constants, and ``robust.c`` (package data): ``RobustController.control_unchecked``
written out in C, step for step.
"""

from __future__ import annotations

import math
import re
from importlib import resources

import numpy as np

from hierlin._version import __version__
from hierlin.codegen.abi import FLIGHT_N_PARAMS, KernelStatus
from hierlin.codegen.robust_state import STATE_VERSION, c_struct, ring_lengths
from hierlin.codegen.c_kernel import (export_folder, kernel_source, quadload_plant_c_source,
                                       reference_c_source, rk4_source, write_export)
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.model import QuadLoad
from hierlin.codegen.flight_context import packed_params

__all__ = ["export_robust_c99", "robust_c_sources", "robust_extension_sources", "NOT_INCREASING"]

_C_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_TEMP_DEF = re.compile(r"^\s*const double (t\d+) = ")
_TEMP_USE = re.compile(r"\b(t\d+)\b")

#: The step's return code for an instant that is not after the last one (the Python law raises
#: InvalidInputError there); -2 is the kernel ABI's NO_REFERENCE, which no export returns.
NOT_INCREASING = -3


def robust_template() -> str:
    """``robust.c`` (package data): the step, with its @N@ / @NAME@ placeholders."""
    return resources.files("hierlin.codegen").joinpath("robust.c").read_text(encoding="utf-8")


def _num(v) -> str:
    v = float(v)
    if math.isnan(v):
        raise InvalidInputError("a constant of the robust law is NaN; the law cannot be exported")
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(v)


def _array(name: str, values, shape=None) -> str:
    a = np.asarray(values, dtype=float)
    if a.ndim <= 1:
        return f"static const double {name}[{max(1, a.size)}] = {{{', '.join(_num(v) for v in a.ravel()) or '0.0'}}};"
    rows = ", ".join("{" + ", ".join(_num(v) for v in row) + "}" for row in a)
    return f"static const double {name}[{a.shape[0]}][{a.shape[1]}] = {{{rows}}};"


def _plant_source() -> str:
    """``hl_quadload`` alone (the forced variant would be an unused static function)."""
    text = quadload_plant_c_source()
    lines = text[:text.index("static void hl_quadload_forced(")].splitlines()
    # the traced plant computes some temporaries only the forced variant reads: drop the dead
    # ones (an unused variable is an error under -Wall -Werror), the rest is untouched
    while True:
        defined = {m.group(1): i for i, ln in enumerate(lines) if (m := _TEMP_DEF.match(ln))}
        used = set(_TEMP_USE.findall("\n".join(_TEMP_DEF.sub("", ln) for ln in lines)))
        dead = [i for name, i in defined.items() if name not in used]
        if not dead:
            return "\n".join(lines) + "\n"
        lines = [ln for i, ln in enumerate(lines) if i not in set(dead)]


def robust_c_sources(law, *, name: str = "hierlin") -> tuple:
    """The text of the robust law's ``{name}.h`` and ``{name}.c``, its numbers baked in
    (:func:`export_robust_c99` writes them).

    Parameters
    ----------
    law : RobustController
        As for :func:`export_robust_c99`.
    name : str
        Prefix of the C names: a C identifier.

    Returns
    -------
    (str, str)
        The header and the C source (which includes ``"{name}.h"``).

    Raises
    ------
    InvalidInputError
        The law cannot be written (:func:`export_robust_c99`).
    """
    header, body, _ = _robust_sources(law, name, plan_numbers=False)
    return header, body


def robust_extension_sources(law, *, name: str = "hierlin") -> tuple:
    """The robust law's header and source for its own extension
    (:mod:`hierlin.codegen.robust_kernel`), and its plan: the law's numbers (gains, reference,
    model parameters, rate, limits, filter constants) are read from the plan vector at run time
    instead of baked in, so that the laws of one shape (the model's kernel, the options' flags,
    the rings' sizes) share one build; the header names no design; the plant has its external
    forces too (``hl_quadload_forced``: the compiled flight's plant).

    Parameters
    ----------
    law : RobustController
    name : str
        Prefix of the C names: a C identifier.

    Returns
    -------
    (str, str, numpy.ndarray)
        The header, the C source and the plan vector (``[its length, the numbers in order,
        row-major]``).

    Raises
    ------
    InvalidInputError
        The law cannot be written (:func:`export_robust_c99`).
    """
    return _robust_sources(law, name, plan_numbers=True)


def _robust_sources(law, name: str, plan_numbers: bool) -> tuple:
    """(header, source, plan vector or None): the export's text (``plan_numbers`` False) or the
    extension's (True)."""
    # by its parts (the kernel's export does the same): robust.py builds its own step from this
    # module (hierlin.codegen.robust_kernel), so this module cannot import it
    if not all(hasattr(law, a) for a in ("design", "controller", "observer_window", "plan")):
        raise InvalidInputError(f"law must be a RobustController (hl.robust_controller(...)); got {type(law).__name__} "
                                "(the static paper law: hierlin.codegen.c_kernel.export_c99)")
    if not isinstance(name, str) or not _C_NAME.fullmatch(name):
        raise InvalidInputError(f"name must be a C identifier (letters, digits, _; not starting with a digit); "
                                f"got {name!r}")
    if type(law.model) is not QuadLoad:
        raise InvalidInputError(f"the robust law's C predicts with the quad-load's C; its model is a "
                                f"{type(law.model).__name__} (build the law on a hl.QuadLoad)")
    ctrl = law.controller
    form = ctrl.reference.c_form()
    if form is None:
        raise InvalidInputError(
            f"the C99 export generates the reference in; {type(ctrl.reference).__name__} has no C form "
            "(Reference.c_form() returns None; the shipped references Saddle, Hover, Circle, FigureEight, "
            "Step and Waypoints have one)")
    kind, rp = form
    spec = ctrl.kernel_spec()
    if spec.n_states != 19 or spec.n_inputs != 4 or spec.n_xi != 16 or len(spec.layers) != 2:
        raise InvalidInputError("the robust law's export expects the quad-load's kernel (19 states, 4 inputs, "
                                f"16 chain entries, 2 layers); got {spec.n_states}, {spec.n_inputs}, {spec.n_xi}, "
                                f"{len(spec.layers)}")
    K = int(spec.ref_order)
    plan = law.plan
    n_jet = int(plan.P1.shape[0])
    if K < 6 or n_jet + 2 > K + 1:
        raise InvalidInputError(f"the reference jet of order {K} cannot hold layer 1's shifts ({n_jet} rows from "
                                "the 2nd derivative) and layer 2's (the 6th)")
    d = law.design
    P, F = ctrl.packed_gains()
    bound = ctrl.input_bound
    umax = [math.inf] * 4 if bound is None else [min(float(b), 1e300) for b in bound]
    M = d.delay_periods
    W, hist = ring_lengths(law.observer_window, M)
    n_points = law.substeps + 1
    lim = law.limits
    cb = float(d.correction_bandwidth)
    NAME = name.upper()
    flags = {
        "RB_INTEGRAL": int(d.integral), "RB_ESTIMATE": int(plan.alpha > 0.0), "RB_CORRECT": int(d.correct),
        "RB_FILTER": int(plan.kappa != 0.0), "RB_AVERAGE": int(d.average), "RB_HAS_LIMITS": int(lim is not None),
        "RB_NEEDS_XI": int(plan.needs_xi), "RB_CORRECTION_INF": int(math.isinf(cb)),
        "RB_OFFSETS": int(plan.use_offsets),
    }
    shape = [
        f"#define RB_W {W}", f"#define RB_HIST {hist}", f"#define RB_DELAY {M}", f"#define RB_K {K}",
        f"#define RB_NREF {4 * (K + 1)}", f"#define RB_NJET {n_jet}", f"#define RB_SUBSTEPS {law.substeps}",
        f"#define RB_NPOINTS {n_points}", f"#define RB_PASSES {law.passes}",
        f"#define RB_INPUT_BOUND {int(KernelStatus.INPUT_BOUND)}",
        f"#define RB_TWO_PI ({2.0 * math.pi!r})",
    ]
    # the options' flags (robust.c's RB_MAY): built in as 0 or 1 in the export, so that an option that is
    # off is dropped by the preprocessor; read from the plan in the extension, so that laws of other options share a build
    if plan_numbers:
        shape.append("#define RB_MAY(flag) 1")
        flag_numbers = [(k, v, "") for k, v in flags.items()]
    else:
        shape += ["#define RB_MAY(flag) (flag)", *(f"#define {k} {v}" for k, v in flags.items())]
        flag_numbers = []
    def option(name, on, value):
        """An option's numbers where it is on; in the extension always (one layout for every option set)."""
        return [(name, value, "")] if on or plan_numbers else []

    numbers = [  # (name, value, comment): what plan_numbers reads from the plan
        ("RB_REF_KIND", int(kind), "the reference's kind (hierlin.codegen.abi.ReferenceKind)"),
        ("RB_T", law.period, "the period 1 / rate, s"),
        ("RB_MAX_SUBSTEP", plan.max_substep, "the hold's RK4 step, s"),
        ("RB_ALPHA", plan.alpha, "1 - exp(-observer_bandwidth T)"),
        ("RB_KAPPA", plan.kappa, "1 - exp(-measurement_filter T)"),
        ("RB_CORRECTION_BANDWIDTH", cb if math.isfinite(cb) else 0.0, ""),
        ("RB_F_MIN", lim.f_min if lim else 0.0, ""), ("RB_F_MAX", lim.f_max if lim else 0.0, ""),
        *option("RB_M_MAX", lim is not None, lim.M_max if lim is not None else np.zeros(3)),
        ("RB_P", P, ""), ("RB_F", F, ""), ("RB_UMAX", umax, ""), ("RB_PP", packed_params(law.model.params), ""),
        ("RB_P1", plan.P1, ""), ("RB_G1", plan.G1, ""), ("RB_KZ", plan.kz, ""), ("RB_KC", plan.Kc, ""),
        ("RB_FC", plan.Fc, ""), ("RB_DK", plan.dK, ""),
        *option("RB_WINDOW", d.integral, plan.window), *option("RB_SIMPSON", d.average, plan.simpson),
        *flag_numbers,
        ("RB_RP", rp, ""),   # last: its length is the reference's
    ]
    if plan_numbers:
        consts, plan_vector = _planned(numbers)
    else:
        consts, plan_vector = [_baked(*entry) for entry in numbers], None
    consts = shape + consts
    if len(packed_params(law.model.params)) != FLIGHT_N_PARAMS:
        raise HierlinError("the quad-load's packed parameters do not match the flight ABI")
    about = (f"""(hl.robust_controller) of the quad-load, reference {type(ctrl.reference).__name__}, at {d.rate:g} Hz;
 * gains, reference, model and options baked in. SI units.""" if not plan_numbers else
             """(hl.robust_controller) of the quad-load, its numbers and its options' flags read
 * from the plan (hierlin.codegen.robust_kernel); the rings' sizes built in. SI units.""")
    options = (f"""
 * Options: integral {d.integral} (window {', '.join(f'{w:g}' for w in d.integral_window)}),
 *   observer_bandwidth {d.observer_bandwidth}, observer_window {W}, correct {d.correct},
 *   correction_bandwidth {cb:g}, measurement_filter {d.measurement_filter}, delay {M} periods,
 *   average {d.average} ({law.substeps} substeps, {law.passes} passes), limits {lim!r},
 *   max_substep {plan.max_substep:g} s.
 *""" if not plan_numbers else "")
    rate = f"every 1/{d.rate:g} s" if not plan_numbers else "every period"
    reentrant = ("No allocation, no globals, reentrant: one struct per law." if not plan_numbers else
                 "No allocation; the plan is read through the calling thread's rb_plan.")
    header = f"""/* {name}.h — generated by hierlin {__version__}: the robust hierarchical law
 * {about}
 *
 * State x[19]: q (4, scalar first, body->world), Omega_B (3, body), x_L (3), v_L (3),
 *   p (3, unit, drone->load), omega (3, (p, omega) = 0); u[4] = f [N], M1, M2, M3 [N m] (body).
 *{options}
 * Protocol: {name}_robust_reset(&s) before a run, then {name}_robust_step(&s, t, x, u) once per
 * control instant in increasing time, {rate}; x is the measurement the loop has at t
 * (with the delay, the state {M} periods before). An instant not one period after the last one
 * restarts the filter, the estimate's window and the delay's history (the integral takes the
 * gap whole), as the Python law does. {reentrant}
 *
 * Return codes of {name}_robust_step (u is written only when 0 is returned):
 *       0  success
 *      -1  t or an entry of x is NaN or Inf (the state is unchanged)
 *      -3  t is not after the last instant (the state is unchanged; reset before a new run)
 *   l + 1  the decoupling matrix of layer l (0-based) is singular
 * 100 + l  a denominator of layer l vanishes; 102: u is not finite
 *      93  an input beyond the paper law's bound (a state at a singular condition)
 * After a code > 0 the state is part-way through the step: reset it before going on. */
#ifndef {NAME}_H
#define {NAME}_H
#ifdef __cplusplus
extern "C" {{
#endif
#define {NAME}_OK 0
#define {NAME}_BAD_INPUT ({int(KernelStatus.NONFINITE_STATE)})
#define {NAME}_NOT_INCREASING ({NOT_INCREASING})
#define {NAME}_SINGULAR_LAYER(l) ({int(KernelStatus.SINGULAR_LAYER)} + (l))
#define {NAME}_NONFINITE_LAYER(l) ({int(KernelStatus.NONFINITE_LAYER)} + (l))
#define {NAME}_NONFINITE_U {int(KernelStatus.NONFINITE_LAYER) + 2}
#define {NAME}_INPUT_BOUND {int(KernelStatus.INPUT_BOUND)}
#define {NAME}_ROBUST_WINDOW {W}      /* observer_window: the measurements the estimate keeps */
#define {NAME}_ROBUST_HISTORY {hist}     /* the held inputs the predictions need */
/* The law's state (RobustController.state): read it, never write it; reset with {name}_robust_reset. */
/* (generated from hierlin/codegen/robust_state.py, version {STATE_VERSION}; W = {W}, H = {hist}) */
{c_struct(name, W, hist)}
void {name}_robust_reset(struct {name}_robust_state *s);
int {name}_robust_step(struct {name}_robust_state *s, double t, const double x[19], double u[4]);
#ifdef __cplusplus
}}
#endif
#endif
"""
    body = "\n".join([
        f"/* {name}.c — generated by hierlin {__version__}; C99, depends on <math.h> only. */",
        "#include <math.h>",
        f'#include "{name}.h"',
        reference_c_source(name),
        kernel_source(spec, prefix=name),
        quadload_plant_c_source() if plan_numbers else _plant_source(),
        *consts,
        rk4_source(),
        robust_template().replace("@NAME@", NAME).replace("@N@", name),
    ])
    return header, body, plan_vector


def _baked(name: str, value, comment: str) -> str:
    """One of the law's numbers as the export has it: a macro or a static array."""
    a = np.asarray(value, dtype=float)
    if name == "RB_REF_KIND":
        return f"#define {name} {int(value)}"
    if a.ndim == 0:
        return f"#define {name} ({_num(a)})" + (f"  /* {comment} */" if comment else "")
    return _array(name, a)


def _planned(numbers) -> tuple:
    """The law's numbers read from the plan (the extension's): a macro per number into the
    thread's plan pointer (the entry points set it: one build serves every law of its shape),
    and the plan vector, [its length, the numbers in order, row-major]."""
    lines = ["/* the law's numbers: read from its plan (hierlin.codegen.robust_kernel), whose pointer each entry",
             "   point sets for the calling thread */",
             "static __thread const double *rb_plan;"]
    chunks, off = [], 1
    for name, value, comment in numbers:
        a = np.asarray(value, dtype=float)
        note = f"  /* {comment} */" if comment else ""
        if name == "RB_REF_KIND":
            lines.append(f"#define {name} ((int)rb_plan[{off}]){note}")
        elif a.ndim == 0:
            lines.append(f"#define {name} (rb_plan[{off}]){note}")
        elif a.ndim == 1:
            lines.append(f"#define {name} (rb_plan + {off})")
        else:
            lines.append(f"#define {name} ((const double (*)[{a.shape[1]}])(rb_plan + {off}))")
        if np.isnan(a).any():
            raise InvalidInputError(f"a constant of the robust law is NaN ({name}); the law cannot be built")
        chunks.append(a.ravel())
        off += a.size
    fixed = off - np.asarray(numbers[-1][1]).size   # RB_RP comes last: its length is the reference's
    lines.append(f"#define RB_PLAN_FIXED {fixed}  /* the plan's entries before RB_RP: this shape's */")
    vector = np.concatenate([[float(off)], *chunks])
    return lines, vector


def export_robust_c99(law, folder, *, name: str = "hierlin") -> tuple:
    """Write ``{name}.c`` and ``{name}.h``: the robust law's sampled-data step as dependency-free
    C99 (only <math.h>; no allocation, no globals, reentrant) with its state in a caller-owned
    struct::

        struct {name}_robust_state s;
        {name}_robust_reset(&s);                       /* before a run */
        rc = {name}_robust_step(&s, t, x, u);          /* once per control instant */

    ``{name}_robust_step`` does what :meth:`RobustController.control_unchecked` does at the
    control instant t with the measured state x (the measurement filter, the prediction
    through the measurement delay, the estimate with its window and corrections, the integral
    action with its window and hysteresis, the Simpson average over the predicted period with
    the loop's limits): same protocol (instants in increasing time at the law's rate; an
    instant not one period after the last restarts the filter's, the estimate's and the delay's
    history), same u (to rounding: ``tests/test_robust_c99.py``). The sizes are fixed at export
    (the estimate's window and the delay's input history are arrays in the struct). The same C
    flies the law itself where it is built with ``backend="auto"``
    (:mod:`hierlin.codegen.robust_kernel`).

    Return codes (macros ``{NAME}_...`` in the header): 0, u written; -1 t or x not finite
    (nothing changed); ``{NAME}_NOT_INCREASING`` (-3) t not after the last instant (nothing
    changed); l + 1 layer l singular, 100 + l a non-finite value in layer l, 102 u not finite,
    93 an input beyond the paper law's bound — the kernel's codes as the static export
    (:func:`~hierlin.codegen.c_kernel.export_c99`) returns them, where the Python law raises
    SingularStateError; u is then left untouched and the state is not usable (reset it).

    Parameters
    ----------
    law : RobustController
        The law (:func:`hierlin.robust_controller`); its model must be a
        :class:`~hierlin.quadload.model.QuadLoad` (the prediction is the quad-load's C) and its
        reference must have a C form.
    folder : str or Path
        Where the two files are written (created if missing).
    name : str
        Base name of the files and prefix of the C names: a C identifier.

    Returns
    -------
    (Path, Path)
        The ``.c`` and ``.h`` files.
    """
    header, body = robust_c_sources(law, name=name)
    return write_export(export_folder(folder), name, header, body)
