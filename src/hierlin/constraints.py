"""What a plant or a controller declares about its states, as plain data: the manifold
constraints the state must keep (unit-norm blocks, orthogonal pairs) and the *monitors* whose
zero ends a run (a singular decoupling matrix, a slack cable, ...).

The simulation loops read these declarations and nothing else: no loop indexes a state vector
(see ``docs/contracts.md``). The quad-load declares ``UnitNorm(0, 4, "q")``,
``UnitNorm(13, 3, "p")``, ``Orthogonal(13, 16, "(p, omega)")`` and the cable-tension monitor; a
user's planar quadrotor declares none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.status import Status

__all__ = ["UnitNorm", "Orthogonal", "MonitorSpec", "constraint_drift", "check_constraints", "check_times"]


def _index(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise InvalidInputError(f"{name} must be a nonnegative integer index; got {name} = {v!r}")
    return int(v)


def _sum_squares(v: list) -> float:
    """``np.sum(a * a)`` of a short list of floats: NumPy adds fewer than 8 entries left to
    right (pairwise beyond, where this hands the sum to NumPy)."""
    if len(v) >= 8:
        a = np.array(v)
        return float(np.sum(a * a))
    acc = v[0] * v[0]
    for e in v[1:]:
        acc = acc + e * e
    return acc


@dataclass(frozen=True)
class UnitNorm:
    """``‖x[start:start + length]‖ = 1`` (a unit quaternion, a unit vector).

    Parameters
    ----------
    start : int
        First index of the block.
    length : int
        Length of the block (>= 1).
    name : str
        What the block is, for messages ("q", "p").
    """

    start: int
    length: int
    name: str = "block"

    def __post_init__(self):
        object.__setattr__(self, "start", _index("start", self.start))
        object.__setattr__(self, "length", _index("length", self.length))
        if self.length < 1:
            raise InvalidInputError(f"length must be >= 1; got {self.length}")

    def violation(self, x: np.ndarray) -> np.ndarray:
        """| ‖block‖ - 1 | for a state (n,) or a batch (K, n)."""
        if x.ndim == 1 and x.dtype == np.float64:  # one state (the loops' checks): NumPy's sum of a few entries, left to right, on floats
            return np.float64(abs(math.sqrt(_sum_squares(x[self.start:self.start + self.length].tolist())) - 1.0))
        blk = x[..., self.start:self.start + self.length]
        return np.abs(np.sqrt(np.sum(blk * blk, axis=-1)) - 1.0)


@dataclass(frozen=True)
class Orthogonal:
    """``(x[a:a + 3], x[b:b + 3]) = 0`` (the cable's angular velocity is perpendicular to the
    cable); the violation is measured relative to ``1 + ‖x[b:b + 3]‖``.

    Parameters
    ----------
    a, b : int
        First indices of the two 3-vectors (the first is a unit vector).
    name : str
        For messages ("(p, omega)").
    """

    a: int
    b: int
    name: str = "orthogonality"

    def __post_init__(self):
        object.__setattr__(self, "a", _index("a", self.a))
        object.__setattr__(self, "b", _index("b", self.b))

    def violation(self, x: np.ndarray) -> np.ndarray:
        if x.ndim == 1 and x.dtype == np.float64:  # one state: as below, on floats
            a0, a1, a2 = x[self.a:self.a + 3].tolist()
            b = x[self.b:self.b + 3].tolist()
            return np.float64(abs(a0 * b[0] + a1 * b[1] + a2 * b[2]) / (1.0 + math.sqrt(_sum_squares(b))))
        va, vb = x[..., self.a:self.a + 3], x[..., self.b:self.b + 3]
        nb = np.sqrt(np.sum(vb * vb, axis=-1))
        return np.abs(np.sum(va * vb, axis=-1)) / (1.0 + nb)


@dataclass(frozen=True)
class MonitorSpec:
    """A scalar that is nonzero at regular states; where it reaches zero the run ends with
    ``status``.

    Parameters
    ----------
    name : str
        Short name ("beta1", "det_beta2", "R33", "N1", "tension").
    status : Status
        How a run that meets it ends.
    text : str
        What its zero means physically, for messages.
    sign : int
        The sign at regular states (+1, -1), or 0 when only a zero crossing is singular.
    priority : int
        Among events located at the same time (within 1e-9 s), the highest priority is
        reported (the slack cable ends the model's validity: it wins a tie).
    symbol : str
        How messages write it (default: ``name``), e.g. "R(3,3)" for "R33".
    """

    name: str
    status: Status
    text: str = ""
    sign: int = 0
    priority: int = 0
    symbol: str = ""

    def __post_init__(self):
        if not isinstance(self.status, Status):
            raise InvalidInputError(f"status must be a hierlin Status; got {self.status!r}")
        if self.sign not in (-1, 0, 1):
            raise InvalidInputError(f"sign must be -1, 0 or 1; got {self.sign!r}")

    @property
    def label(self) -> str:
        sym = self.symbol or self.name
        return f"{sym} ({self.text})" if self.text else sym


#: Constraints whose violation at one float64 state is computed on Python floats.
_ON_FLOATS = (UnitNorm, Orthogonal)


def constraint_drift(constraints, x: np.ndarray) -> tuple[float, str]:
    """(largest violation, name of the constraint) at a state x (n,); (0.0, "") when none."""
    # the built-in constraints compute one float64 state on floats (no NumPy warnings to silence)
    if x.ndim == 1 and x.dtype == np.float64 and all(type(c) in _ON_FLOATS for c in constraints):
        return _worst(constraints, x)
    with np.errstate(over="ignore", invalid="ignore"):
        return _worst(constraints, x)


def _worst(constraints, x) -> tuple[float, str]:
    worst, which = 0.0, ""
    for c in constraints:
        v = float(c.violation(x))
        if not math.isfinite(v):
            return np.inf, c.name
        if v > worst:
            worst, which = v, c.name
    return worst, which


#: The largest magnitude of a state entry (SI units) that validation and the compiled kernels
#: accept: beyond it squares overflow (omega = 1e200 made the orthogonality ratio 0 and passed)
#: and no vehicle is there.
STATE_MAX = 1e12


def check_constraints(constraints, x: np.ndarray, name: str, tol: float) -> None:
    """Raise InvalidInputError when x (n,) or (N, n) violates a constraint by more than tol or
    has an entry beyond :data:`STATE_MAX` (whose squares overflow)."""
    if np.any(np.abs(x) > STATE_MAX):
        raise InvalidInputError(f"{name} has an entry of magnitude {np.max(np.abs(x)):.3e} > {STATE_MAX:.0e} "
                                "(SI units): not a state of a vehicle; pass physical values")
    for c in constraints:
        with np.errstate(over="ignore", invalid="ignore"):
            v = np.asarray(c.violation(x))
        if not np.all(np.isfinite(v)) or np.any(v > tol):
            raise InvalidInputError(
                f"{name} violates the constraint {c!r} by {np.nanmax(v) if np.any(np.isfinite(v)) else np.inf:.3e} "
                f"> {tol:.1e}; project the state onto the manifold first")


def check_times(t, x: np.ndarray) -> np.ndarray:
    """The time argument of a controller call ``ctrl(t, x)`` for a checked state or batch ``x``.

    Parameters
    ----------
    t : float or array_like
        A finite time in s; for a batch of N states also an array of shape (N,).
    x : numpy.ndarray, (n,) or (N, n)

    Returns
    -------
    numpy.ndarray
        ``t`` as float64 (0-d, or (N,)).

    Raises
    ------
    InvalidInputError
        Not a number, not finite, or of a shape that does not fit ``x``.
    """
    try:
        t_arr = np.asarray(t, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InvalidInputError(f"t must be a real number or an array of finite times in s; got "
                                f"{str(t)[:40]!s}") from exc
    if not np.all(np.isfinite(t_arr)):
        raise InvalidInputError(f"t must be finite; got {t!r}")
    if x.ndim == 1 and t_arr.ndim != 0:
        raise InvalidInputError(f"t must be a scalar for a single state; got shape {t_arr.shape}")
    if x.ndim == 2 and t_arr.ndim != 0 and t_arr.shape != (x.shape[0],):
        raise InvalidInputError(
            f"t must be a scalar or have shape ({x.shape[0]},) for a batch of {x.shape[0]} states; "
            f"got shape {t_arr.shape}"
        )
    return t_arr
