"""Every bound below 1e-6 in tests/ says where it comes from (tests/tolerances.py).

A number below 1e-6 in an assertion (``assert``, ``approx``, ``allclose``, ``isclose``, an
``assert_*`` helper, a ``*tol*`` / ``rel`` / ``abs`` keyword or default), in an assignment to a
name with TOL or BOUND in it, or in a ``parametrize`` with a ``tol`` column is a bound. It is either
a name of tests/tolerances.py (whose docstrings derive it from the float type, the operation
count, the integrator's settings and the horizon) or carries its derivation in a comment that
starts with ``tol:`` on its statement or on the line above. Solver settings (``rtol=`` /
``atol=`` given to ``simulate``, ``Solver``, ``solve_ivp`` ...) are not bounds.
"""
from __future__ import annotations

import io
import re
import tokenize
from pathlib import Path

import pytest

HERE = Path(__file__).parent

#: Calls whose rtol/atol keywords set an integrator, not a bound.
SOLVER_CALLS = {"simulate", "fly", "Solver", "solve_ivp", "run_ode", "simulate_batch", "simulate_slack", "run_slack",
                "analytic_solution", "certify", "reference_state", "odeint", "simulate_many"}

BOUND_WORDS = re.compile(r"\bassert|approx\(|allclose\(|isclose\(|tol\w*\s*=|\brel\s*=|\babs\s*=")

#: A statement that keeps a bound in a name (``RTOL = 1e-9``, ``BATCH_BOUND = ...``) or a
#: parametrized case's tolerance column (``@pytest.mark.parametrize("r, tol", [...])``).
NAMED_BOUND = re.compile(r"^\s*\w*(?:TOL|BOUND)\w*\s*=[^=]|^\s*@pytest\.mark\.parametrize\(\s*[\"'][^\"']*\b\w*tol\b",
                         re.IGNORECASE)

LIMIT = 1e-6


def _statements(text: str):
    """Yield (first line, last line, tokens) for each logical line of a Python source."""
    toks = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type in (tokenize.NEWLINE, tokenize.ENDMARKER):
            if toks:
                yield toks[0].start[0], tok.start[0], toks
            toks = []
        elif tok.type not in (tokenize.NL, tokenize.INDENT, tokenize.DEDENT):
            toks.append(tok)


def _small(tok) -> bool:
    try:
        value = float(tok.string.replace("_", ""))
    except ValueError:
        return False
    return 0.0 < value < LIMIT


def bare_bounds(path: Path) -> list:
    """The lines of ``path`` with a bound below 1e-6 that neither is a named tolerance nor has
    a ``tol:`` comment."""
    text = path.read_text()
    lines = text.splitlines()
    found = []
    for first, last, toks in _statements(text):
        code = " ".join(t.string for t in toks if t.type != tokenize.COMMENT)
        if not (BOUND_WORDS.search(code) or NAMED_BOUND.search(lines[first - 1])):
            continue
        comments = " ".join(t.string for t in toks if t.type == tokenize.COMMENT)
        above = lines[first - 2].strip() if first >= 2 else ""
        if "tol:" in comments or (above.startswith("#") and "tol:" in above):
            continue
        calls = []  # the enclosing call's name at each open parenthesis
        prev = prev2 = None
        for tok in toks:
            if tok.type == tokenize.OP and tok.string in "([{":
                calls.append(prev.string if prev is not None and prev.type == tokenize.NAME else None)
            elif tok.type == tokenize.OP and tok.string in ")]}":
                if calls:
                    calls.pop()
            elif tok.type == tokenize.NUMBER and _small(tok):
                setting = (prev2 is not None and prev2.string in ("rtol", "atol") and prev.string == "="
                           and calls and calls[-1] in SOLVER_CALLS)
                if not setting:
                    found.append(f"{path.name}:{tok.start[0]}: {lines[tok.start[0] - 1].strip()}")
            if tok.type != tokenize.COMMENT:
                prev2, prev = prev, tok
    return found


def test_the_scanner_finds_a_bare_bound_and_accepts_a_derived_one(tmp_path):
    f = tmp_path / "test_x.py"
    f.write_text("import numpy as np\n"
                 "def test_a():\n"
                 "    assert abs(1.0 - 1.0) <= 1e-12\n"                      # bare: found
                 "    np.testing.assert_allclose(1.0, 1.0, rtol=1e-9)\n"      # bare: found
                 "    # tol: ten operations in double, 10·eps\n"
                 "    assert abs(1.0 - 1.0) <= 1e-14\n"                      # derived above
                 "    assert abs(0.0) <= 1e-13  # tol: FEW_OPS\n"            # derived on its line
                 "    r = simulate(m, c, x, 1.0, rtol=1e-12, atol=1e-14)\n"  # a setting
                 "    assert r.status == simulate(m, c, x, 1.0, rtol=1e-12).status\n"  # a setting
                 "    x = 1e-9 * np.ones(3)\n"                              # not a bound
                 "RTOL_U = 1e-9\n"                                          # bare: a bound in a name
                 "@pytest.mark.parametrize('r, tol', [(1, 1e-14), (7, 1e-8)])\n"  # bare: cases' bounds
                 "def test_b(r, tol):\n"
                 "    pass\n"
                 "STEP = 1e-9\n")                                           # not a bound
    got = bare_bounds(f)
    assert [g.split(":")[1] for g in got] == ["3", "4", "11", "12", "12"], got


@pytest.mark.parametrize("path", sorted(p.name for p in HERE.glob("*.py") if p.name not in ("tolerances.py",)))
def test_every_small_bound_is_derived(path):
    bare = bare_bounds(HERE / path)
    assert not bare, ("bounds below 1e-6 without a derivation (use tests/tolerances.py or a '# tol:' "
                      "comment):\n" + "\n".join(bare))
