"""C99 code generation for the linearizing controllers.

Per layer the kernel needs the xi chains, the decoupling matrix and the drift terms. Chains and
drift terms come from Taylor-mode arithmetic on the layer's drift (:mod:`hierlin.codegen.taylor`: the
same numbers as the engine's nested Lie derivatives, at a fraction of the operations) wherever
the output and the drift use only arithmetic, powers, sin, cos and exp; the rest (the
decoupling matrix, outputs such as the yaw angle with atan2) are the engine's expressions. Both go through
common-subexpression elimination and are printed as straight-line C, split into
chunks of a few hundred statements (one function each: the compiler's register allocator is
quadratic in the size of a function, and chunks cut the build from ~5 s to ~1.5 s at the same
speed). Around them: the argument assembly (state, reference jet, jets of earlier virtual
inputs), eq. (13) for those jets, v = F xi, and the numeric solve of beta u = v - b by Gaussian
elimination with partial pivoting (never a symbolic inverse).

The same kernel serves the Python extension (:mod:`hierlin.codegen.build`) and the dependency-free
export of ``hierlin codegen`` (:func:`export_c99`): no allocation, no globals, only <math.h>.
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import symengine as se

from hierlin._util import ObjectMemo, write_text_atomic
from hierlin._version import __version__
from hierlin.codegen.abi import MAX_LAYERS, KernelStatus
from hierlin.codegen.taylor import TaylorUnsupported, taylor_program
from hierlin.constraints import STATE_MAX
from hierlin.engine.symbolic import parse_signal
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.references.c_form import ReferenceKind
from hierlin.quadload.model import STATE_NAMES as QUADLOAD_STATE_NAMES, control_affine_fields, force_fields

__all__ = ["KernelSpec", "kernel_spec", "kernel_source", "batch_kernel_source", "reference_c_source", "atan2_source",
           "reference_template", "dynamics_c_source", "quadload_plant_c_source", "flight_template", "flight_loop_template", "plant_template", "rk4_source",
           "c_expression", "export_c99", "export_folder", "write_export", "taylor_enabled",
           "KERNEL_REVISION", "LANES", "SYMBOL_PREFIX"]

_TEMP = re.compile(r"x(\d+)")
_CALL = re.compile(r"\b(sqrt|pow|atan2|sin|cos|tan|exp|log|fabs)\(")
CHUNK = 150
#: States per call of the batch kernel (GCC vector type of 8 doubles: one AVX-512 register,
#: two AVX2 registers, four SSE2 registers, whatever the CPU has).
LANES = 8
#: Bump when the generated kernel changes for the same expressions (part of every cache key).
KERNEL_REVISION = 14


@dataclass(frozen=True)
class KernelSpec:
    """Everything the C kernel needs to know about a controller (gains excluded)."""

    n_states: int
    n_inputs: int
    ref_order: int
    layers: tuple   # per layer: dict(n_out=..., args=..., sources=..., degrees=..., m=..., inputs=..., first=...,
                    #                 taylor=TaylorProgram or None, taylor_out={out index: text},
                    #                 cse=(indices of the symbolic outputs, replacements, reduced))
    n_outputs: int
    vjet_orders: tuple  # per output: highest v-jet order used (-1: none)
    periodic: dict
    degrees: tuple      # per output

    @property
    def n_xi(self) -> int:
        return int(sum(self.degrees))

    @property
    def n_operations(self) -> int:
        """Arithmetic operations of one evaluation of the generated layer code (Taylor
        statements plus the symbolic part after CSE; the small numeric solve not counted)."""
        total = 0
        for layer in self.layers:
            total += layer["taylor"].n_operations if layer["taylor"] is not None else 0
            _, repl, red = layer["cse"]
            total += int(sum(se.count_ops(e) for _, e in repl) + sum(se.count_ops(e) for e in red))
        return total


def _taylor_outputs(layer, system, args) -> tuple:
    """The layer's chains and drift terms by Taylor mode, for the outputs it supports:
    (program or None, {index in the layer's output vector: text})."""
    if not layer.drift or not taylor_enabled():
        return None, {}
    available: dict = {}
    for a in args:
        parsed = parse_signal(a)
        if parsed:
            available[parsed[0]] = max(available.get(parsed[0], -1), parsed[1])
    chosen = []
    for j, (chain, r) in enumerate(zip(layer.xi, layer.relative_degrees)):
        try:
            prog = taylor_program(layer.drift, system.states, [chain[0]], [r], available, SYMBOL_PREFIX)
        except TaylorUnsupported:
            continue
        if set(prog.arg_names) <= set(args):
            chosen.append(j)
    if not chosen:
        return None, {}
    prog = taylor_program(layer.drift, system.states, [layer.xi[j][0] for j in chosen],
                          [layer.relative_degrees[j] for j in chosen], available, SYMBOL_PREFIX)
    degrees = layer.relative_degrees
    m = len(degrees)
    xi_off = np.concatenate([[0], np.cumsum(degrees)]).astype(int)
    b_off = int(xi_off[-1]) + m * m
    mapping = {}
    for j, chain in zip(chosen, prog.outputs):
        for k in range(degrees[j]):
            mapping[int(xi_off[j]) + k] = chain[k]
        mapping[b_off + j] = chain[degrees[j]]
    return prog, mapping


def taylor_enabled() -> bool:
    """Taylor-mode chains in the compiled kernels (default); ``HIERLIN_TAYLOR=0`` keeps the
    engine's symbolic chains (for comparisons)."""
    return os.environ.get("HIERLIN_TAYLOR", "1") != "0"


def kernel_spec(lin, law: dict, periodic: dict, vjet_orders: tuple, ref_order: int) -> KernelSpec:
    """Collect the kernel's inputs: the engine's expressions (``lin``) and the numeric plan
    (``law``, see ``hierlin.control.linearizing._law_data``)."""
    if len(law["layers"]) > MAX_LAYERS:
        raise InvalidInputError(f"the compiled kernel supports at most {MAX_LAYERS} layers (its status codes "
                                f"carry the layer index); got {len(law['layers'])}")
    layers = []
    for entry, layer in zip(law["layers"], lin.layers):
        exprs = [e for chain in layer.xi for e in chain]
        exprs += [e for row in layer.beta for e in row]
        exprs += list(layer.b)
        args = tuple(entry["arg_names"])
        prog, mapping = _taylor_outputs(layer, lin.system, args)
        # CSE once for the one-state kernel, the batch kernel and the operation count
        sym_index = [i for i in range(len(exprs)) if i not in mapping]
        replacements, reduced = se.cse([exprs[i] for i in sym_index]) if sym_index else ([], [])
        layers.append(dict(n_out=len(exprs), args=args, cse=(sym_index, replacements, reduced),
                           sources=tuple(tuple(s) for s in entry["sources"]),
                           degrees=tuple(entry["degrees"]), m=entry["m"],
                           inputs=tuple(entry["input_indices"]), first=entry["first"],
                           taylor=prog, taylor_out=mapping))
    degrees = tuple(r for entry in law["layers"] for r in entry["degrees"])
    return KernelSpec(n_states=law["n_states"], n_inputs=law["n_inputs"], ref_order=ref_order,
                      layers=tuple(layers), n_outputs=len(degrees), vjet_orders=tuple(vjet_orders),
                      periodic=dict(periodic), degrees=degrees)


_FUNCS = {"atan2": "atan2", "sin": "sin", "cos": "cos", "tan": "tan", "log": "log", "Abs": "fabs"}


#: User symbols (states, inputs, signal jets) in generated C carry this prefix, so that no name
#: (a state called x, u, a, w, out, ...) can meet the generated code's own identifiers.
SYMBOL_PREFIX = "s_"


def c_expression(expr) -> str:
    """C text of a SymEngine expression: CSE temporaries ``x12`` become ``w[12]``, other
    symbols get :data:`SYMBOL_PREFIX`, numbers are
    printed to 17 significant digits (SymEngine's own printer rounds rationals to 15), integer
    powers are products, and the only calls are sqrt, pow, atan2, sin, cos, tan, exp, log,
    fabs (so the same text also compiles for the vector type of the batch kernel)."""
    e = expr
    if isinstance(e, se.Symbol):
        name = str(e)
        m = _TEMP.fullmatch(name)
        return f"w[{m.group(1)}]" if m else SYMBOL_PREFIX + name
    if e.is_Number:
        v = float(e)
        return f"({v!r})" if v < 0 else repr(v)
    if e == se.pi:
        return repr(np.pi)
    if e == se.E:
        return repr(np.e)
    if isinstance(e, se.Add):
        return "(" + " + ".join(c_expression(a) for a in e.args) + ")"
    if isinstance(e, se.Mul):
        num, den = [], []
        for a in e.args:
            if isinstance(a, se.Pow) and a.args[1].is_Number and float(a.args[1]) < 0:
                den.append(c_expression(se.Pow(a.args[0], -a.args[1])))
            else:
                num.append(c_expression(a))
        top = "*".join(num) if num else "1.0"
        return f"({top}/({'*'.join(den)}))" if den else f"({top})"
    if isinstance(e, se.Pow):
        base, ex = e.args
        if base == se.E:
            return f"exp({c_expression(ex)})"
        if ex.is_Number:
            alpha = float(ex)
            b = c_expression(base)
            if alpha == int(alpha) and 1 <= alpha <= 8:
                return "(" + "*".join([b] * int(alpha)) + ")"
            if alpha == int(alpha) and -8 <= alpha <= -1:
                return "(1.0/(" + "*".join([b] * int(-alpha)) + "))"
            if alpha == 0.5:
                return f"sqrt({b})"
            if alpha == -0.5:
                return f"(1.0/sqrt({b}))"
        return f"pow({c_expression(base)}, {c_expression(ex)})"
    fname = _FUNCS.get(type(e).__name__)
    if fname is not None:
        return f"{fname}(" + ", ".join(c_expression(a) for a in e.args) + ")"
    raise NotImplementedError(f"no C form for {type(e).__name__} ({e})")


def _layer_functions(li: int, layer: dict, vector: bool = False) -> tuple:
    """C of ``hl_layer{li}(a, out)``: the layer's outputs [xi chains, beta, b] from its
    arguments. ``vector=True``: the same statements over the GCC vector type ``hv`` (one lane
    per state, :data:`LANES` lanes), the functions called lane by lane (``hv_sqrt``, ...)."""
    taylor_out = layer["taylor_out"]
    n_out = layer["n_out"]
    sym_index, replacements, reduced = layer["cse"]
    args = layer["args"]
    T, sfx = ("hv", "_v") if vector else ("double", "")
    fix = _vector_calls if vector else (lambda text: _ATAN2.sub("hl_atan2(", text))
    names = [SYMBOL_PREFIX + a for a in args]
    unpack = [f"    const {T} {n} = a[{i}];" for i, n in enumerate(names)]
    # the unpacking of the arguments a text reads (a name is read where it is one of the text's
    # identifiers, what a search for it between word boundaries finds; one scan of the text)
    used = lambda text: (lambda idents: [line for n, line in zip(names, unpack) if n in idents])(
        set(_IDENT.findall(text)))
    chunks = []
    for k in range(0, len(replacements), CHUNK):
        stmts = "\n".join(f"    w[{str(s)[1:]}] = {fix(c_expression(e))};" for s, e in replacements[k:k + CHUNK])
        chunks.append((f"hl_l{li}_c{k // CHUNK}{sfx}", "w", stmts))
    prog = layer["taylor"]
    if prog is not None:
        for k in range(0, len(prog.statements), 2 * CHUNK):
            stmts = "\n".join(f"    tw[{i}] = {fix(rhs)};" for i, rhs in prog.statements[k:k + 2 * CHUNK])
            chunks.append((f"hl_l{li}_t{k // (2 * CHUNK)}{sfx}", "tw", stmts))
    out = []
    for name, arr, stmts in chunks:
        out.append(f"static void {name}(const {T} *restrict a, {T} *restrict {arr})\n{{\n"
                   + "\n".join(used(stmts)) + "\n" + stmts + "\n}\n")
    by_index = {i: c_expression(e) for i, e in zip(sym_index, reduced)}
    by_index.update(taylor_out)
    outs = [f"    out[{i}] = {fix(by_index[i])};" for i in range(n_out)]
    # each output right after the chunk that computes the last temporary it reads: a long
    # chain (the yaw's atan2) then overlaps the later chunks instead of ending the layer
    chunk_of = {int(str(sym)[1:]): k // CHUNK for k, (sym, _) in enumerate(replacements)}
    after = [len(chunks) if "tw[" in text else
             max((chunk_of[int(j)] + 1 for j in _TEMP_USE.findall(text)), default=0) for text in outs]
    nw = max(1, len(replacements))
    ntw = max(1, prog.n_temps if prog is not None else 0)
    calls = [f"    {name}(a, {arr});" for name, arr, _ in chunks]
    steps = [line for pos in range(len(chunks) + 1)
             for line in ([calls[pos - 1]] if pos else []) + [o for o, at in zip(outs, after) if at == pos]]
    body = (f"static void hl_layer{li}{sfx}(const {T} *restrict a, {T} *restrict out)\n{{\n"
            f"    {T} w[{nw}], tw[{ntw}];\n    (void)w; (void)tw;\n"
            + "\n".join(used("\n".join(outs))) + "\n" + "\n".join(steps) + "\n}\n")
    return "\n".join(out) + "\n" + body


_IDENT = re.compile(r"\b[A-Za-z_]\w*")
_ATAN2 = re.compile(r"\batan2\(")
_TEMP_USE = re.compile(r"\bw\[(\d+)\]")


def atan2_source() -> str:
    """``atan2.c`` (package data): ``hl_atan2`` for the one-state kernel and, where
    ``HL_ATAN2_LANES`` is defined, ``hv_atan2`` over the batch kernel's vector type, with the
    same bits lane by lane."""
    return resources.files("hierlin.codegen").joinpath("atan2.c").read_text(encoding="utf-8")


def _vector_calls(text: str) -> str:
    """The vector form of a right-hand side: calls lane by lane; a constant (no variable in
    it) broadcast to all lanes."""
    if all(_CALL.match(name + "(") for name in _IDENT.findall(text)):
        return f"(hv_zero + ({text}))"
    return _CALL.sub(lambda m: f"hv_{m.group(1)}(", text)


def kernel_source(spec: KernelSpec, *, prefix: str = "hl") -> str:
    """C source of ``static int {prefix}_kernel(x, ref, P, F, u, dets, xi, v)``.

    Arguments: ``x[n]`` the state; ``ref[(K+1)*4]`` the reference jet, row k = k-th derivative
    of (x_d, y_d, z_d, psi_d); ``P`` the eq. (13) matrices of every output, concatenated,
    ``P_j[k][i]`` = (F_j (A_j + B_j F_j)^k)[i]; ``F`` the gain rows, concatenated. Outputs:
    ``u[m]``, ``dets[L]`` (one determinant per layer), and, when not NULL, ``xi[sum r]`` and
    ``v[n_outputs]``. Returns a :class:`~hierlin.codegen.abi.KernelStatus` code: 0, or
    SINGULAR_LAYER + l (l + 1) when layer l's decoupling matrix is singular (zero or non-finite
    determinant), or NONFINITE_LAYER + l (100 + l) when layer l produced a non-finite value
    (l = number of layers: u).
    """
    return _KERNEL_SOURCES.get(spec, prefix, lambda: _kernel_source(spec, prefix))


#: kernel_source's texts per (spec, prefix): a spec is shared by the laws of one vehicle
#: (LinearizingController.kernel_spec), and every robust law's build key is its source's digest
_KERNEL_SOURCES = ObjectMemo()


def _kernel_source(spec: KernelSpec, prefix: str) -> str:
    parts = [_layer_functions(li, layer) for li, layer in enumerate(spec.layers)]
    if any("hl_atan2(" in part for part in parts):
        parts.insert(0, atan2_source())
    g = _glue(spec)
    lines = [f"static int {prefix}_kernel(const double *restrict x, const double *restrict ref,",
             "        const double *restrict P, const double *restrict F, double *restrict u,",
             "        double *restrict dets, double *restrict xi_out, double *restrict v_out)",
             "{",
             f"    double a[{g['max_args']}], out[{g['max_out']}], xi[{spec.n_xi}], v[{spec.n_outputs}];",
             f"    double vj[{g['n_vj']}];",
             "    int i, j, k;",
             "    (void)vj; (void)P; (void)i; (void)j; (void)k;"]
    fail = lambda text: _FAIL.sub(r"return \1;", text)
    for li in range(len(spec.layers)):
        lines += [fail(t) for t in g["assemble"][li]]
        lines.append(f"    hl_layer{li}(a, out);")
        lines += [fail(t) for t in g["consume"][li] + g["solve"][li]]
    lines.append(f"    if (xi_out) for (i = 0; i < {spec.n_xi}; i++) xi_out[i] = xi[i];")
    lines.append(f"    if (v_out) for (i = 0; i < {spec.n_outputs}; i++) v_out[i] = v[i];")
    lines += [fail(t) for t in g["tail"]]
    lines.append("    return 0;")
    lines.append("}")
    return "\n".join(parts) + "\n" + "\n".join(lines) + "\n"


_FAIL = re.compile(r"FAIL\(([^()]*)\)")
SINGULAR_LAYER, NONFINITE_LAYER = KernelStatus.SINGULAR_LAYER, KernelStatus.NONFINITE_LAYER


def _offsets(spec: KernelSpec) -> tuple:
    """Where each output's xi chain (xi_off), eq. (13) matrix (p_off) and v jet (vj_off) start
    in the kernel's xi, P and vj arrays."""
    xi_off = [0]
    for r in spec.degrees:
        xi_off.append(xi_off[-1] + r)
    p_off, vj_off = [0], [0]
    for r, K in zip(spec.degrees, spec.vjet_orders):
        p_off.append(p_off[-1] + (K + 1) * r)
        vj_off.append(vj_off[-1] + K + 1)
    return xi_off, p_off, vj_off


#: The consume step's names in the one-state kernel and in the batch kernel (vectors over lanes).
_SCALAR_NAMES = dict(xi="xi", out="out", v="v", vj="vj", floor="floor", zero="0.0")
_VECTOR_NAMES = dict(xi="xiv", out="outv", v="vv", vj="vjv", floor="hv_floor", zero="hv_zero")


def _consume(spec: KernelSpec, layer: dict, n: dict) -> list:
    """C of what follows a layer's outputs: its xi chains (the periodic ones wrapped), v = F xi
    and the v jets of eq. (13) — one text for the one-state kernel and the batch kernel, with
    the names ``n`` (:data:`_SCALAR_NAMES`, :data:`_VECTOR_NAMES`): the same operations in the
    same order."""
    xi_off, p_off, vj_off = _offsets(spec)
    xi, out, v, vj, floor, zero = n["xi"], n["out"], n["v"], n["vj"], n["floor"], n["zero"]
    lines, pos = [], 0
    for j, r in enumerate(layer["degrees"]):
        g = layer["first"] + j
        o = xi_off[g]
        lines.append(f"    for (i = 0; i < {r}; i++) {xi}[{o} + i] = {out}[{pos} + i];")
        period = spec.periodic.get(g)
        if period is not None:
            lines.append(f"    {xi}[{o}] -= {period!r} * {floor}({xi}[{o}] / {period!r} + 0.5);")
        lines.append(f"    {v}[{g}] = {zero}; for (i = 0; i < {r}; i++) {v}[{g}] += F[{o} + i] * {xi}[{o} + i];")
        K = spec.vjet_orders[g]
        if K >= 0:
            lines.append(f"    for (k = 0; k <= {K}; k++) {{ {vj}[{vj_off[g]} + k] = {zero}; "
                         f"for (i = 0; i < {r}; i++) {vj}[{vj_off[g]} + k] += P[{p_off[g]} + k * {r} + i] * {xi}[{o} + i]; }}")
        pos += r
    return lines


def _glue(spec: KernelSpec) -> dict:
    """The kernel's numeric glue around the layer functions, per layer: the argument assembly
    (state, reference jet, jets of earlier virtual inputs by eq. 13) and what consumes the
    outputs (xi, v = F xi, the v jets, the solve of beta u = v - b by Gaussian elimination with
    partial pivoting). Failures are written ``FAIL(code)``: a return in the one-state kernel, the
    end of the lane in the batch kernel."""
    _, _, vj_off = _offsets(spec)
    L = len(spec.layers)
    assemble, consume, solve = [], [], []
    for li, layer in enumerate(spec.layers):
        m = layer["m"]
        lines = [f"    /* layer {li + 1}: assemble arguments */",
                 f"    for (i = 0; i < {spec.n_states}; i++) a[i] = x[i];"]
        for s_i, (kind, c, k) in enumerate(layer["sources"]):
            pos = spec.n_states + s_i
            if kind == "ref":
                lines.append(f"    a[{pos}] = ref[{k * 4 + c}];")
            else:
                lines.append(f"    a[{pos}] = vj[{vj_off[c] + k}];")
        assemble.append(lines)
        lines = [f"    for (i = 0; i < {layer['n_out']}; i++) if (!isfinite(out[i])) FAIL({NONFINITE_LAYER.code(li)});"]
        lines += _consume(spec, layer, _SCALAR_NAMES)
        bpos = sum(layer["degrees"])
        rpos = bpos + m * m
        consume.append(lines)
        lines = []
        if m == 1:
            lines.append(f"    dets[{li}] = out[{bpos}];")
            lines.append(f"    if (dets[{li}] == 0.0) FAIL({SINGULAR_LAYER.code(li)});")
            lines.append(f"    u[{layer['inputs'][0]}] = (v[{layer['first']}] - out[{rpos}]) / out[{bpos}];")
        else:
            lines.append("    {")
            lines.append(f"        double M[{m}][{m + 1}], rpiv[{m}], det = 1.0, piv, f;")
            lines.append(f"        int p;")
            lines.append(f"        for (i = 0; i < {m}; i++) {{ for (j = 0; j < {m}; j++) M[i][j] = out[{bpos} + i * {m} + j]; "
                         f"M[i][{m}] = v[{layer['first']} + i] - out[{rpos} + i]; }}")
            lines.append(f"        for (k = 0; k < {m}; k++) {{")
            lines.append(f"            p = k; for (i = k + 1; i < {m}; i++) if (fabs(M[i][k]) > fabs(M[p][k])) p = i;")
            lines.append(f"            if (p != k) {{ for (j = 0; j <= {m}; j++) {{ f = M[k][j]; M[k][j] = M[p][j]; M[p][j] = f; }} det = -det; }}")
            lines.append("            piv = M[k][k]; det *= piv;")
            lines.append(f"            if (piv == 0.0) {{ dets[{li}] = 0.0; FAIL({SINGULAR_LAYER.code(li)}); }}")
            lines.append("            rpiv[k] = 1.0 / piv;  /* one division per pivot: divisions are the slow, serial part */")
            lines.append(f"            for (i = k + 1; i < {m}; i++) {{ f = M[i][k] * rpiv[k]; for (j = k; j <= {m}; j++) M[i][j] -= f * M[k][j]; }}")
            lines.append("        }")
            lines.append(f"        dets[{li}] = det;")
            lines.append(f"        if (!isfinite(det)) FAIL({SINGULAR_LAYER.code(li)});")
            lines.append(f"        for (i = {m} - 1; i >= 0; i--) {{ f = M[i][{m}]; for (j = i + 1; j < {m}; j++) f -= M[i][j] * M[j][{m}]; M[i][{m}] = f * rpiv[i]; }}")
            for j, inp in enumerate(layer["inputs"]):
                lines.append(f"        u[{inp}] = M[{j}][{m}];")
            lines.append("    }")
        solve.append(lines)
    tail = [f"    for (i = 0; i < {spec.n_inputs}; i++) if (!isfinite(u[i])) FAIL({NONFINITE_LAYER.code(L)});"]
    return dict(assemble=assemble, consume=consume, solve=solve, tail=tail, vj_off=vj_off,
                n_vj=max(1, vj_off[-1]), max_args=max(len(layer["args"]) for layer in spec.layers),
                max_out=max(layer["n_out"] for layer in spec.layers))


_VECTOR_PRELUDE = """
typedef double hv __attribute__((vector_size(8 * @LANES@)));
typedef long long hvi __attribute__((vector_size(8 * @LANES@)));
#define @PREFIX@_LANES @LANES@
static const hv hv_zero = {0};
static inline hv hv_sel(hvi m, hv a, hv b) { return (hv)(((hvi)a & m) | ((hvi)b & ~m)); }
static inline hvi hv_seli(hvi m, hvi a, hvi b) { return (a & m) | (b & ~m); }
static inline hv hv_abs(hv a) { return (hv)((hvi)a & 0x7fffffffffffffffLL); }
/* entry i of LANES rows, one row per lane (a gather: built from its lanes at once) */
static inline hv hv_rows(const double *const *p, long i) { return (hv){@ROWS@}; }
#define HV_MAP1(name, fn) static inline hv name(hv a) { hv r; int l; for (l = 0; l < @LANES@; l++) r[l] = fn(a[l]); return r; }
#define HV_MAP2(name, fn) static inline hv name(hv a, hv b) { hv r; int l; for (l = 0; l < @LANES@; l++) r[l] = fn(a[l], b[l]); return r; }
HV_MAP1(hv_sqrt, sqrt) HV_MAP1(hv_sin, sin) HV_MAP1(hv_cos, cos) HV_MAP1(hv_tan, tan)
HV_MAP1(hv_exp, exp) HV_MAP1(hv_log, log) HV_MAP1(hv_fabs, fabs) HV_MAP1(hv_floor, floor)
HV_MAP2(hv_pow, pow)
#define HL_ATAN2_LANES @LANES@
"""


def _vector_solve(m: int, bpos: int, rpos: int, first: int) -> list:
    """Gaussian elimination with partial pivoting over the lanes: beta = outv[bpos..], b =
    outv[rpos..], v = vv[first..]. Pivot choice and row swaps by masks (the same first-largest
    rule as the one-state kernel), then exactly its arithmetic: the same bits lane by lane.
    Leaves the solution in MV[j][m], the determinant in det and a zero-pivot flag in zp."""
    L = ["    {  /* the lanes' solve; closed after the loop that reads it */",
         f"    hv MV[{m}][{m + 1}], rp[{m}], piv, f, best, cand, tmp, det = hv_zero + 1.0;",
         "    hvi idx, gt, isr, zp = {0};"]
    for i in range(m):
        for j in range(m):
            L.append(f"    MV[{i}][{j}] = outv[{bpos + i * m + j}];")
        L.append(f"    MV[{i}][{m}] = vv[{first + i}] - outv[{rpos + i}];")
    for k in range(m):
        L.append(f"    idx = (hvi){{0}} + {k}; best = hv_abs(MV[{k}][{k}]);")
        for i in range(k + 1, m):
            L.append(f"    cand = hv_abs(MV[{i}][{k}]); gt = cand > best; "
                     f"idx = hv_seli(gt, (hvi){{0}} + {i}, idx); best = hv_sel(gt, cand, best);")
        for i in range(k + 1, m):
            L.append(f"    isr = idx == {i};")
            for j in range(m + 1):
                L.append(f"    tmp = MV[{k}][{j}]; MV[{k}][{j}] = hv_sel(isr, MV[{i}][{j}], tmp); "
                         f"MV[{i}][{j}] = hv_sel(isr, tmp, MV[{i}][{j}]);")
        if k + 1 < m:
            L.append(f"    det = hv_sel(idx != {k}, -det, det);")
        L.append(f"    piv = MV[{k}][{k}]; det = det * piv; zp |= piv == 0.0; rp[{k}] = 1.0 / piv;")
        for i in range(k + 1, m):
            L.append(f"    f = MV[{i}][{k}] * rp[{k}];")
            for j in range(k, m + 1):
                L.append(f"    MV[{i}][{j}] = MV[{i}][{j}] - f * MV[{k}][{j}];")
    for i in range(m - 1, -1, -1):
        L.append(f"    f = MV[{i}][{m}];")
        for j in range(i + 1, m):
            L.append(f"    f = f - MV[{i}][{j}] * MV[{j}][{m}];")
        L.append(f"    MV[{i}][{m}] = f * rp[{i}];")
    return L


def batch_kernel_source(spec: KernelSpec, *, prefix: str = "hl") -> str:
    """C (GCC vector extensions, for the Python extension only) of

    ``static void {prefix}_kernel_lanes(av, refv, P, F, us, dets, rc, xis)``: the kernel of
    :func:`kernel_source` for :data:`LANES` states at once. ``av`` (``{PREFIX}_KERNEL_ARGS``
    vectors) holds in ``av[i]``, i < n, entry i of the lanes' states (left as it is; the rest
    of ``av`` is the kernel's) and ``refv[4 k + c]`` entry (k, c) of their reference jets, one
    vector each; ``us[l]``, ``dets[l]`` point at lane l's outputs (``xis[l]``, when ``xis`` is not
    NULL, receives the lane's xi). ``rc[l]`` comes in as 0 (or a failure code: the lane's
    results are not written) and leaves as the lane's status.

    Everything runs over the vector type: the layer functions (their own, ``hl_layer{li}_v``),
    the argument assembly, the finiteness checks, xi with the periodic wrap, v = F xi, the
    eq. (13) jets of v, and the solves (one division for a one-input layer; the pivoted
    elimination with masks for several inputs) — the same operations in the same order as the
    one-state kernel, so the same bits lane by lane. Only the statuses and the stores of each
    lane's results go lane by lane. (Lanes that failed compute on: IEEE arithmetic does not
    trap, and their results are discarded.)"""
    W = LANES
    rows = ", ".join(f"p[{l}][i]" for l in range(W))
    parts = [_VECTOR_PRELUDE.replace("@LANES@", str(W)).replace("@PREFIX@", prefix).replace("@ROWS@", rows),
             atan2_source()]
    parts += [_layer_functions(li, layer, vector=True) for li, layer in enumerate(spec.layers)]
    g = _glue(spec)
    L = len(spec.layers)
    lines = [f"#define {prefix.upper()}_KERNEL_ARGS {g['max_args']}  /* entries of the kernel's av */",
             f"static void {prefix}_kernel_lanes(hv *restrict av, const hv *restrict refv,",
             "        const double *restrict P, const double *restrict F, double *const *us,",
             "        double *const *dets_l, int *rc, double *const *xis)",
             "{",
             f"    hv outv[{g['max_out']}], xiv[{spec.n_xi}], vv[{spec.n_outputs}], vjv[{g['n_vj']}], nf, uq;",
             "    int i, k, l;",
             "    (void)k; (void)uq; (void)P;"]
    lane_loop = [f"    for (l = 0; l < {W}; l++) {{",
                 "        double *u = us[l], *dets = dets_l[l];",
                 "        (void)u; (void)dets;",
                 "        if (rc[l]) continue;"]
    for li, layer in enumerate(spec.layers):
        m, last = layer["m"], li == L - 1
        lines.append(f"    /* layer {li + 1}: arguments (the state is in place), outputs, their finiteness */")
        for s_i, (kind, c, k) in enumerate(layer["sources"]):
            src = f"refv[{k * 4 + c}]" if kind == "ref" else f"vjv[{g['vj_off'][c] + k}]"
            lines.append(f"    av[{spec.n_states + s_i}] = {src};")
        lines.append(f"    hl_layer{li}_v(av, outv);")
        # 0 * y is 0 for finite y and NaN otherwise
        lines.append(f"    nf = hv_zero; for (i = 0; i < {layer['n_out']}; i++) nf += 0.0 * outv[i];")
        lines.append(f"    for (l = 0; l < {W}; l++) if (!rc[l] && nf[l] != 0.0) rc[l] = {NONFINITE_LAYER.code(li)};")
        lines.append("    /* xi, v = F xi and the v jets of eq. (13), as in the one-state kernel */")
        lines += _consume(spec, layer, _VECTOR_NAMES)
        bpos = sum(layer["degrees"])
        rpos = bpos + m * m
        if m == 1:
            lines.append(f"    uq = (vv[{layer['first']}] - outv[{rpos}]) / outv[{bpos}];")
            lines += lane_loop
            lines.append(f"        dets[{li}] = outv[{bpos}][l];")
            lines.append(f"        if (dets[{li}] == 0.0) {{ rc[l] = {SINGULAR_LAYER.code(li)}; continue; }}")
            lines.append(f"        u[{layer['inputs'][0]}] = uq[l];")
        else:
            lines += _vector_solve(m, bpos, rpos, layer["first"])
            lines += lane_loop
            lines.append(f"        if (zp[l]) {{ dets[{li}] = 0.0; rc[l] = {SINGULAR_LAYER.code(li)}; continue; }}")
            lines.append(f"        dets[{li}] = det[l];")
            lines.append(f"        if (!isfinite(det[l])) {{ rc[l] = {SINGULAR_LAYER.code(li)}; continue; }}")
            for j, inp in enumerate(layer["inputs"]):
                lines.append(f"        u[{inp}] = MV[{j}][{m}][l];")
        if last:
            lines.append(f"        for (i = 0; i < {spec.n_inputs}; i++) if (!isfinite(u[i])) break;")
            lines.append(f"        if (i < {spec.n_inputs}) {{ rc[l] = {NONFINITE_LAYER.code(L)}; continue; }}")
            lines.append(f"        if (xis) for (i = 0; i < {spec.n_xi}; i++) xis[l][i] = xiv[i][l];")
        lines.append("    }")
        if m > 1:
            lines.append("    }  /* the lanes' solve */")
    lines.append("}")
    return "\n".join(parts) + "\n" + "\n".join(lines) + "\n"


def reference_template() -> str:
    """``reference.c`` (package data): the C of the references' C forms, with its @NAME@
    placeholders."""
    return resources.files("hierlin.codegen").joinpath("reference.c").read_text(encoding="utf-8")


def reference_c_source(prefix: str = "hl") -> str:
    """C of ``static void {prefix}_reference(kind, rp, t, K, ref)``: the jet of a reference from
    its C form (:mod:`hierlin.references.c_form`), ref[4 k + c] = k-th derivative of column c,
    k = 0..K.

    Parameters
    ----------
    prefix : str
        Name prefix of the C function.

    Returns
    -------
    str
    """
    src = reference_template().replace("@PREFIX@", prefix)
    for kind in ReferenceKind:
        src = src.replace(f"@KIND_{kind.name}@", str(int(kind)))
    return src


def dynamics_c_source(system, n_inputs: int) -> str:
    """C of ``hl_dynamics(x, u, xdot)`` = f0(x) + sum_i g_i(x) u_i from the symbolic system,
    printed like the kernel (:func:`c_expression`).

    Parameters
    ----------
    system : ControlAffineSystem
        Its drift f0 and input fields g_i.
    n_inputs : int
        Number of inputs.

    Returns
    -------
    str
    """
    us = [se.Symbol(f"u_in{i}") for i in range(n_inputs)]
    exprs = [d + sum((g[k] * us[i] for i, g in enumerate(system.fields) if g[k] != 0), se.Integer(0))
             for k, d in enumerate(system.drift)]
    inputs = [(s, f"x[{i}]") for i, s in enumerate(system.states)] + [(s, f"u[{i}]") for i, s in enumerate(us)]
    return _straight_line("static void hl_dynamics(const double *restrict x, const double *restrict u, "
                          "double *restrict xdot)", inputs, exprs, "xdot")


def _straight_line(signature: str, inputs, exprs, out: str) -> str:
    """A C function ``signature`` that reads the symbols of ``inputs`` ((symbol, C value) pairs)
    and writes ``out[i]`` = exprs[i], after common-subexpression elimination."""
    rep, red = se.cse(list(exprs))
    lines = [signature, "{", f"    double w[{max(1, len(rep))}];", "    (void)w;"]
    lines += [f"    const double {SYMBOL_PREFIX}{s} = {v};" for s, v in inputs]
    lines += [f"    w[{str(s)[1:]}] = {c_expression(e)};" for s, e in rep]
    lines += [f"    {out}[{i}] = {c_expression(e)};" for i, e in enumerate(red)]
    lines.append("}")
    return "\n".join(lines) + "\n"


def _c_operand(v) -> str:
    """The C text of an operand of a traced operation: a traced value's name, or a Python number
    as a parenthesized double literal."""
    if isinstance(v, _Traced):
        return v.name
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"cannot trace {type(v).__name__}")
    return f"({float(v)!r})"


class _Traced:
    """A float64 of generated C: each arithmetic operation on it (with another one, or with a
    Python int or float) appends one C statement, in the order Python evaluates the
    expression, so that the C rounds exactly as Python's floats do (no reassociation, and the
    extension is built without contraction into fused multiply-adds)."""

    __slots__ = ("name", "lines")

    def __init__(self, name: str, lines: list):
        self.name, self.lines = name, lines

    def _emit(self, a, op, b):
        name = f"t{len(self.lines)}"
        self.lines.append(f"    const double {name} = {_c_operand(a)} {op} {_c_operand(b)};")
        return _Traced(name, self.lines)

    def __add__(self, o): return self._emit(self, "+", o)
    def __radd__(self, o): return self._emit(o, "+", self)
    def __sub__(self, o): return self._emit(self, "-", o)
    def __rsub__(self, o): return self._emit(o, "-", self)
    def __mul__(self, o): return self._emit(self, "*", o)
    def __rmul__(self, o): return self._emit(o, "*", self)
    def __truediv__(self, o): return self._emit(self, "/", o)
    def __rtruediv__(self, o): return self._emit(o, "/", self)

    def __neg__(self):
        name = f"t{len(self.lines)}"
        self.lines.append(f"    const double {name} = -{self.name};")
        return _Traced(name, self.lines)


def _traced_function(signature: str, build) -> str:
    """A C function ``signature`` whose body is traced from ``build(var, lines)``, which
    returns the components of ``xdot`` (``var(c_value)`` makes an input)."""
    lines: list = []
    var = lambda text: _Traced(text, lines)
    out = build(var, lines)
    body = [f"    xdot[{i}] = {_c_operand(v)};" for i, v in enumerate(out)]
    return "\n".join([signature, "{", *lines, *body, "}"]) + "\n"


def _nonzero(v) -> bool:
    """Whether a component is not the integer 0 that the fields write for "vanishes identically"."""
    return isinstance(v, _Traced) or not (isinstance(v, int) and v == 0)


def _sum_nonzero(terms):
    """The terms' sum in Python's order, without the identically-zero ones: a term 0 * u or a
    + 0 changes no value (u is finite where the plant is called; only the sign of a zero
    result could differ, and -0.0 == 0.0), so the C skips them (61 of the 76 products of
    f0 + g u)."""
    kept = [t for t in terms if _nonzero(t)]
    if not kept:
        return 0.0
    out = kept[0]
    for t in kept[1:]:
        out = out + t
    return out


@functools.lru_cache(maxsize=1)
def quadload_plant_c_source() -> str:
    """C of the quad-load plant with its parameters as runtime inputs, for the compiled flight
    (:mod:`hierlin.sim.flight`): ``hl_quadload(pp, x, u, xdot)`` = f0 + g u (as
    :meth:`QuadLoad.dynamics_unchecked` sums it) and ``hl_quadload_forced(pp, x, u, F, xdot)``,
    the same plus :meth:`QuadLoad.force_terms` of the external forces ``F = [F_L, F_B]`` (N,
    world). ``pp = [m_B, m_L, l, g, J (row-major), J^-1 (row-major)]``
    (:data:`hierlin.codegen.abi.FLIGHT_N_PARAMS` entries).

    Generated from the one owner of the equations, :func:`hierlin.quadload.model.control_affine_fields`
    and :func:`~hierlin.quadload.model.force_fields`, run on traced symbols (the constants
    among them): the C performs the Python floats' operations in their order, so it returns
    the Python model's numbers bit for bit.

    Returns
    -------
    str
    """
    def fields(var):
        pp = [var(f"pp[{i}]") for i in range(22)]
        J = np.array(pp[4:13], dtype=object).reshape(3, 3)
        Jinv = np.array(pp[13:22], dtype=object).reshape(3, 3)
        consts = (pp[0], pp[1], pp[2], pp[3], J, Jinv)
        xs = [var(f"x[{i}]") for i in range(len(QUADLOAD_STATE_NAMES))]
        us = [var(f"u[{i}]") for i in range(4)]
        f0, g = control_affine_fields(xs, constants=consts)
        return xs, consts, [_sum_nonzero([f0[i]] + [g[k][i] * us[k] if _nonzero(g[k][i]) else 0 for k in range(4)])
                            for i in range(len(xs))]

    def free(var, lines):
        return fields(var)[2]

    def forced(var, lines):
        xs, consts, out = fields(var)
        F = [var(f"F[{i}]") for i in range(6)]
        ext = force_fields(xs, F[0:3], F[3:6], consts)
        return [_sum_nonzero([o, e]) for o, e in zip(out, ext)]

    text = (_traced_function("static void hl_quadload(const double *restrict pp, const double *restrict x, "
                             "const double *restrict u, double *restrict xdot)", free)
            + _traced_function("static void hl_quadload_forced(const double *restrict pp, const double *restrict x, "
                               "const double *restrict u, const double *restrict F, double *restrict xdot)", forced))
    return text


def flight_template() -> str:
    """The compiled sample-and-hold flight of a linearizing law: ``flight.c`` (its hooks) and the
    loop every law shares, :func:`flight_loop_template` (package data)."""
    return resources.files("hierlin.codegen").joinpath("flight.c").read_text(encoding="utf-8") + flight_loop_template()


def flight_loop_template() -> str:
    """The sample-and-hold flight's loop, ``flight_loop.c`` (package data): one loop for every
    law, whose hooks the including extension defines before it (flight.c for the linearizing
    laws, robust_glue.c for the robust law)."""
    return resources.files("hierlin.codegen").joinpath("flight_loop.c").read_text(encoding="utf-8")


def rk4_source() -> str:
    """``rk4.c`` (package data): the RK4 substep every C hold performs (``HL_RK4_SUBSTEP``), the
    operations of :func:`hierlin.engine.hold.hold_interval` in its order."""
    return resources.files("hierlin.codegen").joinpath("rk4.c").read_text(encoding="utf-8")


def plant_template() -> str:
    """The quad-load plant held over a control period (forces, xdot, RK4 substeps), ``plant.c``
    (package data) after :func:`rk4_source`: shared by the compiled flight and the plant's hold
    extension."""
    return rk4_source() + resources.files("hierlin.codegen").joinpath("plant.c").read_text(encoding="utf-8")


def _c_array(name: str, values) -> str:
    vals = ", ".join(repr(float(v)) for v in np.ravel(values)) or "0.0"
    return f"    static const double {name}[{max(1, np.size(values))}] = {{{vals}}};"


def _block_doc(states, start: int, length: int) -> str:
    names = ", ".join(str(s) for s in states[start:start + length])
    return f"x[{start}..{start + length - 1}] ({names})"


def _manifold_checks(checks: dict, states, NAME: str) -> tuple:
    """C statements of the checked entry point's manifold tests, from the controller's state
    checks (the same tests and tolerance as the compiled extension's ``check_state``), and the
    header lines that document their return codes."""
    tol = float(checks.get("tol", 0.0))
    lines, doc = [], []
    for k, (a, n) in enumerate(checks.get("unit", ())):
        code = KernelStatus.UNIT_NORM.code(k)
        terms = " + ".join(f"x[{a + i}] * x[{a + i}]" for i in range(n))
        lines.append(f"    /* the norm of {_block_doc(states, a, n)} is 1 within tol (compared squared) */")
        lines.append(f"    s = {terms};")
        lines.append(f"    if (!(s >= (1.0 - {tol!r}) * (1.0 - {tol!r}) && s <= (1.0 + {tol!r}) * (1.0 + {tol!r}))) "
                     f"return {NAME}_UNIT_NORM({k});")
        doc.append(f" * {code:>7}  | |{_block_doc(states, a, n)}| - 1 | > {tol:g}: not a unit vector")
    for k, (a, b) in enumerate(checks.get("ortho", ())):
        code = KernelStatus.ORTHOGONALITY.code(k)
        lines.append(f"    /* {_block_doc(states, a, 3)} and {_block_doc(states, b, 3)} orthogonal: "
                     f"|(a, b)| <= tol (1 + |b|) */")
        lines.append(f"    s = x[{a}] * x[{b}] + x[{a + 1}] * x[{b + 1}] + x[{a + 2}] * x[{b + 2}];")
        lines.append(f"    nb = sqrt(x[{b}] * x[{b}] + x[{b + 1}] * x[{b + 1}] + x[{b + 2}] * x[{b + 2}]);")
        lines.append(f"    if (!(fabs(s) <= {tol!r} * (1.0 + nb))) return {NAME}_ORTHOGONALITY({k});")
        doc.append(f" * {code:>7}  |({_block_doc(states, a, 3)}, {_block_doc(states, b, 3)})| > {tol:g} (1 + |x[{b}..{b + 2}]|): "
                   "not orthogonal")
    return lines, doc


_C_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")



def export_folder(folder) -> Path:
    """The folder of a C99 export, created if missing (an InvalidInputError where it cannot be),
    before the code is generated."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"the export folder {folder} cannot be created ({exc.strerror or exc}); "
                                "pass a folder that can be") from None
    return folder


def write_export(folder: Path, name: str, header: str, body: str) -> tuple:
    """Write ``{name}.h`` and ``{name}.c`` into ``folder`` atomically
    (:func:`hierlin._util.write_text_atomic`: a symbolic link at either name is replaced, never
    followed); (the .c path, the .h path)."""
    c_path, h_path = folder / f"{name}.c", folder / f"{name}.h"
    for path, text in ((h_path, header), (c_path, body)):
        try:
            write_text_atomic(path, text)
        except OSError as exc:
            raise HierlinError(f"writing {path} failed ({exc.strerror or exc}); free space there or pass "
                               "another folder") from None
    return c_path, h_path

def export_c99(controller, folder, *, name: str = "hierlin") -> tuple:
    """Write ``{name}.c`` and ``{name}.h``: dependency-free C99 with

    ``int {name}_control(double t, const double x[n], double u[m], double diag[L])``

    and ``{name}_control_checked`` (same arguments): the same, after the controller's state
    checks (for the quad-load: ‖q‖ = 1, ‖p‖ = 1 and (p, ω) = 0 within 1e-9, as
    :func:`~hierlin.quadload.state.validate_state`; for a system of your own: the constraints
    it declares). Both return 0 and write u at a regular state; on any other return ``u`` is
    left untouched. Return codes (also in the header, as ``{NAME}_...`` macros):

    ============  ====================================================================
    0             success: u holds the input, diag[l] the determinant of layer l
    -1            t or an entry of x is NaN or Inf (checked: also abs(x[i]) > 1e12)
    -(10 + k)     checked only: unit-norm block k is off the unit sphere
    -(20 + k)     checked only: orthogonal pair k is not orthogonal
    l + 1         layer l's decoupling matrix is singular (diag[l] = its determinant)
    100 + l       layer l produced a non-finite value (a denominator vanishes)
    100 + L       u is not finite
    93            an input beyond the controller's ``input_bound`` (a state at a singular
                  condition: the paper's controller bounds f by 1e4 m g, |M| by 1e4 m g l)
    ============  ====================================================================

    The gains and the reference (any reference with a C form, its parameter vector baked in)
    are generated in. No allocation, no mutable globals, only <math.h>. The files are written
    atomically (:func:`hierlin._util.write_text_atomic`): a symbolic link at either name is
    replaced, never followed.

    Parameters
    ----------
    controller : LinearizingController
        The controller to export (e.g. a :class:`~hierlin.control.hierarchical.HierarchicalController`);
        its reference must have a C form (:meth:`~hierlin.references.base.Reference.c_form`).
    folder : str or Path
        Where the two files are written (created if missing).
    name : str
        Base name of the files and prefix of the C functions: a C identifier.

    Returns
    -------
    (Path, Path)
        The ``.c`` and ``.h`` files.
    """
    if not isinstance(name, str) or not _C_NAME.fullmatch(name):
        raise InvalidInputError(f"name must be a C identifier (letters, digits, _; not starting with a digit); "
                                f"got {name!r}")
    if not hasattr(controller, "linearization"):
        robust = hasattr(controller, "design") and hasattr(controller, "reset")
        raise InvalidInputError(
            f"export_c99 writes a static linearizing law (a LinearizingController); got a {type(controller).__name__}"
            + ("; the robust law, with its state in a struct: hierlin.codegen.robust_c.export_robust_c99" if robust
               else ""))
    form = controller.reference.c_form()
    if form is None:
        raise InvalidInputError(
            f"the C99 export generates the reference in; {type(controller.reference).__name__} has no "
            "C form (Reference.c_form() returns None; the shipped references Saddle, Hover, Circle, "
            "FigureEight, Step and Waypoints have one)")
    kind, rp = form
    spec = controller.kernel_spec()
    folder = export_folder(folder)
    P, F = controller.packed_gains()
    n, m, L = spec.n_states, spec.n_inputs, len(spec.layers)
    NAME = name.upper()
    ref_name = type(controller.reference).__name__
    system = controller.linearization.system
    state_doc = ", ".join(f"{s} [{i}]" for i, s in enumerate(system.states))
    input_doc = ", ".join(f"{s} [{i}]" for i, s in enumerate(system.inputs))
    monitors = controller.monitor_names()[:L]
    diag_doc = ", ".join(f"diag[{i}] = {mname}" for i, mname in enumerate(monitors))
    checks = controller.state_checks
    check_lines, check_doc = _manifold_checks(checks, system.states, NAME)
    if not check_doc:
        check_doc = [" *          (this system declares no manifold constraints: the checked entry point adds\n"
                     " *          only the range check to -1)"]
    layout = ""
    if tuple(str(s) for s in system.states) == QUADLOAD_STATE_NAMES:
        layout = (" *   (q scalar first, body->world; Omega_B body frame; x_L, v_L world; p unit, drone->load;\n"
                  " *   omega the cable's angular velocity, (p, omega) = 0); u = f [N], M1, M2, M3 [N m] (body).\n")
    SL, NF = SINGULAR_LAYER.code(0), NONFINITE_LAYER.code(0)
    bad = KernelStatus.NONFINITE_STATE.code()
    header = f"""/* {name}.h — generated by hierlin {__version__}: hierarchical-linearization controller
 * of the system "{system.name}" (reference {ref_name} and gains baked in). SI units.
 *
 * State x[{n}]: {state_doc}
 * Input u[{m}]: {input_doc}
{layout} */
#ifndef {NAME}_H
#define {NAME}_H
#ifdef __cplusplus
extern "C" {{
#endif
/* Return codes of {name}_control and {name}_control_checked. u is written only when 0 is
 * returned; on any other code it is left as it was. diag[l] receives the determinant of each
 * layer l that was reached ({diag_doc}).
 * {0:>7}  success
 * {bad:>7}  t or an entry of x is NaN or Inf ({name}_control_checked also: |x[i]| > {STATE_MAX:g})
{chr(10).join(check_doc)}
 * {f"l + {SL}":>7}  the decoupling matrix of layer l (0-based) is singular (zero or non-finite determinant)
 * {f"{NF} + l":>7}  a denominator of layer l vanishes (a non-finite value in layer l)
 * {NONFINITE_LAYER.code(L):>7}  u is not finite
 * The unit-norm and orthogonality codes come from {name}_control_checked only, which makes the
 * controller's own state checks (tolerance {NAME}_MANIFOLD_TOL) before {name}_control.
 * No allocation, no globals, reentrant. */
#define {NAME}_OK 0
#define {NAME}_BAD_INPUT ({bad})
#define {NAME}_UNIT_NORM(k) ({int(KernelStatus.UNIT_NORM)} - (k))
#define {NAME}_ORTHOGONALITY(k) ({int(KernelStatus.ORTHOGONALITY)} - (k))
#define {NAME}_SINGULAR_LAYER(l) ({SL} + (l))
#define {NAME}_NONFINITE_LAYER(l) ({NF} + (l))
#define {NAME}_NONFINITE_U {NONFINITE_LAYER.code(L)}
#define {NAME}_INPUT_BOUND {int(KernelStatus.INPUT_BOUND)}
#define {NAME}_MANIFOLD_TOL {float(checks.get("tol", 0.0))!r}
int {name}_control(double t, const double x[{n}], double u[{m}], double diag[{L}]);
int {name}_control_checked(double t, const double x[{n}], double u[{m}], double diag[{L}]);
#ifdef __cplusplus
}}
#endif
#endif
"""
    decl = []
    if checks.get("unit") or checks.get("ortho"):
        decl.append("    double s;")
    if checks.get("ortho"):
        decl.append("    double nb;")
    checked_body = "\n".join(decl + [
        "    int i;",
        f"    if (!isfinite(t)) return {NAME}_BAD_INPUT;",
        f"    /* finite, and no entry beyond {STATE_MAX:g} (not a state of a vehicle; squares would overflow) */",
        f"    for (i = 0; i < {n}; i++) if (!isfinite(x[i]) || fabs(x[i]) > {STATE_MAX!r}) return {NAME}_BAD_INPUT;",
        *check_lines,
        f"    return {name}_control(t, x, u, diag);"])
    bound = controller.input_bound
    bound_check = ""
    if bound is not None:
        vals = ", ".join(repr(float(min(b, 1e300))) for b in bound)
        bound_check = (f"    {{ static const double UMAX[{m}] = {{{vals}}};\n"
                       f"      if (rc == 0) for (i = 0; i < {m}; i++) if (!(fabs(uu[i]) <= UMAX[i])) rc = {NAME}_INPUT_BOUND; }}\n")
    body = f"""/* {name}.c — generated by hierlin {__version__}; C99, depends on <math.h> only.
 * Reference: {ref_name} (C form of kind {int(kind)}, {np.size(rp)} parameters). */
#include <math.h>
#include "{name}.h"
{reference_c_source(name)}
{kernel_source(spec, prefix=name)}
int {name}_control(double t, const double x[{n}], double u[{m}], double diag[{L}])
{{
{_c_array("P", P)}
{_c_array("F", F)}
{_c_array("RP", rp)}
    double ref[{(spec.ref_order + 1) * 4}], uu[{m}];
    int i, rc;
    if (!isfinite(t)) return {NAME}_BAD_INPUT;
    for (i = 0; i < {n}; i++) if (!isfinite(x[i])) return {NAME}_BAD_INPUT;
    {name}_reference({int(kind)}, RP, t, {spec.ref_order}, ref);
    rc = {name}_kernel(x, ref, P, F, uu, diag, 0, 0);
{bound_check}    if (rc == 0) for (i = 0; i < {m}; i++) u[i] = uu[i];  /* u only on success */
    return rc;
}}

int {name}_control_checked(double t, const double x[{n}], double u[{m}], double diag[{L}])
{{
{checked_body}
}}
"""
    return write_export(folder, name, header, body)
