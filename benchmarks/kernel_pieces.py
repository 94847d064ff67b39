"""The pieces of the generated controller kernel timed from a small C harness, one core, this
tree against a baseline revision in one run.

    python benchmarks/kernel_pieces.py                       # baseline: f3ae72b
    python benchmarks/kernel_pieces.py --baseline REV --runs 5

Each tree builds the quad-load's kernel for the paper's Saddle (T = 7 s) in a new process; the
harness ``#include``s the generated extension source (so it calls its static functions: the
reference jet, the state check, the one-state kernel, a batch block), is compiled with the
kernel's own flags and run over 10,000 states near hover with their own times
(:func:`kernel_speed.varied_states`), best of 15 passes per piece; the runs alternate between
the trees and the table gives the median over the runs (min..max) in ns per state. The ctx
layout is the same in both revisions (hierlin.codegen.abi); the batch block's signature is not
(a jet shared by the block was added), the harness takes either.

Benchmarks are not tests: the tests check correctness only.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from kernel_speed import ROOT, varied_states  # noqa: E402

CHILD = r"""
import sys
from pathlib import Path
import numpy as np
import hierlin as hl
from hierlin.codegen.build import cache_dir
c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
np.asarray(c.kernel_handle()[1], dtype=float).tofile(sys.argv[1])
print(sorted(cache_dir().glob("*/_hierlin_*.c"), key=lambda p: p.stat().st_mtime)[-1])
"""

HARNESS = r"""
#include KSRC
#include <time.h>
static double now(void) { struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts); return ts.tv_sec + 1e-9 * ts.tv_nsec; }
static double *readf(const char *name, long *count)
{
    FILE *f = fopen(name, "rb"); long b; double *d;
    if (!f) { perror(name); exit(1); }
    fseek(f, 0, SEEK_END); b = ftell(f); fseek(f, 0, SEEK_SET);
    d = malloc(b); if (fread(d, 1, b, f) != (size_t)b) exit(1); fclose(f); *count = b / 8; return d;
}
#define TIME(label, body) { double best = 1e9; int rep; for (rep = 0; rep < 15; rep++) { double t0 = now(), e; body; \
    e = now() - t0; if (e < best) best = e; } printf("%s\t%.2f\n", label, best / N * 1e9); }
