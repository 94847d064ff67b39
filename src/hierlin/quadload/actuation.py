"""The vehicle's input box: saturation of u = [f, M1, M2, M3] (N, N m).

The laws (their capture tests and anti-windup), the loops (the applied input) and the studies
(certificates, limits) read the same :class:`ActuatorLimits`; it is data of the quad-load's
input, so it sits with the model, below every one of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hierlin.errors import InvalidInputError

__all__ = ["ActuatorLimits"]

@dataclass(frozen=True)
class ActuatorLimits:
    """Saturation of the input: f in [f_min, f_max] (N), |M_i| <= M_max[i] (N m).

    Parameters
    ----------
    f_max : float
        Largest thrust in N (default inf).
    f_min : float
        Smallest thrust in N (default 0: rotors do not push down).
    M_max : tuple of 3 floats
        Largest |M_i| in N m (default inf).
    """

    f_max: float = np.inf
    f_min: float = 0.0
    M_max: tuple = (np.inf, np.inf, np.inf)

    def __post_init__(self):
        M = np.broadcast_to(np.asarray(self.M_max, dtype=float), (3,))
        if np.isnan(self.f_max) or np.isnan(self.f_min) or np.any(np.isnan(M)):
            raise InvalidInputError(f"limits must not be NaN (use inf for no limit); got {self!r}")
        if not (self.f_max > self.f_min >= 0) or np.any(M <= 0):
            raise InvalidInputError(f"limits need f_max > f_min >= 0 and M_max > 0; got {self!r}")
        object.__setattr__(self, "M_max", tuple(M.tolist()))

    def apply(self, u: np.ndarray) -> np.ndarray:
        out = np.array(u, dtype=float)
        out[0] = min(max(out[0], self.f_min), self.f_max)
        out[1:4] = np.clip(out[1:4], -np.asarray(self.M_max), np.asarray(self.M_max))
        return out
