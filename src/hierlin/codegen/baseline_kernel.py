"""The baselines compiled: the geometric controller and the hover LQR written as SymEngine
expressions, the reference's flatness map included (:func:`hierlin.quadload.flatness.flat_map`
evaluated on symbols), common subexpressions eliminated, printed to C with
:func:`hierlin.codegen.c_kernel.c_expression` and built into a cached CPython extension
(:func:`hierlin.codegen.build.build_extension`).

Symbols, in the order of the argument vector ``a`` of the generated ``{prefix}_exprs(a, out)``:

* the state (:data:`hierlin.quadload.model.STATE_NAMES`);
* the reference jet ``r{k}_{c}``, the k-th time derivative of column c of
  (x_d, y_d, z_d, psi_d), k = 0..K (K = 6 for the geometric controller and the feed-forward
  LQR, 2 for the plain LQR), as ``hl_reference`` writes it (:mod:`hierlin.references.c_form`);
* the vehicle's constants ``g, m_B, m_L, l, J_B11 .. J_B33`` (:func:`model_vector`);
* the gains (:data:`GEOMETRIC_GAINS`; for the LQR the 4 x 16 matrix K row by row).

Vehicle and gains are runtime parameters: one extension per law serves every vehicle and
every tuning, and nothing is rebuilt when they change.

The C entry point of each law (printed by :func:`baseline_c_source`; another extension
includes it after :func:`hierlin.codegen.abi.c_source`,
:func:`hierlin.codegen.c_kernel.reference_c_source` with prefix ``hl`` and, once for all laws,
:func:`chart_c_source`; each law with its own prefix)::

    static int {prefix}(double t, const double *x, const ctx_t *s, double *u);

``x[19]`` the state (not checked: call ``check_state(x, s)`` first where it is not known to be
valid), ``s`` the parsed ctx (:func:`hierlin.codegen.abi.pack_ctx` with the reference's C form,
the vehicle's constants as P and the gains as F), ``u[4]`` the output [f, M1, M2, M3]. Returns
0; ``HL_STATUS_NO_REFERENCE`` for a reference without a C form; ``HL_STATUS_SINGULAR_LAYER``
where the reference's flatness map is singular at t (the conditions and the thresholds of
:func:`hierlin.quadload.flatness.flat_to_state`); ``HL_STATUS_NONFINITE_LAYER`` where u is
not finite. The Python side answers every refusal by the Python formulas, which name it.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from importlib import resources

import numpy as np
import symengine as se

from hierlin.codegen import abi
from hierlin.codegen.build import build_extension, cache_key
from hierlin.codegen.c_kernel import SYMBOL_PREFIX, c_expression, reference_c_source
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import SINGULAR_EPS, flat_map
from hierlin.quadload.model import STATE_NAMES
from hierlin.quadload.state import quat_to_rot

__all__ = ["LAWS", "GEOMETRIC_GAINS", "BaselineExpressions", "baseline_expressions", "baseline_c_source",
           "chart_c_source", "extension_source", "build_baseline", "model_vector", "BASELINE_REVISION"]

#: Bump when the generated C changes for the same expressions (part of the cache key).
BASELINE_REVISION = 1
#: The compiled laws: the geometric controller, the plain hover LQR, the hover LQR with the
#: flatness feed-forward.
LAWS = ("geometric", "hover_lqr", "hover_lqr_ff")
#: The geometric controller's gains in the order of the ctx: k_x, k_v, k_q, k_w, k_R (3), k_W (3).
GEOMETRIC_GAINS = ("k_x", "k_v", "k_q", "k_w", "k_R1", "k_R2", "k_R3", "k_W1", "k_W2", "k_W3")
_PARAM_NAMES = ("g", "m_B", "m_L", "l") + tuple(f"J_B{i}{j}" for i in range(1, 4) for j in range(1, 4))
_N_LQR_GAINS = 4 * 16


def model_vector(params) -> np.ndarray:
    """The vehicle's constants in the order of the generated code: [g, m_B, m_L, l, J_B row by row].

    Parameters
    ----------
    params : QuadLoadParams

    Returns
    -------
    numpy.ndarray, (13,)
    """
    return np.concatenate([[params.g, params.m_B, params.m_L, params.l], np.asarray(params.J, dtype=float).ravel()])


@dataclass(frozen=True)
class BaselineExpressions:
    """One law as expressions of its arguments.

    Attributes
    ----------
    law : str
        One of :data:`LAWS`.
    args : tuple of str
        The argument names, in the order of ``a`` (module docstring).
    outputs : tuple
        SymEngine expressions; their meaning depends on the law (see ``baseline.c``).
    ref_order : int
        Highest reference derivative K.
    n_gains : int
        Entries of the gain block F of the ctx.
    n_checks : int
        Trailing outputs that are the flatness map's singular conditions (value, scale).
    """

    law: str
    args: tuple
    outputs: tuple
    ref_order: int
    n_gains: int
    n_checks: int


def _check_law(law) -> None:
    if law not in LAWS:
        raise InvalidInputError(f"law must be one of {', '.join(LAWS)}; got {law!r}")


def _expr(v):
    """A SymEngine expression from a value of the map (0-d object arrays included)."""
    v = np.asarray(v)
    return se.sympify(v.item() if v.ndim == 0 else v)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _scale(c, a):
    return [c * ai for ai in a]


def _add(*vs):
    return [sum(parts) for parts in zip(*vs)]


def _matvec(M, v):
    return [_dot(row, v) for row in M]


def _transpose(M):
    return [[M[j][i] for j in range(3)] for i in range(3)]


def _matmul(A, B):
    Bt = _transpose(B)
    return [[_dot(A[i], Bt[j]) for j in range(3)] for i in range(3)]


def _symbols():
    x = [se.Symbol(n) for n in STATE_NAMES]
    params = [se.Symbol(n) for n in _PARAM_NAMES]
    return x, params


def _reference_symbols(K: int):
    return [[se.Symbol(f"r{k}_{c}") for c in range(4)] for k in range(K + 1)]


def _flat(r, params):
    g, m_B, m_L, l = params[:4]
    J = np.array(params[4:], dtype=object).reshape(3, 3)
    XL = np.array([row[:3] for row in r[:7]], dtype=object)
    PS = np.array([r[k][3] for k in range(3)], dtype=object)
    return flat_map(XL, PS, g, m_B, m_L, l, J)


def _checks(fj, params):
    """The singular conditions of the flatness map as (value, scale) pairs, in the order and
    with the scales of :func:`hierlin.quadload.flatness.flat_to_state`."""
    g, m_B, m_L = params[:3]
    return [_expr(fj.A_norm.value()), g, _expr(fj.f.value()), (m_B + m_L) * g,
            _expr(fj.R[2][2].value()), se.Integer(1), _expr(fj.n_b3_norm.value()), se.Integer(1)]


def _geometric(x, r, params, gains):
    """The geometric controller (:class:`hierlin.control.baselines.GeometricController`) as
    expressions: outputs [f, M1, M2, M3] and the flatness checks."""
    g, m_B, m_L, l = params[:4]
    J = [params[4:7], params[7:10], params[10:13]]
    k_x, k_v, k_q, k_w = gains[:4]
    k_R, k_W = gains[4:7], gains[7:10]
    fj = _flat(r, params)
    R = quat_to_rot(*x[0:4])
    W, xL, vL, p, w = x[4:7], x[7:10], x[10:13], x[13:16], x[16:19]
    pdot = _cross(w, p)
    e3 = [0, 0, 1]
    # load position on R^3
    A = _add(_scale(-k_x, _add(xL, _scale(-1, r[0][:3]))), _scale(-k_v, _add(vL, _scale(-1, r[1][:3]))),
             _scale(m_B + m_L, _add(r[2][:3], _scale(g, e3))), _scale(m_B * l * _dot(pdot, pdot), p))
    p_c = _scale(-1 / se.sqrt(_dot(A, A)), A)
    pc_d = [_expr(c.derivative().value()) for c in fj.p]
    pc_dd = [_expr(c.derivative().derivative().value()) for c in fj.p]
    # cable attitude on S^2
    e_p = _cross(p, _cross(p, p_c))
    e_pd = _add(pdot, _scale(-1, _cross(_cross(p_c, pc_d), p)))
    F_pd = _add(_scale(-k_q, e_p), _scale(-k_w, e_pd))
    F_ff = _add(_scale(m_B * l * _dot(p, _cross(p_c, pc_d)), _cross(p, pdot)),
                _scale(m_B * l, _cross(_cross(p_c, pc_dd), p)))
    F = _add(_scale(_dot(A, p), p), _scale(-1, F_pd), _scale(-1, F_ff))
    f = _dot(F, [R[0][2], R[1][2], R[2][2]])
    # quadrotor attitude on SO(3)
    b3 = _scale(1 / se.sqrt(_dot(F, F)), F)
    psi = r[0][3]
    nb = _cross([-se.sin(psi), se.cos(psi), 0], b3)
    b1 = _scale(1 / se.sqrt(_dot(nb, nb)), nb)
    b2 = _cross(b3, b1)
    Rc = [[b1[i], b2[i], b3[i]] for i in range(3)]
    W_c = [_expr(c.value()) for c in fj.Omega]
    Wd_c = [_expr(c.derivative().value()) for c in fj.Omega]
    RcR, RtRc = _matmul(_transpose(Rc), R), _matmul(_transpose(R), Rc)
    e_R = [(RcR[2][1] - RtRc[2][1]) / 2, (RcR[0][2] - RtRc[0][2]) / 2, (RcR[1][0] - RtRc[1][0]) / 2]
    RW_c, RWd_c = _matvec(RtRc, W_c), _matvec(RtRc, Wd_c)
    e_W = _add(W, _scale(-1, RW_c))
    M = _add([-k_R[i] * e_R[i] - k_W[i] * e_W[i] for i in range(3)], _cross(W, _matvec(J, W)),
             _scale(-1, _matvec(J, _add(_cross(W, RW_c), _scale(-1, RWd_c)))))
    return [f] + M + _checks(fj, params)


def _hover_lqr(x, r, params, feedforward: bool):
    """The hover LQR (:class:`hierlin.control.baselines.HoverLQR`) before its gain: outputs
    [attitude (4 or 9), the other 13 coordinates of delta, u_0 (4)] (+ the flatness checks
    with the feed-forward). The C computes theta = log of the attitude error and
    u = u_0 - K delta. Without feed-forward the attitude is the quaternion q_psi^-1 q of the
    reference yaw; with it, the reference attitude R_r (9 entries, row by row) whose quaternion
    the C takes (Shepperd's method, as :func:`hierlin.quadload.state.rot_to_quat`)."""
    g, m_B, m_L = params[:3]
    q, W, xL, vL, p, w = x[0:4], x[4:7], x[7:10], x[10:13], x[13:16], x[16:19]
    if not feedforward:
        c, s = se.cos(r[0][3] / 2), se.sin(r[0][3] / 2)  # q_y = (c, 0, 0, -s) times q
        att = [c * q[0] + s * q[3], c * q[1] + s * q[2], c * q[2] - s * q[1], c * q[3] - s * q[0]]
        rest = W + _add(xL, _scale(-1, r[0][:3])) + _add(vL, _scale(-1, r[1][:3])) + p[0:2] + w[0:2]
        u0 = [(m_B + m_L) * g + (m_B + m_L) * r[2][2], 0, 0, 0]
        return att + rest + u0
    fj = _flat(r, params)
    Rr = [[_expr(fj.R[j][i].value()) for j in range(3)] for i in range(3)]
    Wr = [_expr(c.value()) for c in fj.Omega]
    pr = [_expr(c.value()) for c in fj.p]
    pdr = [_expr(c.derivative().value()) for c in fj.p]
    wr = _cross(pr, pdr)
    rest = (_add(W, _scale(-1, Wr)) + _add(xL, _scale(-1, r[0][:3])) + _add(vL, _scale(-1, r[1][:3]))
            + _add(p[0:2], _scale(-1, pr[0:2])) + _add(w[0:2], _scale(-1, wr[0:2])))
    u0 = [_expr(fj.f.value())] + [_expr(m) for m in fj.M]
    return [e for row in Rr for e in row] + rest + u0 + _checks(fj, params)


def baseline_expressions(law: str) -> BaselineExpressions:
    """The expressions of one compiled law.

    Parameters
    ----------
    law : str
        One of :data:`LAWS`.

    Returns
    -------
    BaselineExpressions
    """
    _check_law(law)
    K = 2 if law == "hover_lqr" else 6
    x, params = _symbols()
    r = _reference_symbols(K)
    if law == "geometric":
        gains = [se.Symbol(n) for n in GEOMETRIC_GAINS]
        outputs, n_gains, n_checks = _geometric(x, r, params, gains), len(GEOMETRIC_GAINS), 8
    else:
        ff = law == "hover_lqr_ff"
        outputs, n_gains, n_checks = _hover_lqr(x, r, params, ff), _N_LQR_GAINS, 8 if ff else 0
    args = tuple(STATE_NAMES) + tuple(f"r{k}_{c}" for k in range(K + 1) for c in range(4)) + _PARAM_NAMES
    if law == "geometric":
        args += GEOMETRIC_GAINS
    return BaselineExpressions(law=law, args=args, outputs=tuple(se.sympify(e) for e in outputs),
                               ref_order=K, n_gains=n_gains, n_checks=n_checks)


def chart_c_source() -> str:
    """``baseline_chart.c`` (package data): the hover LQR's chart in C (the quaternion of a
    rotation matrix, the product and the logarithm of quaternions, ``hb_lqr_input``), included
    once by an extension that holds compiled baselines.

    Returns
    -------
    str
    """
    return resources.files("hierlin.codegen").joinpath("baseline_chart.c").read_text(encoding="utf-8")


def template() -> str:
    """``baseline.c`` (package data): the extension around a compiled baseline, with its
    @NAME@ placeholders."""
    return resources.files("hierlin.codegen").joinpath("baseline.c").read_text(encoding="utf-8")


def baseline_c_source(ex: BaselineExpressions, prefix: str | None = None) -> str:
    """C of ``static int {prefix}(t, x, s, u)`` (module docstring) and its expression function.

    Parameters
    ----------
    ex : BaselineExpressions
    prefix : str, optional
        Name of the entry point (default ``hb_`` + the law).

    Returns
    -------
    (str, int)
        The C source and the operations of the expressions after CSE.
    """
    prefix = prefix or f"hb_{ex.law}"
    replacements, reduced = se.cse(list(ex.outputs))
    n_ops = int(sum(se.count_ops(e) for _, e in replacements) + sum(se.count_ops(e) for e in reduced))
    K = ex.ref_order
    n_state, n_ref = len(STATE_NAMES), 4 * (K + 1)
    body = [f"    w[{str(s)[1:]}] = {c_expression(e)};" for s, e in replacements]
    body += [f"    out[{i}] = {c_expression(e)};" for i, e in enumerate(reduced)]
    text = "\n".join(body)
    body = [f"    const double {SYMBOL_PREFIX}{n} = a[{i}];" for i, n in enumerate(ex.args)
            if re.search(rf"\b{SYMBOL_PREFIX}{n}\b", text)] + body
    n_out, n_args = len(reduced), len(ex.args)
    lines = [f"/* {ex.law}: {n_ops} operations after CSE (generated by hierlin/codegen/baseline_kernel.py) */",
             f"static void {prefix}_exprs(const double *restrict a, double *restrict out)", "{",
             f"    double w[{max(1, len(replacements))}];", "    (void)w;", *body, "}", "",
             f"static int {prefix}(double t, const double *restrict x, const ctx_t *restrict s, double *restrict u)",
             "{",
             f"    double a[{n_args}], out[{n_out}];",
             "    int i;",
             "    if (s->kind == HL_REF_JET_FROM_PYTHON) return HL_STATUS_NO_REFERENCE;",
             f"    for (i = 0; i < {n_state}; i++) a[i] = x[i];",
             f"    hl_reference(s->kind, s->rp, t, {K}, a + {n_state});",
             f"    for (i = 0; i < {len(_PARAM_NAMES)}; i++) a[{n_state + n_ref} + i] = s->P[i];"]
    if ex.law == "geometric":
        lines.append(f"    for (i = 0; i < {ex.n_gains}; i++) a[{n_state + n_ref + len(_PARAM_NAMES)} + i] = s->F[i];")
    lines.append(f"    {prefix}_exprs(a, out);")
    c0 = n_out - ex.n_checks
    for k in range(ex.n_checks // 2):
        lines.append(f"    if (!(fabs(out[{c0 + 2 * k}]) > {SINGULAR_EPS!r} * out[{c0 + 2 * k + 1}])) "
                     "return HL_STATUS_SINGULAR_LAYER;")
    if ex.law == "geometric":
        lines.append("    for (i = 0; i < 4; i++) u[i] = out[i];")
    else:
        att = 9 if ex.law == "hover_lqr_ff" else 4
        lines.append(f"    hb_lqr_input(x, out, {att}, s->F, u);")
    lines += ["    for (i = 0; i < 4; i++) if (!isfinite(u[i])) return HL_STATUS_NONFINITE_LAYER;",
              "    return input_bound(u, s);", "}", ""]
    return "\n".join(lines), n_ops


def extension_source(law: str, modname: str) -> str:
    """C source of the extension ``modname`` of one law: ``baseline.c`` with the ABI, the
    references' C forms and the law (:func:`baseline_c_source`) filled in.

    Parameters
    ----------
    law : str
        One of :data:`LAWS`.
    modname : str
        The extension module's name.

    Returns
    -------
    str
    """
    ex = baseline_expressions(law)
    kernel, n_ops = baseline_c_source(ex, "hb_law")
    src = template()
    for key, val in (("@ABI@", abi.c_source()), ("@NP@", str(len(_PARAM_NAMES))), ("@NXI@", str(ex.n_gains)),
                     ("@REFERENCE@", reference_c_source("hl")), ("@CHART@", chart_c_source()),
                     ("@KERNEL@", kernel), ("@NOPS@", str(n_ops)),
                     ("@MODNAME@", modname)):
        src = src.replace(key, val)
    return src


def _key(law: str) -> str:
    h = hashlib.sha256((template() + chart_c_source()).encode())
    h.update(repr(_PARAM_NAMES).encode())
    return cache_key({"baseline": law, "revision": BASELINE_REVISION, "template": h.hexdigest()[:16],
                      "flatness": _source_digest()})


def _source_digest() -> str:
    """SHA-256 of the modules the generated C comes from (this one, the C printer, the
    flatness map, the state helpers): an edit to them changes the key."""
    h = hashlib.sha256()
    for mod in ("hierlin.codegen.baseline_kernel", "hierlin.codegen.c_kernel", "hierlin.quadload.flatness",
                "hierlin.quadload.state"):
        pkg, name = mod.rsplit(".", 1)
        h.update(resources.files(pkg).joinpath(name + ".py").read_bytes())
    return h.hexdigest()[:16]


def build_baseline(law: str):
    """The extension of one law, from the cache or built (seconds on a miss).

    Parameters
    ----------
    law : str
        One of :data:`LAWS`.

    Returns
    -------
    module
        With ``control(t, x, u, ctx, check)`` and ``control_batch(T, X, U, ctx, check)``.

    Raises
    ------
    KernelBuildError
        No C compiler, an unusable cache folder or a failed build (the message says which).
    """
    _check_law(law)
    module, _ = build_extension(_key(law), lambda modname: extension_source(law, modname),
                                extra_meta={"baseline": law})
    return module
