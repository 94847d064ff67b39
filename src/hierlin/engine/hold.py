"""A plant over one control period with its input held: the classical RK4 substeps of the hold
(:func:`hold_interval`, the one Python statement of them; ``codegen/plant.c`` performs the same
operations in the same order in C) and Simpson's weights for a quantity averaged over the
period (:func:`simpson_weights`), which the sampled-data and robust laws use for their
one-period averages. Pure numerics: ``rhs(t, x, u)`` is any right-hand side.
"""

from __future__ import annotations

import numpy as np

__all__ = ["hold_interval", "simpson_weights"]

def hold_interval(rhs, x, u, t, h, n_sub):
    """``n_sub`` classical RK4 substeps of length ``h`` from ``t`` of ``rhs(t, x, u)`` with the
    input ``u`` held (the plant over one control period); (x, finite?), stopped after the first
    non-finite substep."""
    for j in range(n_sub):
        tj = t + j * h
        k1 = rhs(tj, x, u)
        k2 = rhs(tj + h / 2, x + h / 2 * k1, u)
        k3 = rhs(tj + h / 2, x + h / 2 * k2, u)
        k4 = rhs(tj + h, x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(x)):
            return x, False
    return x, True


def simpson_weights(n: int) -> np.ndarray:
    """The weights of Simpson's rule averaging n + 1 equally spaced samples over a period
    (n even): (1, 4, 2, 4, ..., 4, 1) / (3 n); they sum to 1.

    Parameters
    ----------
    n : int
        Even number of intervals.

    Returns
    -------
    numpy.ndarray, shape (n + 1,)
    """
    w = np.ones(n + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return w / (3.0 * n)