int main(int argc, char **argv)
{
    long nc, nx, nt; double *C = readf(argv[1], &nc), *X = readf(argv[2], &nx), *T = readf(argv[3], &nt);
    ctx_t s; Py_ssize_t N = nt, i, blk, nb = (N + LANES - 1) / LANES, row; volatile int sink = 0;
    double *U = malloc(N * NU * 8), *D = malloc(N * NL * 8), *R = malloc(N * 4 * (KREF + 1) * 8);
    if (parse_ctx(C, nc, &s)) { printf("bad ctx\n"); return 1; }
    TIME("reference jet, one state", for (i = 0; i < N; i++) hl_reference(s.kind, s.rp, T[i], KREF, R + i * 4 * (KREF + 1)));
    TIME("state check, one state", for (i = 0; i < N; i++) sink += check_state(X + i * NX, &s));
    TIME("one-state kernel, jet given", for (i = 0; i < N; i++) sink += hl_kernel(X + i * NX, R + i * 4 * (KREF + 1), s.P, s.F, U + i * NU, D + i * NL, NULL, NULL));
    TIME("control_one (jet + kernel), unchecked", for (i = 0; i < N; i++) sink += control_one(T[i], X + i * NX, NULL, &s, U + i * NU, D + i * NL, 0, NULL, NULL));
#ifdef SHARED_JET
    {
        hv shared[4 * (KREF + 1)]; double jet[4 * (KREF + 1)];
        hl_reference(s.kind, s.rp, T[0], KREF, jet);
        for (i = 0; i < 4 * (KREF + 1); i++) shared[i] = jet[i] - hv_zero;
        TIME("batch block, a time per state, checked", for (blk = 0; blk < nb; blk++) sink += batch_block(blk, N, N, T, X, NULL, NULL, U, D, NULL, &s, 1, &row));
        TIME("batch block, one shared time, checked", for (blk = 0; blk < nb; blk++) sink += batch_block(blk, N, 1, T, X, NULL, shared, U, D, NULL, &s, 1, &row));
    }
#else
    TIME("batch block, a time per state, checked", for (blk = 0; blk < nb; blk++) sink += batch_block(blk, N, N, T, X, NULL, U, D, NULL, &s, 1, &row));
    TIME("batch block, one shared time, checked", for (blk = 0; blk < nb; blk++) sink += batch_block(blk, N, 1, T, X, NULL, U, D, NULL, &s, 1, &row));
#endif
    return sink == 12345;
}
"""


def build_harness(tree: Path, work: Path, tag: str) -> Path:
    """Build the tree's kernel in a new process and the harness around its source."""
    env = {"PYTHONPATH": str(tree), "HIERLIN_CACHE_DIR": str(work / f"cache-{tag}"), "PATH": "/usr/bin:/bin",
           "OPENBLAS_NUM_THREADS": "1"}
    src = Path(subprocess.run([sys.executable, "-c", CHILD, str(work / f"ctx-{tag}.bin")], env=env,
                              capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])
    text = src.read_text()
    harness = work / f"harness-{tag}.c"
    harness.write_text(HARNESS.replace("KSRC", f'"{src}"'))
    sys.path.insert(0, str(ROOT / "src"))
    from hierlin.codegen.build import CFLAGS, compiler

    flags = [f for f in CFLAGS if f not in ("-shared", "-fPIC")]
    exe = work / f"harness-{tag}"
    cmd = [compiler(), *flags, "-D_POSIX_C_SOURCE=200809L", *(["-DSHARED_JET"] if "shared_ref" in text else []),
           f"-I{sysconfig.get_paths()['include']}", f"-I{np.get_include()}", str(harness), "-o", str(exe),
           f"-L{sysconfig.get_config_var('LIBDIR')}", f"-Wl,-rpath,{sysconfig.get_config_var('LIBDIR')}",
           f"-lpython{sysconfig.get_config_var('LDVERSION')}", "-lm"]
    subprocess.run(cmd, check=True, capture_output=True)
    return exe


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="f3ae72b", help="git revision to compare with")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline, "src"], capture_output=True,
                                 check=True).stdout
        (work / "baseline").mkdir()
        subprocess.run(["tar", "-x", "-C", str(work / "baseline")], input=archive, check=True)
        exes = {"baseline": build_harness(work / "baseline" / "src", work, "baseline"),
                "this tree": build_harness(ROOT / "src", work, "this")}
        t, X = varied_states(10000)
        X.tofile(work / "X.bin")
        t.tofile(work / "T.bin")
        times: dict = {}
        for _ in range(args.runs):
            for tag, exe in exes.items():
                ctx = work / ("ctx-baseline.bin" if tag == "baseline" else "ctx-this.bin")
                out = subprocess.run([str(exe), str(ctx), str(work / "X.bin"), str(work / "T.bin")],
                                     capture_output=True, text=True).stdout
                for line in out.strip().splitlines():
                    key, val = line.split("\t")
                    times.setdefault(key, {}).setdefault(tag, []).append(float(val))
    print(f"ns per state on one core, baseline {args.baseline}, {args.runs} alternating runs: median (min..max)")
    print()
    print("| piece | baseline | this tree | ratio |")
    print("|---|---|---|---|")
    for key, d in times.items():
        old, new = d["baseline"], d["this tree"]
        cell = lambda a: f"{statistics.median(a):.0f} ({min(a):.0f}..{max(a):.0f})"
        print(f"| {key} | {cell(old)} | {cell(new)} | {statistics.median(old) / statistics.median(new):.2f}x |")


if __name__ == "__main__":
    main()
