"""Symbolic building blocks of the engine: control-affine systems, exogenous signals and Lie
derivatives (SymEngine).

A *signal* is a function of time known to the engine only through its jet: the symbols
``name__d0, name__d1, ...`` stand for the signal and its time derivatives, and the total time
derivative maps ``name__dk`` to ``name__d(k+1)``. References (x_d, y_d, z_d, psi_d) and the
virtual inputs of autonomized layers (v1, ...) are signals; that is how the paper's
:math:`\\bar{\\mathcal{L}}_a b = \\mathcal{L}_a b + \\partial b/\\partial t` is computed without
any numerical differentiation.
"""

from __future__ import annotations

import keyword
import random
import re
from dataclasses import dataclass
from typing import Callable, Sequence

import symengine as se

from hierlin.constraints import Orthogonal, UnitNorm
from hierlin.errors import InvalidInputError

__all__ = [
    "ControlAffineSystem",
    "signal",
    "signal_jet",
    "parse_signal",
    "lie_derivative",
    "lie_derivative_bar",
    "is_structurally_zero",
]

_SIGNAL_RE = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*?)__d(?P<order>\d+)$")


def signal(name: str, order: int = 0) -> se.Symbol:
    """The symbol of the ``order``-th time derivative of the signal ``name``.

    Parameters
    ----------
    name : str
        An identifier (letters, digits, ``_``; no ``__d``), e.g. ``"x_L"``.
    order : int
        The derivative's order (0: the signal itself).

    Returns
    -------
    symengine.Symbol
        Named ``name__d<order>``.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or "__d" in name:
        raise ValueError(f"signal name must be an identifier without '__d'; got {name!r}")
    return se.Symbol(f"{name}__d{order}")


def signal_jet(name: str, order: int) -> list:
    """[name, name', ..., name^(order)] as symbols."""
    return [signal(name, k) for k in range(order + 1)]


def parse_signal(sym) -> tuple[str, int] | None:
    """(name, order) of a signal symbol, or None for any other symbol."""
    m = _SIGNAL_RE.match(str(sym))
    return (m.group("name"), int(m.group("order"))) if m else None


_RESERVED = {"sin", "cos", "tan", "exp", "log", "sqrt", "atan2", "asin", "acos", "atan", "sinh", "cosh",
             "tanh", "pi", "E", "abs", "pow", "math", "np", "numpy", "inf", "nan"}


def _check_names(state_names, input_names) -> None:
    names = [*map(str, state_names), *map(str, input_names)]
    for n in names:
        if not n.isidentifier() or keyword.iskeyword(n) or n in _RESERVED:
            raise InvalidInputError(f"state and input names must be Python identifiers that are not keywords or "
                                    f"function names ({sorted(_RESERVED)}); got {n!r}: rename it (e.g. {n!r}_)"
                                    if n.isidentifier() else
                                    f"state and input names must be Python identifiers; got {n!r}: use letters, "
                                    "digits and _ (e.g. 'x_pos')")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InvalidInputError(f"state and input names must be distinct; {dup} appear more than once")


@dataclass(frozen=True)
class ControlAffineSystem:
    """xdot = f(x) + sum_i g_i(x) u_i, as SymEngine expressions.

    Attributes
    ----------
    name : str
    states : tuple of Symbol
        The state symbols, in the state-vector order.
    inputs : tuple of str
        Input names, in the input-vector order.
    drift : tuple of Expr
        f(x), one expression per state.
    fields : tuple of tuple of Expr
        g_i(x) for each input i.
    constraints : tuple
        The manifold the state lives on, as :class:`~hierlin.constraints.UnitNorm` and
        :class:`~hierlin.constraints.Orthogonal` (default: none). Simulations report
        ``NORM_DRIFT`` on these and on no others; the compiled kernel checks them.
    """

    name: str
    states: tuple
    inputs: tuple
    drift: tuple
    fields: tuple
    constraints: tuple = ()

    def __post_init__(self):
        n = len(self.states)
        if len(self.drift) != n or any(len(g) != n for g in self.fields):
            raise ValueError("drift and every input field must have one entry per state")
        if len(self.fields) != len(self.inputs):
            raise ValueError("one input field per input name is required")
        cons = tuple(self.constraints)
        for c in cons:
            if not isinstance(c, (UnitNorm, Orthogonal)):
                raise ValueError(f"constraints must be UnitNorm or Orthogonal objects; got {c!r}")
            last = c.start + c.length if isinstance(c, UnitNorm) else max(c.a, c.b) + 3
            if last > n:
                raise ValueError(f"constraint {c!r} reaches past the {n} states")
        object.__setattr__(self, "constraints", cons)
        for s in self.states:
            if parse_signal(s) is not None:
                raise ValueError(f"state symbol {s} looks like a signal symbol (name__dk)")

    @classmethod
    def from_fields(cls, name: str, state_names: Sequence[str], input_names: Sequence[str],
                    fields_fn: Callable, constraints: Sequence = ()):
        """Build from a function ``xs -> (f0 components, [g_i components])`` written with plain
        arithmetic (the same function that evaluates the numeric dynamics).

        State and input names must be distinct Python identifiers that are not keywords or the
        names of functions the generated code uses (``sin``, ``exp``, ...); use SymEngine's
        functions (``symengine.sin``) in ``fields_fn``, not NumPy's.
        """
        _check_names(state_names, input_names)
        states = tuple(se.Symbol(s) for s in state_names)
        f0, g = fields_fn(list(states))
        return cls(
            name=name,
            states=states,
            inputs=tuple(input_names),
            drift=tuple(se.sympify(e) for e in f0),
            fields=tuple(tuple(se.sympify(e) for e in gi) for gi in g),
            constraints=tuple(constraints),
        )

    @property
    def state_index(self) -> dict:
        return {s: i for i, s in enumerate(self.states)}


def is_structurally_zero(expr) -> bool:
    """True when ``expr`` is identically zero as a function of its symbols.

    Zero is decided symbolically (SymEngine expansion; where that does not cancel, SymPy's
    ``cancel`` on the rational function), never with a float tolerance. Non-zero is proved by a
    witness: the expression evaluated at a random rational point is far from zero.
    """
    expr = se.sympify(expr)
    if expr == 0 or se.expand(expr) == 0:
        return True
    syms = sorted(expr.free_symbols, key=str)
    rng = random.Random(12345)
    for _ in range(3):
        point = {s: se.Rational(rng.randint(2, 97), rng.randint(2, 89)) for s in syms}
        try:
            val = se.sympify(expr.subs(point))
        except (RuntimeError, ValueError, ZeroDivisionError, TypeError):
            continue
        if val.is_Number:
            if val != 0:  # exact rational arithmetic: a nonzero value proves nonzero
                return False
        else:  # transcendental functions stay unevaluated: compare with the scale of the terms
            num = complex(val.n())
            scale = sum(abs(complex(se.sympify(a.subs(point)).n())) for a in se.expand(expr).args) or 1.0
            if abs(num) > 1e-9 * scale:
                return False
    import sympy

    return sympy.cancel(sympy.sympify(str(expr))) == 0


def lie_derivative(expr, field: Sequence, system: ControlAffineSystem):
    """L_field expr = (d expr / d x) field, summed over the state symbols present in expr."""
    index = system.state_index
    out = se.Integer(0)
    for s in se.sympify(expr).free_symbols:
        i = index.get(s)
        if i is None:
            continue
        fi = field[i]
        if fi != 0:
            out = out + se.diff(expr, s) * fi
    return out


def lie_derivative_bar(expr, field: Sequence, system: ControlAffineSystem):
    """The paper's L-bar: L_field expr + d expr / dt, the time entering through signal jets."""
    out = lie_derivative(expr, field, system)
    for s in se.sympify(expr).free_symbols:
        parsed = parse_signal(s)
        if parsed is not None:
            name, k = parsed
            out = out + se.diff(expr, s) * signal(name, k + 1)
    return out
