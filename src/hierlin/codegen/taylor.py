"""Taylor-mode derivatives of the outputs along the flow: the fast way to evaluate a chain.

For an output h of relative degree r the law needs the chain ``h, h', ..., h^(r-1)`` and the
drift term ``b = Lbar^r h`` along the layer's drift f (the earlier layers autonomized, their
virtual inputs and the reference as signals of time). Symbolically these are r nested Lie
derivatives, and the expressions swell: for the quad-load, ``Lbar^6 x_L`` is 6,600 operations
after CSE although the drift is 58.

They are also the Taylor coefficients of ``h(x(t), s(t))`` along the solution of
``x' = f(x, s(t))`` through the current state (this layer's inputs and the later ones at zero,
which is what ``Lbar`` means), so they can be computed by Taylor arithmetic on the *drift*
instead: with ``x(t) = sum_k x_[k] t^k`` the recurrences

* ``x_[k+1] = f_[k] / (k + 1)`` (the ODE),
* sin and cos as a pair, exp (``y' = z a'`` recurrences),
* ``(a b)_[k] = sum_j a_[j] b_[k-j]``, ``(a / b)_[k] = (a_[k] - sum_{j>=1} b_[j] (a/b)_[k-j]) / b_[0]``,
  ``sqrt``, powers (Griewank & Walther, *Evaluating Derivatives*, ch. 13),
* a signal ``s__dm`` has ``s_[k] = s^(m+k) / k!`` (its jet, from the reference or eq. 13),

give ``h^(k) = k! h_[k]`` exactly (no truncation: only the coefficients up to r are formed and
each is a finite sum). :func:`taylor_program` writes those recurrences as straight-line
arithmetic, keeping only the coefficients the outputs need (a demand analysis over the
state-to-drift cycle) and dropping the ones known to be zero; for the quad-load's two
sixth-order chains it is 1,063 operations against 14,850 for the symbolic chains after CSE, and
it is an independent derivation of the same numbers (the tests compare the two to 1e-12).

The program is text in the arithmetic subset common to C and Python (``+ - * /``, ``sqrt``,
``pow``, ``sin``, ``cos``, ``exp``, float literals), over the argument names and temporaries
``tw[i]``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import symengine as se

from hierlin.errors import LinearizationError
from hierlin.engine.symbolic import parse_signal, signal

__all__ = ["TaylorProgram", "TaylorUnsupported", "taylor_program"]


class TaylorUnsupported(LinearizationError):
    """The drift or an output uses a function Taylor mode does not implement here (atan2, tan,
    log, Abs, ...); the caller keeps the symbolic expressions."""


@dataclass(frozen=True)
class TaylorProgram:
    """Straight-line Taylor-mode arithmetic.

    Attributes
    ----------
    statements : tuple of (int, str)
        ``tw[i] = rhs`` in order; ``rhs`` uses argument names, ``tw[j]`` (j < i), float literals,
        ``+ - * /``, ``sqrt``, ``pow``, ``sin``, ``cos`` and ``exp``.
    n_temps : int
        Size of the ``tw`` array.
    outputs : tuple of tuple of str
        ``outputs[j][k]`` is the text (an argument name, ``tw[i]``, or a literal) of the k-th
        time derivative of output j, k = 0..r_j.
    arg_names : tuple of str
        The arguments the statements read (states and signal jets), without the prefix.
    n_operations : int
        Arithmetic operations (+, -, *, /, sqrt, pow) in the statements.
    prefix : str
        See :func:`taylor_program`.
    """

    statements: tuple
    n_temps: int
    outputs: tuple
    arg_names: tuple
    n_operations: int
    prefix: str = ""

    def python_source(self, name: str = "taylor") -> str:
        """Python function ``name(*arg_names) -> tuple`` (outputs flattened, chains in order)."""
        lines = [f"def {name}({', '.join(self.prefix + a for a in self.arg_names)}):",
                 f"    tw = [0.0] * {max(1, self.n_temps)}"]
        lines += [f"    tw[{i}] = {rhs}" for i, rhs in self.statements]
        flat = [v for chain in self.outputs for v in chain]
        lines.append("    return (" + ", ".join(flat) + ",)")
        return "\n".join(lines) + "\n"

    def python_function(self, name: str = "taylor"):
        """The program compiled as Python (math functions), for checks and tests."""
        ns = {"sqrt": math.sqrt, "pow": math.pow, "sin": math.sin, "cos": math.cos, "exp": math.exp}
        exec(compile(self.python_source(name), f"<hierlin-taylor {name}>", "exec"), ns)
        return ns[name]


# --------------------------------------------------------------------------- the DAG
# node kinds: ("const", value), ("state", i), ("signal", name, order), ("add", ids),
# ("scale", c, id), ("mul", a, b), ("sq", a), ("div", a, b), ("sqrt", a), ("pow", a, alpha)

class _Graph:
    def __init__(self, states, replacements):
        self.nodes: list = []
        self.memo: dict = {}
        self.state_index = {s: i for i, s in enumerate(states)}
        self.repl = dict(replacements)
        self.state_nodes = [self._add(("state", i)) for i in range(len(states))]

    def _add(self, key):
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        self.nodes.append(key)
        self.memo[key] = len(self.nodes) - 1
        return len(self.nodes) - 1

    def const(self, c: float):
        return self._add(("const", float(c)))

    def mul(self, a, b):
        return self._add(("mul", min(a, b), max(a, b)))

    def product(self, ids):
        ids = sorted(ids)
        out = ids[0]
        for i in ids[1:]:
            out = self.mul(out, i)
        return out

    def power(self, a, n: int):
        """a**n for an integer n >= 1 by squaring."""
        if n == 1:
            return a
        half = self.power(a, n // 2)
        sq = self._add(("sq", half))
        return self.mul(sq, a) if n % 2 else sq

    def convert(self, e):
        key = ("expr", e)
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        node = self._convert(e)
        self.memo[key] = node
        return node

    def _convert(self, e):
        if isinstance(e, se.Symbol):
            if e in self.repl:
                return self.convert(self.repl[e])
            if e in self.state_index:
                return self.state_nodes[self.state_index[e]]
            parsed = parse_signal(e)
            if parsed:
                return self._add(("signal", parsed[0], parsed[1]))
            raise TaylorUnsupported(f"symbol {e} is neither a state nor a signal")
        if e.is_Number:
            return self.const(float(e))
        if isinstance(e, se.Add):
            c, terms = 0.0, []
            for a in e.args:
                if a.is_Number:
                    c += float(a)
                else:
                    terms.append(self.convert(a))
            if c != 0.0:
                terms.append(self.const(c))
            return self._add(("add", tuple(sorted(terms))))
        if isinstance(e, se.Mul):
            c, num, den = 1.0, [], []
            for a in e.args:
                if a.is_Number:
                    c *= float(a)
                elif isinstance(a, se.Pow) and a.args[1].is_Number and float(a.args[1]) < 0:
                    base, ex = a.args
                    den.append(self.convert(se.Pow(base, -ex)))
                else:
                    num.append(self.convert(a))
            if den:
                top = self.product(num) if num else self.const(1.0)
                node = self._add(("div", top, self.product(den)))
            else:
                node = self.product(num)
            return node if c == 1.0 else self._add(("scale", c, node))
        fname = type(e).__name__
        if fname in ("sin", "cos"):
            a = self.convert(e.args[0])
            self._add(("sin", a))
            self._add(("cos", a))   # each one's recurrence needs the other
            return self.memo[(fname, a)]
        if isinstance(e, se.Pow) and e.args[0] == se.E:
            return self._add(("exp", self.convert(e.args[1])))
        if isinstance(e, se.Pow):
            base, ex = e.args
            if not ex.is_Number:
                raise TaylorUnsupported(f"non-constant exponent in {e}")
            a = self.convert(base)
            alpha = float(ex)
            if alpha == int(alpha) and alpha >= 1:
                return self.power(a, int(alpha))
            if alpha == int(alpha) and alpha <= -1:
                return self._add(("div", self.const(1.0), self.power(a, -int(alpha))))
            if alpha == 0.5:
                return self._add(("sqrt", a))
            return self._add(("pow", a, alpha))
        raise TaylorUnsupported(f"Taylor mode does not implement {type(e).__name__} ({e})")


def _operands(node) -> tuple:
    kind = node[0]
    if kind == "add":
        return node[1]
    if kind in ("mul", "div"):
        return (node[1], node[2])
    if kind == "scale":
        return (node[2],)
    if kind in ("sq", "sqrt", "pow", "sin", "cos", "exp"):
        return (node[1],)
    return ()


_PARTNER = {"sin": "cos", "cos": "sin"}


def _lit(c: float) -> str:
    return f"({c!r})" if c < 0 else repr(c)


_IDENT = re.compile(r"\b[A-Za-z_]\w*")
_FOLD_NS = {"sqrt": math.sqrt, "pow": math.pow, "sin": math.sin, "cos": math.cos, "exp": math.exp,
            "__builtins__": {}}


class _Emitter:
    def __init__(self):
        self.statements: list = []
        self.ops = 0

    def emit(self, rhs: str, ops: int):
        """A new temporary for ``rhs``; a right-hand side of literals only is folded into a
        literal (None when it is zero)."""
        if all(name in _FOLD_NS for name in _IDENT.findall(rhs)):
            value = float(eval(rhs, _FOLD_NS))
            return None if value == 0.0 else _lit(value)
        self.statements.append((len(self.statements), rhs))
        self.ops += ops
        return f"tw[{len(self.statements) - 1}]"

    def residual(self, ak, text, ops: int, recip: str):
        """(ak - text) * recip, the step of the quotient and square-root recurrences (ak or
        text None: zero; ``ops`` counts text)."""
        if text is None:
            return None if ak is None else self.emit(f"{ak}*{recip}", 1)
        num = f"(-({text}))" if ak is None else f"({ak} - ({text}))"
        return self.emit(f"{num}*{recip}", ops + 1 + (ak is not None))


def _sum_products(pairs) -> tuple:
    """Text and operation count of sum(a*b for a, b in pairs) with None factors dropped."""
    terms = [f"{a}*{b}" for a, b in pairs if a is not None and b is not None]
    if not terms:
        return None, 0
    return " + ".join(terms), 2 * len(terms) - 1


def taylor_program(drift: Sequence, states: Sequence, outputs: Sequence, orders: Sequence[int],
                   available: dict | None = None, prefix: str = "") -> TaylorProgram:
    """Straight-line Taylor-mode code for the derivatives of ``outputs`` along ``drift``.

    Parameters
    ----------
    drift : sequence of SymEngine expressions
        One per state: ``x' = drift(x, signals)``.
    states : sequence of Symbol
    outputs : sequence of SymEngine expressions
        Functions of the states and signal symbols.
    orders : sequence of int
        For output j the derivatives 0..orders[j] are formed.
    available : dict, optional
        Highest jet order of each signal the caller can supply; a program needing more raises
        :class:`TaylorUnsupported`.
    prefix : str
        Prepended to every argument name in the statements (a code generator's namespace for
        user symbols: a state called ``x`` or ``tw`` must not meet its own identifiers).

    Returns
    -------
    TaylorProgram
    """
    drift = [se.sympify(d) for d in drift]
    outputs = [se.sympify(h) for h in outputs]
    states = list(states)
    if len(drift) != len(states):
        raise LinearizationError(f"drift has {len(drift)} entries for {len(states)} states")
    replacements, reduced = se.cse(drift + outputs)
    g = _Graph(states, replacements)
    drift_nodes = [g.convert(e) for e in reduced[:len(drift)]]
    out_nodes = [g.convert(e) for e in reduced[len(drift):]]
    n = len(g.nodes)

    # demand: the highest coefficient of each node that an output needs
    demand = [-1] * n
    work = []
    for node, r in zip(out_nodes, orders):
        if r > demand[node]:
            demand[node] = r
            work.append(node)
    while work:
        i = work.pop()
        d = demand[i]
        kind = g.nodes[i]
        deps = [(j, d) for j in _operands(kind)]
        if kind[0] == "state" and d >= 1:
            deps.append((drift_nodes[kind[1]], d - 1))
        if kind[0] in _PARTNER and d >= 1:
            deps.append((g.memo[(_PARTNER[kind[0]], kind[1])], d - 1))
        for j, dj in deps:
            if dj > demand[j]:
                demand[j] = dj
                work.append(j)
    K = max(demand)

    # the arguments: states at order 0, signal jets
    args: dict = {}
    for kind in g.nodes:
        if kind[0] == "signal":
            d = demand[g.memo[kind]]
            if d < 0:
                continue
            top = kind[2] + d
            if available is not None and top > available.get(kind[1], -1):
                raise TaylorUnsupported(
                    f"signal {kind[1]} is needed to order {top}; only {available.get(kind[1], -1)} "
                    "is available")
            for m in range(kind[2], top + 1):
                args[str(signal(kind[1], m))] = None
    em = _Emitter()
    coef: list = [dict() for _ in range(n)]   # coef[node][k] -> text or None (zero)
    aux: dict = {}                            # per-node helpers (reciprocals)

    def c(i, k):
        return coef[i].get(k)

    def leading(j, what):
        """The order-0 coefficient of node j, which a recurrence divides by."""
        if c(j, 0) is None:
            raise TaylorUnsupported(f"{what} is identically zero")
        return c(j, 0)

    for k in range(K + 1):
        for i, kind in enumerate(g.nodes):
            if demand[i] < k:
                continue
            tag = kind[0]
            val = None
            if tag == "const":
                val = _lit(kind[1]) if k == 0 and kind[1] != 0.0 else None
            elif tag == "state":
                if k == 0:
                    args[str(states[kind[1]])] = None
                    val = prefix + str(states[kind[1]])
                else:
                    prev = c(drift_nodes[kind[1]], k - 1)
                    val = None if prev is None else (prev if k == 1 else em.emit(f"{prev}*{_lit(1.0 / k)}", 1))
            elif tag == "signal":
                name = prefix + str(signal(kind[1], kind[2] + k))
                val = name if k == 0 else em.emit(f"{name}*{_lit(1.0 / math.factorial(k))}", 1)
            elif tag == "add":
                terms = [c(j, k) for j in kind[1]]
                terms = [t for t in terms if t is not None]
                if len(terms) == 1:
                    val = terms[0]
                elif terms:
                    val = em.emit(" + ".join(terms), len(terms) - 1)
            elif tag == "scale":
                a = c(kind[2], k)
                val = None if a is None else em.emit(f"{_lit(kind[1])}*{a}", 1)
            elif tag == "mul":
                text, ops = _sum_products((c(kind[1], j), c(kind[2], k - j)) for j in range(k + 1))
                val = None if text is None else em.emit(text, ops)
            elif tag == "sq":
                a = kind[1]
                text, ops = _sum_products((c(a, j), c(a, k - j)) for j in range((k + 1) // 2))
                parts, nops = [], 0
                if text is not None:
                    parts.append(f"2.0*({text})")
                    nops += ops + 1
                mid = c(a, k // 2) if k % 2 == 0 else None
                if mid is not None:
                    parts.append(f"{mid}*{mid}")
                    nops += 1
                if parts:
                    val = em.emit(" + ".join(parts), nops + len(parts) - 1)
            elif tag == "div":
                # c_k = (a_k - sum_{j=1..k} b_j c_{k-j}) / b_0
                a, b = kind[1], kind[2]
                if k == 0:
                    aux[i] = em.emit(f"1.0/{leading(b, 'a denominator')}", 1)
                text, ops = _sum_products((c(b, j), c(i, k - j)) for j in range(1, k + 1))
                val = em.residual(c(a, k), text, ops, aux[i])
            elif tag == "sqrt":
                # c_0 = sqrt(a_0), c_k = (a_k - sum_{j=1..k-1} c_j c_{k-j}) / (2 c_0)
                a = kind[1]
                if k == 0:
                    val = em.emit(f"sqrt({leading(a, 'the argument of sqrt')})", 1)
                    aux[i] = em.emit(f"0.5/{val}", 1)
                else:
                    text, ops = _sum_products((c(i, j), c(i, k - j)) for j in range(1, k))
                    val = em.residual(c(a, k), text, ops, aux[i])
            elif tag in ("sin", "cos", "exp"):
                # s' = c a', c' = -s a', e' = e a':  y_k = (+-1/k) sum_{j=1..k} j a_j z_{k-j}
                a = kind[1]
                if k == 0:
                    a0 = c(a, 0)
                    val = em.emit(f"{tag}({a0 if a0 is not None else '0.0'})", 1)
                else:
                    z = i if tag == "exp" else g.memo[(_PARTNER[tag], a)]
                    sign = -1.0 if tag == "cos" else 1.0
                    pairs = [f"{_lit(sign * j / k)}*{c(a, j)}*{c(z, k - j)}" for j in range(1, k + 1)
                             if c(a, j) is not None and c(z, k - j) is not None]
                    val = None if not pairs else em.emit(" + ".join(pairs), 3 * len(pairs) - 1)
            elif tag == "pow":
                a, alpha = kind[1], kind[2]
                if k == 0:
                    a0 = leading(a, "the base of a power")
                    val = em.emit(f"pow({a0}, {alpha!r})", 1)
                    aux[i] = em.emit(f"1.0/{a0}", 1)
                else:
                    # c_k = (1/(k a0)) sum_{j=1..k} ((alpha + 1) j - k) a_j c_{k-j}
                    pairs = []
                    for j in range(1, k + 1):
                        w = ((alpha + 1.0) * j - k) / k
                        aj, ck = c(a, j), c(i, k - j)
                        if aj is not None and ck is not None and w != 0.0:
                            pairs.append(f"{_lit(w)}*{aj}*{ck}")
                    val = None if not pairs else em.emit(f"({' + '.join(pairs)})*{aux[i]}",
                                                          3 * len(pairs))
            coef[i][k] = val

    out_text = []
    for node, r in zip(out_nodes, orders):
        chain = []
        for k in range(r + 1):
            v = c(node, k)
            if v is None:
                chain.append("0.0")
            elif k <= 1:
                chain.append(v)
            else:
                scaled = em.emit(f"{v}*{_lit(float(math.factorial(k)))}", 1)
                chain.append("0.0" if scaled is None else scaled)
        out_text.append(tuple(chain))
    return TaylorProgram(statements=tuple(em.statements), n_temps=len(em.statements),
                         outputs=tuple(out_text), arg_names=tuple(args), n_operations=em.ops,
                         prefix=prefix)
