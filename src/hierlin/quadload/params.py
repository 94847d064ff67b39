"""Physical parameters of the quadrotor with a cable-suspended load (paper Table 2)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["QuadLoadParams"]


def _default_inertia() -> tuple:
    return ((2e-3, 0.0, 0.0), (0.0, 2e-3, 0.0), (0.0, 0.0, 4e-3))


@dataclass(frozen=True)
class QuadLoadParams:
    """Physical parameters, validated when built (defaults: paper Table 2).

    Parameters
    ----------
    m_B : float
        Drone mass in kg (default 0.2).
    m_L : float
        Load mass in kg (default 0.1).
    J_B : array_like, shape (3, 3) or (3,)
        Drone inertia in kg m^2, body frame; a length-3 sequence means a diagonal matrix
        (default diag(2, 2, 4) 1e-3). Must be symmetric positive definite.
    l : float
        Cable length in m (default 1).
    g : float
        Gravitational acceleration in m/s^2 along -e3 (default 9.81).
    """

    m_B: float = 0.2
    m_L: float = 0.1
    J_B: tuple = field(default_factory=_default_inertia)
    l: float = 1.0
    g: float = 9.81

    def __post_init__(self):
        for name in ("m_B", "m_L", "l", "g"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise InvalidInputError(f"{name} must be a real number; got {value!r}")
            if not np.isfinite(value) or value <= 0:
                raise InvalidInputError(
                    f"{name} must be positive and finite; got {name} = {value!r}"
                )
            object.__setattr__(self, name, float(value))
        try:
            J = np.array(self.J_B, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"J_B must be a 3x3 matrix or 3 diagonal entries; got {self.J_B!r}") from exc
        if J.shape == (3,):
            J = np.diag(J)
        if J.shape != (3, 3) or not np.all(np.isfinite(J)):
            raise InvalidInputError(
                f"J_B must be a finite 3x3 matrix or 3 diagonal entries in kg m^2; got {self.J_B!r}"
            )
        if not np.allclose(J, J.T, rtol=0, atol=1e-12 * np.abs(J).max()):
            raise InvalidInputError(f"J_B must be symmetric; got {J.tolist()}")
        eig = np.linalg.eigvalsh(J)
        if eig.min() <= 0:
            raise InvalidInputError(
                f"J_B must be positive definite; its eigenvalues are {eig.tolist()}"
            )
        object.__setattr__(self, "J_B", tuple(tuple(float(v) for v in row) for row in J))

    @property
    def J(self) -> np.ndarray:
        """The inertia as a new (3, 3) array, kg m^2."""
        return np.array(self.J_B)

    @property
    def m_total(self) -> float:
        """m_B + m_L in kg."""
        return self.m_B + self.m_L

    def as_dict(self) -> dict:
        """Plain-Python form for metadata files."""
        return {"m_B": self.m_B, "m_L": self.m_L, "J_B": [list(r) for r in self.J_B],
                "l": self.l, "g": self.g}
