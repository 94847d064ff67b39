"""The naive baseline of the speed benchmarks: the same hierarchical linearization done in SymPy
(Lie derivatives with sympy.diff), then ``sympy.lambdify(..., cse=True)`` and NumPy for the
layer-by-layer evaluation. Written here from the model's fields, independent of hierlin's engine
(it shares only the model's vector fields, written once for numbers and symbols)."""

from __future__ import annotations

import numpy as np
import sympy as sp

import hierlin as hl
from hierlin.quadload.model import STATE_NAMES, control_affine_fields


def build(params=None):
    params = params or hl.QuadLoadParams()
    X = sp.symbols(STATE_NAMES)
    f0, g = control_affine_fields(list(X), params)
    f0 = [sp.sympify(e) for e in f0]
    g = [[sp.sympify(e) for e in gi] for gi in g]
    jet = {n: sp.symbols(f"{n}_0:9") for n in ("x_d", "y_d", "z_d", "psi_d", "v1")}

    def lbar(e, field):
        out = sum(sp.diff(e, xi) * fi for xi, fi in zip(X, field) if fi != 0)
        for js in jet.values():
            for k in range(8):
                if js[k] in e.free_symbols:
                    out += sp.diff(e, js[k]) * js[k + 1]
        return out

    def lie(e, field):
        return sum(sp.diff(e, xi) * fi for xi, fi in zip(X, field) if fi != 0)

    h1 = X[9] - jet["z_d"][0]
    xi1 = [h1, lbar(h1, f0)]
    beta1 = lie(xi1[1], g[0])
    b1 = lbar(xi1[1], f0)
    u1 = (jet["v1"][0] - b1) / beta1
    f1 = [a + gi * u1 for a, gi in zip(f0, g[0])]
    psi = sp.atan2(2 * (X[0] * X[3] + X[1] * X[2]), 1 - 2 * (X[2] ** 2 + X[3] ** 2))
    outs = [X[7] - jet["x_d"][0], X[8] - jet["y_d"][0], psi - jet["psi_d"][0]]
    degrees = (6, 6, 2)
    chains, rows, bs = [], [], []
    for h, r in zip(outs, degrees):
        chain = [h]
        for _ in range(r - 1):
            chain.append(lbar(chain[-1], f1))
        chains.append(chain)
        rows.append([lie(chain[-1], g[k]) for k in (1, 2, 3)])
        bs.append(lbar(chain[-1], f1))
    args = list(X) + [s for js in jet.values() for s in js]
    f_l1 = sp.lambdify(args, xi1 + [beta1, b1], modules="numpy", cse=True)
    flat = [e for c in chains for e in c] + [e for r in rows for e in r] + bs
    f_l2 = sp.lambdify(args, flat, modules="numpy", cse=True)
    return f_l1, f_l2


class NaiveController:
    """u = k(t, x) from the SymPy-lambdified expressions (LQR gains, Q = I, R = 1)."""

    def __init__(self, reference):
        self.ref = reference
        self.f1, self.f2 = build()
        self.F = [hl.lqr_gain(2), hl.lqr_gain(6), hl.lqr_gain(6), hl.lqr_gain(2)]
        M1 = hl.engine.gains.closed_loop_matrix(self.F[0])
        self.P1 = np.array([self.F[0] @ np.linalg.matrix_power(M1, k) for k in range(9)])

    def __call__(self, t, x):
        x = np.asarray(x, dtype=float)
        batch = x.ndim == 2
        X = x.T if batch else x
        R = self.ref.derivatives(t, 8)  # (..., 9, 4)
        R = R.transpose(2, 1, 0) if batch else R.T  # R[column][order] (-> over samples)
        zero = np.zeros(9) if not batch else np.zeros((9, x.shape[0]))
        jets = [R[0], R[1], R[2], R[3]]
        out1 = [np.broadcast_to(o, X[0].shape) for o in self.f1(*X, *[j for J in jets for j in J], *zero)]
        xi1 = np.array(out1[:2])
        v1 = self.F[0] @ xi1
        vjet = self.P1 @ xi1
        u1 = (v1 - out1[3]) / out1[2]
        out2 = [np.broadcast_to(o, X[0].shape) for o in self.f2(*X, *[j for J in jets for j in J], *vjet)]
        out2 = np.array(out2)
        xis = [out2[0:6], out2[6:12], out2[12:14]]
        beta = out2[14:23].reshape(3, 3, -1) if batch else out2[14:23].reshape(3, 3)
        b = out2[23:26]
        v = np.array([F @ z for F, z in zip(self.F[1:], xis)])
        if batch:
            M = np.linalg.solve(np.moveaxis(beta, -1, 0), np.moveaxis(v - b, -1, 0)[..., None])[..., 0]
            return np.column_stack([u1, M])
        return np.concatenate([[u1], np.linalg.solve(beta, v - b)])
