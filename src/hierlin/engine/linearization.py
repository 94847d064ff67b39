"""The hierarchical-linearization engine (paper §3.1, eqs. 8-17), for any control-affine
system.

Given ``xdot = f0(x) + sum_i g0i(x) u_i`` and an ordered list of :class:`Layer` (each: its
virtual outputs, which may depend on time through signal jets, and the inputs it uses),
:func:`linearize` performs the paper's algorithm:

1. *Directional decoupling.* Each output h of the layer is differentiated along the current
   drift f_k with :func:`~hierlin.engine.symbolic.lie_derivative_bar` until an input of the layer
   appears. At every lower order the Lie derivatives along *all* remaining input fields are
   proved structurally zero (so later layers cannot reach this chain either); the order at
   which the layer's inputs appear is the relative degree r. The rows
   ``L_gj L^(r-1) h`` form the decoupling matrix beta and ``L^(r) h`` the drift term b, so that
   ``h^(r) = b + beta u_layer`` (eqs. 9 and 14 with ``v = beta u + b``).
2. *Autonomization.* The layer's virtual input v = F xi is applied. For the layers after it,
   v is an exogenous signal (a jet ``v__d0, v__d1, ...``) whose derivatives the controller
   evaluates from eq. (13), ``v^(i) = F (A + B F)^i xi``. The drift handed on is eq. (11),
   ``f_{k+1} = f_k + sum_{j in layer} g_j u_j`` with ``u = beta^-1 (v - b)``; for a one-input
   layer this is the paper's eq. (9) division, for a layer with several inputs the symbolic
   solve is done by LU (only intermediate layers need it; the controller itself always solves
   beta numerically).

The result holds expressions only (no numbers from a particular state), ready for a code
generator: :class:`Linearization`. Gains are not part of it: they enter numerically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import symengine as se

from hierlin.errors import LinearizationError
from hierlin.engine.symbolic import (
    ControlAffineSystem,
    is_structurally_zero,
    lie_derivative,
    lie_derivative_bar,
    parse_signal,
    signal,
)

__all__ = ["Layer", "LinearizedLayer", "Linearization", "linearize"]


@dataclass(frozen=True)
class Layer:
    """One layer of the hierarchy.

    Parameters
    ----------
    outputs : sequence of SymEngine expressions
        The virtual outputs h_j(x, signal jets) of this layer (as many as ``inputs``).
    inputs : sequence of str
        Names of the system inputs this layer linearizes with.
    name : str
        A label for reports ("layer 1").
    output_names : sequence of str, optional
        Labels of the outputs ("h1", ...). Default ``h{k}`` numbered across layers.
    virtual_inputs : sequence of str, optional
        Signal names of the virtual inputs v_j (default ``v{k}``, numbered like the outputs).
    """

    outputs: tuple
    inputs: tuple
    name: str = ""
    output_names: tuple = ()
    virtual_inputs: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "outputs", tuple(se.sympify(h) for h in self.outputs))
        object.__setattr__(self, "inputs", tuple(self.inputs))
        object.__setattr__(self, "output_names", tuple(self.output_names))
        object.__setattr__(self, "virtual_inputs", tuple(self.virtual_inputs))
        if len(self.outputs) == 0:
            raise LinearizationError(f"layer {self.name!r} has no outputs")
        if len(self.outputs) != len(self.inputs):
            raise LinearizationError(
                f"layer {self.name!r} has {len(self.outputs)} outputs and {len(self.inputs)} "
                "inputs; the decoupling matrix must be square"
            )


@dataclass(frozen=True)
class LinearizedLayer:
    """A layer after directional decoupling.

    Attributes
    ----------
    name : str
    inputs : tuple of str
    input_indices : tuple of int
        Positions of the layer's inputs in the system's input vector.
    output_names : tuple of str
    virtual_inputs : tuple of str
        Signal names of v_j.
    relative_degrees : tuple of int
    xi : tuple of tuple of Expr
        ``xi[j] = (h_j, h_j', ..., h_j^(r_j - 1))``: the Brunovsky state of output j.
    beta : tuple of tuple of Expr
        The decoupling matrix, ``beta[j][k] = L_{g_k} L^(r_j - 1) h_j``.
    b : tuple of Expr
        ``b[j] = Lbar^(r_j) h_j`` along the layer's drift, so ``h_j^(r_j) = b_j + beta_j u``.
    zero_checks : int
        How many Lie derivatives along input fields were proved identically zero.
    drift : tuple of Expr
        The drift f_k the chains were differentiated along (eq. 11: the system's drift with
        the earlier layers autonomized, their virtual inputs as signals), one entry per state.
        Every Lie derivative above is a derivative of the outputs along this field, which is
        what the Taylor-mode kernels (:mod:`hierlin.codegen.taylor`) use instead of the expressions.
    """

    name: str
    inputs: tuple
    input_indices: tuple
    output_names: tuple
    virtual_inputs: tuple
    relative_degrees: tuple
    xi: tuple
    beta: tuple
    b: tuple
    zero_checks: int
    drift: tuple = ()

    @property
    def dimension(self) -> int:
        return sum(self.relative_degrees)


@dataclass(frozen=True)
class Linearization:
    """The engine's output: every layer's chains, decoupling matrix and drift terms.

    Attributes
    ----------
    system : ControlAffineSystem
    layers : tuple of LinearizedLayer
    signal_orders : dict
        For each signal appearing in the expressions, the highest derivative order used; a
        reference must supply at least these (for the virtual inputs, eq. 13 supplies them).
    """

    system: ControlAffineSystem
    layers: tuple
    signal_orders: dict = field(default_factory=dict)

    @property
    def relative_degrees(self) -> tuple:
        """Relative degrees per layer, e.g. ((2,), (6, 6, 2)) for the quad-load system."""
        return tuple(layer.relative_degrees for layer in self.layers)

    @property
    def dimension(self) -> int:
        """The linearized dimension, sum of all relative degrees (16 for the quad-load)."""
        return sum(layer.dimension for layer in self.layers)


def _signals_in(exprs) -> dict:
    orders: dict = {}
    for e in exprs:
        for s in se.sympify(e).free_symbols:
            parsed = parse_signal(s)
            if parsed:
                name, k = parsed
                orders[name] = max(orders.get(name, -1), k)
    return orders


def _generically_regular(beta: se.DenseMatrix) -> bool:
    """A nonzero determinant at a random point proves that beta is not identically singular."""
    import numpy as np

    syms = sorted(set().union(*(se.sympify(e).free_symbols for e in beta)), key=str)
    rng = np.random.default_rng(2024)
    for _ in range(3):
        point = dict(zip(syms, rng.uniform(0.2, 0.9, len(syms)).tolist()))
        try:
            vals = np.array([[float(beta[i, j].subs(point)) for j in range(beta.cols)]
                             for i in range(beta.rows)])
        except (RuntimeError, ValueError, TypeError, ZeroDivisionError):
            continue
        if np.all(np.isfinite(vals)) and abs(np.linalg.det(vals)) > 1e-12 * max(1.0, np.abs(vals).max()) ** beta.rows:
            return True
    return False


def linearize(system: ControlAffineSystem, layers: Sequence[Layer], *,
              max_relative_degree: int = 12) -> Linearization:
    """Hierarchical linearization of ``system`` with the given ordered ``layers``.

    Parameters
    ----------
    system : ControlAffineSystem
    layers : sequence of Layer
        In the order of the hierarchy; each input may belong to one layer only.
    max_relative_degree : int
        Give up (LinearizationError) when an output shows no input after this many derivatives.

    Returns
    -------
    Linearization

    Raises
    ------
    LinearizationError
        Unknown or repeated inputs, no finite relative degree, a later layer's input reaching an
        earlier layer's chain (not directionally decoupled), or a decoupling matrix that is
        identically singular.
    """
    layers = tuple(layers)
    if not layers:
        raise LinearizationError("at least one layer is required")
    name_to_index = {n: i for i, n in enumerate(system.inputs)}
    used = []
    for layer in layers:
        for u in layer.inputs:
            if u not in name_to_index:
                raise LinearizationError(
                    f"layer {layer.name!r} uses input {u!r}, which is not one of the system's "
                    f"inputs {system.inputs}"
                )
            if u in used:
                raise LinearizationError(f"input {u!r} is used by more than one layer")
            used.append(u)

    drift = list(system.drift)
    remaining = list(used)
    out_layers = []
    counter = 0
    for li, layer in enumerate(layers):
        idx = [name_to_index[u] for u in layer.inputs]
        later = [name_to_index[u] for u in remaining if u not in layer.inputs]
        names = layer.output_names or tuple(f"h{counter + j + 1}" for j in range(len(layer.outputs)))
        vnames = layer.virtual_inputs or tuple(f"v{counter + j + 1}" for j in range(len(layer.outputs)))
        counter += len(layer.outputs)
        xis, betas, bs, degrees = [], [], [], []
        zero_checks = 0
        for h, hname in zip(layer.outputs, names):
            chain = [h]
            while True:
                phi = chain[-1]
                own = [lie_derivative(phi, system.fields[i], system) for i in idx]
                others = [lie_derivative(phi, system.fields[i], system) for i in later]
                for i, e in zip(later, others):
                    if not is_structurally_zero(e):
                        raise LinearizationError(
                            f"{hname}: input {system.inputs[i]!r} of a later layer appears in "
                            f"derivative {len(chain)} of {hname}, so layer {layer.name!r} is not "
                            "directionally decoupled; reorder the layers or choose other outputs"
                        )
                    zero_checks += 1
                own_zero = [is_structurally_zero(e) for e in own]
                if all(own_zero):
                    zero_checks += len(own)
                    if len(chain) >= max_relative_degree:
                        raise LinearizationError(
                            f"{hname}: no input of layer {layer.name!r} appears in the first "
                            f"{max_relative_degree} derivatives; the output has no (finite) "
                            "relative degree with respect to this layer's inputs"
                        )
                    chain.append(lie_derivative_bar(phi, drift, system))
                    continue
                degrees.append(len(chain))
                xis.append(tuple(chain))
                betas.append(tuple(own))
                bs.append(lie_derivative_bar(phi, drift, system))
                break
        lin_layer = LinearizedLayer(
            name=layer.name or f"layer {li + 1}",
            inputs=layer.inputs,
            input_indices=tuple(idx),
            output_names=tuple(names),
            virtual_inputs=tuple(vnames),
            relative_degrees=tuple(degrees),
            xi=tuple(xis),
            beta=tuple(betas),
            b=tuple(bs),
            zero_checks=zero_checks,
            drift=tuple(drift),
        )
        beta_m = se.DenseMatrix(betas)
        if len(idx) > 1 and not _generically_regular(beta_m):
            raise LinearizationError(
                f"the decoupling matrix of layer {lin_layer.name!r} is singular at three random "
                "points; it is (almost surely) identically singular, choose other outputs"
            )
        out_layers.append(lin_layer)
        if li < len(layers) - 1:
            # Autonomization: u = beta^-1 (v - b), v an exogenous signal (eq. 13 at run time).
            rhs = se.DenseMatrix([[signal(v, 0) - b] for v, b in zip(vnames, bs)])
            if len(idx) == 1:
                u_expr = [rhs[0, 0] / betas[0][0]]
            else:
                sol = beta_m.LUsolve(rhs)
                u_expr = [sol[k, 0] for k in range(len(idx))]
            for i, ui in zip(idx, u_expr):
                g = system.fields[i]
                drift = [d + gk * ui if gk != 0 else d for d, gk in zip(drift, g)]
        remaining = [u for u in remaining if u not in layer.inputs]

    exprs = []
    for lay in out_layers:
        for chain in lay.xi:
            exprs.extend(chain)
        for row in lay.beta:
            exprs.extend(row)
        exprs.extend(lay.b)
    return Linearization(system=system, layers=tuple(out_layers), signal_orders=_signals_in(exprs))
