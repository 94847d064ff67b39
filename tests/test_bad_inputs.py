"""Every bad input tried, and the error it gets. The same table is in docs/bad-inputs.md
(a test checks that they agree)."""
import re
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
from hierlin.quadload.analytic import analytic_solution
from hierlin.quadload.flatness import flat_to_state

X0 = hl.paper_initial_state()


def _with(**changes):
    x = X0.copy()
    for sl, val in changes.items():
        a, b = map(int, sl[1:].split("_"))
        x[a:b] = val
    return x


_M = hl.QuadLoad()
_C = hl.HierarchicalController(_M, hl.Saddle(7.0))


class _Short(hl.Reference):
    max_order = 4

    def derivatives(self, t, order):
        return np.zeros(np.shape(t) + (order + 1, 4))


# (id, what is wrong, call, error class, message must contain)
BAD_INPUTS = [
    ("state-short", "state of 18 entries", lambda: _C(0.0, np.zeros(18)), hl.InvalidInputError, "shape"),
    ("state-3d", "state batch of rank 3", lambda: _C(0.0, np.zeros((2, 2, 19))), hl.InvalidInputError, "shape"),
    ("state-nan", "NaN in the state", lambda: _C(0.0, _with(s7_8=np.nan)), hl.InvalidInputError, "NaN"),
    ("state-inf", "Inf in the state", lambda: _C(0.0, _with(s10_11=np.inf)), hl.InvalidInputError, "NaN or Inf"),
    ("state-str", "state of strings", lambda: _C(0.0, np.array(["1"] * 19)), hl.InvalidInputError, "real numbers"),
    ("state-object", "state of Python objects", lambda: _C(0.0, np.array([None] * 19)), hl.InvalidInputError, "real numbers"),
    ("q-nonunit", "‖q‖ = 1.001", lambda: _C(0.0, _with(s0_1=1.001)), hl.InvalidInputError, "unit norm"),
    ("q-zero", "q = 0", lambda: _C(0.0, _with(s0_4=0.0)), hl.InvalidInputError, "unit norm"),
    ("p-nonunit", "‖p‖ = 0.9", lambda: _C(0.0, _with(s15_16=-0.9)), hl.InvalidInputError, "unit norm"),
    ("p-omega", "(p, omega) != 0 (cable torsion)", lambda: _C(0.0, _with(s18_19=0.3)), hl.InvalidInputError, "orthogonal"),
    ("normalize-far", "normalize=True for ‖q‖ = 1.5", lambda: _C(0.0, _with(s0_1=1.5), normalize=True), hl.InvalidInputError, "unit norm"),
    ("batch-row", "bad row in a batch", lambda: _C(0.0, np.stack([X0, _with(s0_1=2.0)])), hl.InvalidInputError, r"x\[1\]"),
    ("t-nan", "t = NaN", lambda: _C(np.nan, X0), hl.InvalidInputError, "t must be finite"),
    ("t-str", "t = 'now'", lambda: _C("now", X0), hl.InvalidInputError, "t must be a real number"),
    ("t-shape", "t of length 3 for one state", lambda: _C(np.zeros(3), X0), hl.InvalidInputError, "scalar"),
    ("t-batch", "t of length 3 for 2 states", lambda: _C(np.zeros(3), np.stack([X0, X0])), hl.InvalidInputError, r"\(2,\)"),
    ("u-short", "input of 3 entries", lambda: _M.dynamics(X0, np.zeros(3)), hl.InvalidInputError, "shape"),
    ("u-nan", "NaN in the input", lambda: _M.dynamics(X0, [np.nan, 0, 0, 0]), hl.InvalidInputError, "NaN"),
    ("xu-batch", "state batch of 2, input batch of 3", lambda: _M.dynamics(np.stack([X0, X0]), np.zeros((3, 4))), hl.InvalidInputError, "same length"),
    ("m_B-zero", "m_B = 0", lambda: hl.QuadLoadParams(m_B=0.0), hl.InvalidInputError, "m_B must be positive"),
    ("m_L-neg", "m_L = -0.1", lambda: hl.QuadLoadParams(m_L=-0.1), hl.InvalidInputError, "m_L must be positive"),
    ("l-inf", "l = inf", lambda: hl.QuadLoadParams(l=np.inf), hl.InvalidInputError, "l must be positive and finite"),
    ("g-str", "g = '9.81'", lambda: hl.QuadLoadParams(g="9.81"), hl.InvalidInputError, "g must be a real number"),
    ("J-indef", "J_B with a negative eigenvalue", lambda: hl.QuadLoadParams(J_B=(1e-3, 1e-3, -1e-3)), hl.InvalidInputError, "positive definite"),
    ("J-asym", "J_B not symmetric", lambda: hl.QuadLoadParams(J_B=((1, 0.5, 0), (0, 1, 0), (0, 0, 1))), hl.InvalidInputError, "symmetric"),
    ("period-zero", "Saddle(period=0)", lambda: hl.Saddle(period=0.0), hl.InvalidInputError, "period must be positive"),
    ("period-nan", "Saddle(period=nan)", lambda: hl.Saddle(period=np.nan), hl.InvalidInputError, "finite"),
    ("hover-shape", "Hover(position=(0, 0))", lambda: hl.Hover(position=(0.0, 0.0)), hl.InvalidInputError, "3 finite numbers"),
    ("ref-short", "reference smooth to order 4 only", lambda: hl.HierarchicalController(_M, _Short()), hl.InvalidInputError, "order 6 is needed"),
    ("ref-type", "a function as reference", lambda: hl.HierarchicalController(_M, lambda t: t), hl.InvalidInputError, "Reference"),
    ("ref-order", "derivatives(t, -1)", lambda: hl.Saddle().derivatives(0.0, -1), hl.InvalidInputError, "nonnegative integer"),
    ("gain-unstable", "gain making A + BF unstable", lambda: hl.HierarchicalController(_M, hl.Saddle(), gains=[[1, 1], None, None, None]), hl.InvalidInputError, "Hurwitz"),
    ("gain-length", "gain row of the wrong length", lambda: hl.HierarchicalController(_M, hl.Saddle(), gains=[None, [-1, -2], None, None]), hl.InvalidInputError, "length 6"),
    ("gain-count", "3 gains for 4 outputs", lambda: hl.HierarchicalController(_M, hl.Saddle(), gains=[None] * 3), hl.InvalidInputError, "one entry per output"),
    ("lqr-R", "LQR with R = 0", lambda: hl.lqr_gain(2, R=0.0), hl.InvalidInputError, "R must be"),
    ("poles-complex", "unpaired complex pole", lambda: hl.pole_gain([-1 + 1j, -2]), hl.InvalidInputError, "conjugate"),
    ("backend", "backend='gpu'", lambda: hl.HierarchicalController(_M, hl.Saddle(), backend="gpu"), hl.InvalidInputError, "backend must be"),
    ("model-type", "model that is not a QuadLoad", lambda: hl.HierarchicalController("drone", hl.Saddle()), hl.InvalidInputError, "QuadLoad"),
    ("sim-t_end", "t_end = -1", lambda: hl.simulate(_M, _C, X0, t_end=-1.0), hl.InvalidInputError, "t_end must be a positive finite number"),
    ("sim-method", "method = 'Euler'", lambda: hl.fly(_M, _C, X0, t_end=1.0, method="Euler"), hl.InvalidInputError, "method must be"),
    ("sim-rtol", "rtol = 0", lambda: hl.fly(_M, _C, X0, t_end=1.0, rtol=0.0), hl.InvalidInputError, "rtol must be a positive finite number"),
    ("sim-teval", "t_eval decreasing", lambda: hl.simulate(_M, _C, X0, t_end=1.0, t_eval=[0.5, 0.1]), hl.InvalidInputError, "t_eval"),
    ("sim-x0-batch", "a batch as x0", lambda: hl.simulate(_M, _C, np.stack([X0, X0]), t_end=1.0), hl.InvalidInputError, "x0 must be a single state"),
    ("sim-integrator", "integrator = 'rk4'", lambda: hl.simulate(_M, _C, X0, t_end=1.0, integrator="rk4"), hl.InvalidInputError, "integrator must be"),
    ("singular-beta1", "p3 = 0 and (p, R e3) = 0 (load level with the drone)", lambda: _C(0.0, _with(s13_16=[1.0, 0.0, 0.0])), hl.SingularStateError, "p3 = 0"),
    ("flat-freefall", "flat outputs in free fall", lambda: flat_to_state(np.vstack([np.zeros((2, 3)), [0, 0, -9.81], np.zeros((4, 3))]), np.zeros(3)), hl.SingularStateError, "free fall"),
    ("flat-shape", "flat outputs of 6 orders", lambda: flat_to_state(np.zeros((6, 3)), np.zeros(3)), hl.InvalidInputError, r"\(\.\.\., 7, 3\)"),
    ("analytic-t", "negative times for the analytic solution", lambda: analytic_solution(_C, X0, [-1.0, 0.0]), hl.InvalidInputError, "nonnegative"),
    ("layer-square", "layer with 1 output and 2 inputs", lambda: hl.Layer((_M.symbolic().states[9],), ("f", "M1")), hl.LinearizationError, "square"),
]


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_gets_the_packages_error(case):
    _, _, call, err, match = case
    with pytest.raises(err, match=match) as info:
        call()
    assert isinstance(info.value, hl.HierlinError)


def test_documented_table_matches():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "bad-inputs.md").read_text()
    rows = re.findall(r"^\| `([A-Za-z0-9_-]+)` \|", doc, flags=re.M)
    assert rows == [c[0] for c in BAD_INPUTS]
    assert len(rows) >= 20


def doc_table() -> str:
    """The Markdown of docs/bad-inputs.md (python tests/test_bad_inputs.py rewrites it)."""
    lines = ["# Bad inputs and the errors they get", "",
             "Each row is a test (`tests/test_bad_inputs.py`); the message quoted is the start of "
             "what the error says.", "",
             "| id | bad input | error | message (start) |", "|---|---|---|---|"]
    for cid, what, call, err, _ in BAD_INPUTS:
        try:
            call()
            msg = "(no error!)"
        except hl.HierlinError as exc:
            msg = str(exc).replace("|", "\\|").replace("\n", " ")
            msg = msg[:140] + ("…" if len(msg) > 140 else "")
        lines.append(f"| `{cid}` | {what} | `{err.__name__}` | {msg} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    (Path(__file__).resolve().parents[1] / "docs" / "bad-inputs.md").write_text(doc_table())
