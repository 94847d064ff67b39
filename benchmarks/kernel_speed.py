"""Speed of the compiled controller kernel against a baseline revision, measured in one run.

    python benchmarks/kernel_speed.py                      # baseline: f3ae72b (before issue #14 item 5)
    python benchmarks/kernel_speed.py --baseline REV --rounds 5

Each round runs the baseline's and this tree's ``src`` in new processes, one after the other
(a fresh kernel cache per run of this script, so the first round includes no build in its
timings: every child builds or loads before it measures). The table gives, per measurement,
the median over the rounds and the ratio this tree / baseline in speed. The development
machine is shared (other processes come and go), so read the medians, and the spread
(min..max over rounds) beside them.

Measurements (the quad-load with the paper's Saddle, T = 7 s):
* one call: ``ctrl.control_unchecked(t, x)`` on one state; on 1000 different states near
  hover with 1000 different times (arrays made beforehand, as a loop holds its state); the same
  with ``out=`` (this tree only); with ``X[i]`` taken in the loop (the view costs too);
  ``ctrl(t, x)`` (checked) on the varied states;
* batch: ``ctrl(T, X)``, 10,000 states, a time per state and one shared time, on all cores
  (two here) and on one.

Benchmarks are not tests: the tests check correctness only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def varied_states(n: int, seed: int = 14):
    """n regular states near hover (unit q and p, omega orthogonal to p) and n times in [0, 14]
    s: (t, X), X C-contiguous (n, 19)."""
    rng = np.random.default_rng(seed)
    q = np.tile([1.0, 0, 0, 0], (n, 1)) + 0.1 * rng.normal(size=(n, 4)) * [0.3, 1, 1, 1]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = np.tile([0, 0, -1.0], (n, 1)) + 0.1 * rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    w = 0.1 * rng.normal(size=(n, 3))
    w -= np.sum(w * p, axis=1, keepdims=True) * p
    X = np.ascontiguousarray(np.concatenate([q, 0.1 * rng.normal(size=(n, 3)), rng.normal(size=(n, 3)),
                                             rng.normal(size=(n, 3)), p, w], axis=1))
    return rng.uniform(0.0, 14.0, n), X


CHILD = r"""
import json, sys, time, timeit, numpy as np
import hierlin as hl
sys.path.insert(0, BENCH)
from kernel_speed import varied_states
c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
rng = np.random.default_rng(15)
n = 1000
t, X = varied_states(n)
tl, xl = [float(a) for a in t], [np.array(row) for row in X]
med = lambda f, number, repeat=7: float(np.median(timeit.repeat(f, number=number, repeat=repeat)) / number)
f = c.control_unchecked
res = {}
x0 = xl[0]
res["unchecked, one state [us]"] = med(lambda: f(0.3, x0), 20000) * 1e6
def varied():
    for ti, xi in zip(tl, xl): f(ti, xi)
res["unchecked, 1000 varied states [us]"] = med(varied, 20) / n * 1e6
try:
    f(0.3, x0, out=np.empty(4))
    o = np.empty(4)
    def varied_out():
        for ti, xi in zip(tl, xl): f(ti, xi, out=o)
    res["unchecked out=, varied states [us]"] = med(varied_out, 20) / n * 1e6
except TypeError:
    pass
def indexed():
    for i in range(n): f(tl[i], X[i])
res["unchecked, X[i] in the loop [us]"] = med(indexed, 20) / n * 1e6
def checked():
    for ti, xi in zip(tl, xl): c(ti, xi)
res["checked ctrl(t, x), varied states [us]"] = med(checked, 20) / n * 1e6
N = 10000
idx = rng.integers(0, n, N)
XB, TB = np.ascontiguousarray(X[idx]), np.ascontiguousarray(t[idx])
# every state regular: the kernel answers the whole batch (a refused row would time the Python path)
assert c._ev.batch(TB, XB, check=True) is not None and c._ev.batch(0.3, XB, check=True) is not None
time.sleep(1.0)   # BLAS threads of the LQR design asleep (docs/speed.md, Noise)
threads = c.nthreads
for nth in (threads, 1):
    c.nthreads = nth
    res[f"batch, a time per state, {nth} thread(s) [states/s]"] = N / med(lambda: c(TB, XB), 5)
    res[f"batch, one shared time, {nth} thread(s) [states/s]"] = N / med(lambda: c(0.3, XB), 5)
print(json.dumps(res))
"""


def run(src: Path, cache: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), HIERLIN_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1")
    code = f"BENCH = {str(Path(__file__).resolve().parent)!r}\n" + CHILD
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="f3ae72b", help="git revision to compare with")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        base.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline, "src"], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        cache = str(Path(tmp) / "cache")
        runs = {"baseline": [], "this tree": []}
        for _ in range(args.rounds):
            runs["baseline"].append(run(base / "src", cache))
            runs["this tree"].append(run(ROOT / "src", cache))
    print(f"baseline {args.baseline}, {args.rounds} rounds, medians (min..max); ratio = speed-up of this tree")
    print()
    print("| measurement | baseline | this tree | ratio |")
    print("|---|---|---|---|")
    for key in runs["this tree"][0]:
        new = np.array([r[key] for r in runs["this tree"]])
        old = np.array([r[key] for r in runs["baseline"] if key in r])
        fmt = (lambda v: f"{v:.3g}") if "states/s" in key else (lambda v: f"{v:.3f}")
        cell = lambda a: f"{fmt(np.median(a))} ({fmt(a.min())}..{fmt(a.max())})" if a.size else "—"
        if old.size:
            ratio = np.median(new) / np.median(old) if "states/s" in key else np.median(old) / np.median(new)
            r = f"{ratio:.2f}x"
        else:
            r = ""
        print(f"| {key} | {cell(old)} | {cell(new)} | {r} |")


if __name__ == "__main__":
    main()
