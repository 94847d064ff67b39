"""The property tests' budget: how many generated cases each Hypothesis test runs.

Every property test here is derandomized (``derandomize=True``): its cases are a fixed
sequence drawn from the test's own strategies, the same on every machine and run, so a
failure reproduces. The README's test command runs each test's *quick* budget, about a fifth
of its *thorough* one (never fewer than 40 cases), so that the whole suite fits its time
budget (issue 24: at most 6 minutes on two cores). Before a release, and after a change to
the model, the law or the generated kernels, run the thorough budget::

    HIERLIN_FUZZ=thorough python -m pytest -q tests/test_fuzz.py tests/test_model.py \\
        tests/test_taylor.py tests/test_rotors.py tests/test_slack.py tests/test_simulate_fuzz.py

(README.md, "Two commands"). The quick cases are the first ones of the thorough sequence's kind, not a
subset of its failures: a bug the thorough run finds may pass the quick one, which is why
both exist.
"""
import os

#: ``HIERLIN_FUZZ``: ``quick`` (the default) or ``thorough``.
MODE = os.environ.get("HIERLIN_FUZZ", "quick").strip().lower() or "quick"
if MODE not in ("quick", "thorough"):
    raise RuntimeError(f"HIERLIN_FUZZ must be 'quick' or 'thorough'; got {MODE!r}")

#: The quick budget's share of the thorough one, and its floor.
QUICK_SHARE, QUICK_FLOOR = 0.2, 40


def examples(thorough: int) -> int:
    """The number of cases a property test runs: ``thorough`` under ``HIERLIN_FUZZ=thorough``,
    else a fifth of it (at least :data:`QUICK_FLOOR`, at most ``thorough``)."""
    if MODE == "thorough":
        return thorough
    return min(thorough, max(QUICK_FLOOR, round(QUICK_SHARE * thorough)))
