"""The written contracts between hierlin's parts, as :class:`typing.Protocol` classes.

A simulation loop (:mod:`hierlin.sim`) talks to a **Plant** and a **Controller** through these
members only; a **Reference** supplies the signals a controller tracks. Every shipped plant,
controller and reference satisfies them (``tests/test_contracts.py``); a user's own object does
when it has the members below. ``docs/contracts.md`` explains each member with an example.

Plant
    ``state_dim``, ``input_dim``, ``state_names``; ``validate_state(x, name)`` (raises
    :class:`~hierlin.errors.InvalidInputError`); ``dynamics_unchecked(x, u)`` (x (n,), u (m,)
    -> xdot (n,)); ``project(x)`` (the nearest state on the plant's manifold);
    ``constraints()`` (:class:`~hierlin.constraints.UnitNorm` / ``Orthogonal`` it keeps: the
    loops report ``NORM_DRIFT`` past ``norm_tol``); ``monitor_specs()`` and
    ``monitor_values(t, x, u)`` (its own conditions, e.g. the cable tension; (n_mon,) for a
    state, (K, n_mon) for a batch).

Controller
    ``reference``; ``__call__(t, x)`` (validated: raises on bad input and at singular states);
    ``control_unchecked(t, x)`` (no validation, a loop's fast path; a singular state may raise
    :class:`~hierlin.errors.SingularStateError` or return non-finite values). Optional:
    ``monitor_specs()`` / ``monitor_values(t, x, d)`` / ``monitor_values_batch(t, X)`` (its
    singularity monitors), ``evaluate_fast(t, x)`` (an object with ``.u`` that
    ``monitor_values`` reuses), ``control_batch(t, X)``, ``reset()`` (a stateful controller is
    reset before every run and then called at nondecreasing times).

Reference
    ``output_names`` (the signal columns, ``("x_d", "y_d", "z_d", "psi_d")`` for every shipped
    reference); ``derivatives(t, order)`` -> ``np.shape(t) + (order + 1, n_outputs)``;
    ``max_order`` (None: any order); ``smoothness()`` (continuous derivatives everywhere);
    ``c_form()`` ((kind, parameters) the compiled kernels evaluate themselves, or None).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Plant", "Controller", "Reference", "satisfies"]


@runtime_checkable
class Plant(Protocol):
    """What a simulation loop needs of the system it integrates (see the module docstring)."""

    state_dim: int
    input_dim: int
    state_names: tuple

    def validate_state(self, x, name: str = "x") -> np.ndarray: ...

    def dynamics_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def project(self, x) -> np.ndarray: ...

    def constraints(self) -> tuple: ...

    def monitor_specs(self) -> tuple: ...

    def monitor_values(self, t, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class Controller(Protocol):
    """What a simulation loop needs of a controller (see the module docstring)."""

    reference: Any

    def __call__(self, t, x) -> np.ndarray: ...

    def control_unchecked(self, t: float, x: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class Reference(Protocol):
    """What a controller needs of a reference (see the module docstring)."""

    output_names: tuple
    max_order: Any

    def derivatives(self, t, order: int) -> np.ndarray: ...

    def smoothness(self) -> int: ...

    def c_form(self): ...


def satisfies(obj, protocol) -> list[str]:
    """The members of ``protocol`` that ``obj`` lacks (empty: it satisfies the contract)."""
    names = [n for n in protocol.__annotations__] + [
        n for n, v in vars(protocol).items() if callable(v) and not n.startswith("_")]
    if protocol is Controller:
        names.append("__call__")
    return [n for n in dict.fromkeys(names) if not hasattr(obj, n)]
