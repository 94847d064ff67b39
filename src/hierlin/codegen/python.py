"""Straight-line code generation from the engine's expressions.

:func:`generate_python` runs common-subexpression elimination (SymEngine's ``cse``) over a list
of expressions and writes one Python function of straight-line arithmetic. The same source is
compiled twice: with :mod:`math` for a single state (Python floats, the fast path of one
control step) and with NumPy for batches (every argument an array of the same shape).
"""

from __future__ import annotations

import keyword
import math
import re
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import symengine as se

__all__ = ["GeneratedFunction", "generate_python", "compile_python"]

_MATH_NS = {"sqrt": math.sqrt, "atan2": math.atan2, "sin": math.sin, "cos": math.cos,
            "tan": math.tan, "exp": math.exp, "log": math.log, "Abs": abs, "pi": math.pi,
            "E": math.e}
_NUMPY_NS = {"sqrt": np.sqrt, "atan2": np.arctan2, "sin": np.sin, "cos": np.cos,
             "tan": np.tan, "exp": np.exp, "log": np.log, "Abs": np.abs, "pi": np.pi,
             "E": np.e}
_TEMP = re.compile(r"^x\d+$")


@dataclass(frozen=True)
class GeneratedFunction:
    """A generated function ``f(*args) -> tuple of outputs``.

    Attributes
    ----------
    name : str
    arg_names : tuple of str
        The argument symbols, in order.
    n_outputs : int
    source : str
        The generated Python source (straight-line arithmetic).
    n_operations : int
        Arithmetic operations after common-subexpression elimination (SymEngine's count).
    """

    name: str
    arg_names: tuple
    n_outputs: int
    source: str
    n_operations: int
    _scalar: object = field(repr=False, compare=False, default=None)
    _vector: object = field(repr=False, compare=False, default=None)

    def scalar(self, *args):
        """Evaluate at Python floats; returns a tuple of floats (math functions)."""
        return self._scalar(*args)

    def vector(self, *args):
        """Evaluate at NumPy arrays of one shape; returns a tuple of arrays or numbers."""
        return self._vector(*args)


def _count_ops(exprs) -> int:
    return int(sum(se.count_ops(e) for e in exprs)) if hasattr(se, "count_ops") else -1


def generate_python(exprs: Sequence, args: Sequence, name: str = "generated") -> GeneratedFunction:
    """Write and compile straight-line Python for ``exprs`` as functions of ``args``.

    Parameters
    ----------
    exprs : sequence of SymEngine expressions
    args : sequence of Symbol
        Every free symbol of ``exprs`` must be among them; names must be identifiers that do
        not look like CSE temporaries (``x`` followed by digits).
    name : str
        Name of the generated function.
    """
    arg_names = tuple(str(a) for a in args)
    for a in arg_names:
        if not a.isidentifier() or keyword.iskeyword(a) or _TEMP.match(a) or a in _MATH_NS:
            raise ValueError(f"argument name {a!r} cannot be used in generated code")
    exprs = [se.sympify(e) for e in exprs]
    free = set().union(*(e.free_symbols for e in exprs)) if exprs else set()
    missing = {str(s) for s in free} - set(arg_names)
    if missing:
        raise ValueError(f"expressions depend on symbols that are not arguments: {sorted(missing)}")
    replacements, reduced = se.cse(exprs)
    lines = [f"def {name}({', '.join(arg_names)}):"]
    for sym, e in replacements:
        lines.append(f"    {sym} = {e}")
    lines.append("    return (" + ", ".join(str(e) for e in reduced) + ("," if len(reduced) == 1 else "") + ")")
    source = "\n".join(lines) + "\n"
    n_ops = _count_ops([e for _, e in replacements] + list(reduced))
    return compile_python(source, name, arg_names, len(exprs), n_ops)


def compile_python(source: str, name: str, arg_names: Sequence, n_outputs: int,
                   n_operations: int) -> GeneratedFunction:
    """Compile generated source (from :func:`generate_python`, possibly read back from the
    on-disk cache) into a :class:`GeneratedFunction`."""
    code = compile(source, f"<hierlin-generated {name}>", "exec")
    ns_s, ns_v = dict(_MATH_NS), dict(_NUMPY_NS)
    exec(code, ns_s)
    exec(code, ns_v)
    return GeneratedFunction(name=name, arg_names=tuple(arg_names), n_outputs=n_outputs,
                             source=source, n_operations=n_operations,
                             _scalar=ns_s[name], _vector=ns_v[name])
