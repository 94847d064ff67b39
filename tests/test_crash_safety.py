"""Crash safety: ``hierlin reproduce`` and ``hierlin montecarlo`` killed with SIGKILL at seeded
random moments leave no final file that is partial or foreign and no temporary under a final
name, and a rerun (reproduce) or ``--resume`` (montecarlo) ends with the bytes of an
uninterrupted run. A killed local Monte Carlo worker costs nothing but its sample's retry.

The delays are drawn from the measured length of an uninterrupted run (the reference), so the
kills fall everywhere in a run, the writing phase included, whatever the machine's speed.
"""
import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hierlin.studies.reproduce import OUTPUT_FILES

#: Kills per test. The moments are stratified (one drawn in each of TRIALS equal slices of the
#: run, in a seeded random order), so a few kills cover the whole run, the writing phase included.
TRIALS = 8


def _moments(rng, lo: float, hi: float, n: int = TRIALS):
    """n fractions of a run, one uniform in each of n equal slices of [lo, hi], shuffled."""
    edges = np.linspace(lo, hi, n + 1)
    return list(rng.permutation(rng.uniform(edges[:-1], edges[1:])))
MC_ARGS = ["montecarlo", "--n", "6", "--t-end", "0.4", "--rate", "100", "--executor", "local"]


def _start(args):
    """The command line in its own session (its process group is killed whole: the Monte Carlo
    workers too)."""
    return subprocess.Popen([sys.executable, "-m", "hierlin.cli", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)


def _run(args, timeout=300):
    t0 = time.perf_counter()
    proc = _start(args)
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err.decode()[-3000:]
    return time.perf_counter() - t0


def _kill_after(proc, delay):
    """SIGKILL the process group after ``delay`` s; True when the run had finished by then."""
    try:
        proc.wait(timeout=delay)
        proc.stderr.close()
        return True
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        return False


def _files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _visible(folder: Path) -> list:
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


def _same_except_timing(got: dict, ref: dict):
    assert sorted(got) == sorted(ref)
    for name in ref:
        if name == "timing.json":
            json.loads(got[name])  # a complete JSON file (wall time and machine differ)
        else:
            assert got[name] == ref[name], f"{name} differs"


def _swap_forever(target: Path, n_files: int = 8, size: int = 1 << 16):
    """The child of a fork: replace ``target`` by generation after generation through
    ``staged_dir`` (each generation's files hold its number), until it is killed."""
    from hierlin import _util

    try:
        gen = int((target / "f0").read_text().split()[0]) if target.exists() else 0
        while True:
            gen += 1
            with _util.staged_dir(target) as stage:
                for k in range(n_files):
                    (stage / f"f{k}").write_text(f"{gen}\n" * (size // (len(str(gen)) + 1)))
    finally:
        os._exit(0)


def test_staged_folder_killed_at_random_moments_is_old_or_new_whole(tmp_path):
    """The mechanism under every result folder, killed 60 times at random moments of its
    writing and swapping (a forked child, so no interpreter start per kill): the folder is
    always one generation whole, and nothing else is visible beside it."""
    target = tmp_path / "out"
    rng = np.random.default_rng(11)
    seen = set()
    for _ in range(60):
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child
            _swap_forever(target)
        time.sleep(rng.uniform(0.0, 0.03))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        assert _visible(tmp_path) == (["out"] if target.exists() else [])
        if target.exists():
            files = _files(target)
            assert sorted(files) == [f"f{k}" for k in range(8)]
            gens = {data.split(b"\n")[0] for data in files.values()}
            assert len(gens) == 1 and all(len(data) > 60000 for data in files.values()), gens
            seen |= gens
        for hidden in (p for p in tmp_path.iterdir() if p.name.startswith(".")):
            assert re.match(r"^\.out\.stage\.\d+\.", hidden.name), hidden.name
    assert len(seen) > 10  # the kills fell in many generations, not always before the first swap


def test_reproduce_killed_at_random_moments(tmp_path, reproduced):
    ref_dir = tmp_path / "ref" / "out"
    # the kernels are in the session's cache (the suite's reproduce, conftest.reproduced, built them): one timed reference
    wall = _run(["reproduce", "--out", ref_dir])
    ref = _files(ref_dir)
    assert sorted(ref) == sorted(OUTPUT_FILES)
    parent = tmp_path / "run"
    target = parent / "out"
    rng = np.random.default_rng(20240613)
    # a few kills end to end (the mechanism itself is killed 60 times in the test above)
    moments = _moments(rng, 0.02, 0.98, n=3)
    kills = runs = 0
    while moments:  # a run that finishes before its delay is not counted as a kill
        runs += 1
        assert runs <= 12, "runs keep finishing before their kill: the reference was slow"
        args = ["reproduce", "--out", target] + (["--force"] if target.exists() else [])
        t0 = time.perf_counter()
        finished = _kill_after(_start(args), moments[-1] * wall)
        if not finished:
            kills += 1
            moments.pop()
        else:  # the machine got faster (other load went away): aim at the new length
            wall = min(wall, time.perf_counter() - t0)
        # the folder is the old one or the new one, whole; nothing else is visible beside it
        if target.exists():
            _same_except_timing(_files(target), ref)
        else:
            assert not finished
        # (a kill before the run created --out's parent leaves no parent at all)
        assert (_visible(parent) if parent.exists() else []) == (["out"] if target.exists() else [])
        for hidden in (p for p in (parent.iterdir() if parent.exists() else ()) if p.name.startswith(".")):
            # a staging folder (or the probe of the writability check) of the killed run only
            assert re.match(r"^\.(out\.stage|hierlin-probe)\.\d+\.", hidden.name), hidden.name
    _run(["reproduce", "--out", target] + (["--force"] if target.exists() else []))
    _same_except_timing(_files(target), ref)
    assert [p.name for p in parent.iterdir()] == ["out"]  # the killed runs' staging folders are gone


def _csv_lines(path: Path) -> list:
    return path.read_text().splitlines()


def _row_line(row: dict) -> str:
    """The CSV line the final file has for this row."""
    from hierlin.studies.montecarlo import TABLE_COLUMNS, table_row

    buf = io.StringIO()
    csv.DictWriter(buf, fieldnames=TABLE_COLUMNS).writerow(table_row(row))
    return buf.getvalue().rstrip("\r\n")


def _check_interrupted_mc(folder: Path, ref_lines: list):
    """After a kill: the CSV absent or complete and equal to the reference; the stream's
    complete lines a header and rows of the reference (a last line cut by the kill aside)."""
    if not folder.exists():
        return
    assert set(_visible(folder)) <= {"montecarlo.csv", "montecarlo.parquet", "montecarlo.partial.jsonl"}
    if (folder / "montecarlo.csv").exists():
        assert _csv_lines(folder / "montecarlo.csv") == ref_lines
    stream = folder / "montecarlo.partial.jsonl"
    if stream.exists():
        data = stream.read_bytes()
        lines = data[:data.rfind(b"\n") + 1].decode().splitlines()
        if lines:
            assert "hierlin_montecarlo_stream" in json.loads(lines[0])
        for line in lines[1:]:
            row = json.loads(line)
            assert _row_line(row) == ref_lines[1 + row["i"]]


@pytest.fixture(scope="module")
def mc_reference(tmp_path_factory):
    """An uninterrupted run: (its wall time, its CSV). The first run may build the kernels; the
    wall time is the second's."""
    out = tmp_path_factory.mktemp("mc-ref")
    _run(MC_ARGS + ["--out", out / "warm"])
    wall = _run(MC_ARGS + ["--out", out / "ref"])
    return wall, out / "ref" / "montecarlo.csv"


def test_montecarlo_killed_at_random_moments_resumes_to_the_same_bytes(tmp_path, mc_reference):
    wall, ref_csv = mc_reference
    ref_lines = _csv_lines(ref_csv)
    assert len(ref_lines) == 7
    rng = np.random.default_rng(7)
    moments = _moments(rng, 0.0, 0.95)
    kills = runs = pair = 0
    while moments:
        folder = tmp_path / f"run{pair}"
        pair += 1
        for attempt in range(2):  # killed, resumed and killed again, then resumed to the end
            if not moments:
                break
            runs += 1
            assert runs <= 3 * TRIALS, "runs keep finishing before their kill: the reference was slow"
            extra = ["--resume"] if attempt else []
            t0 = time.perf_counter()
            if _kill_after(_start(MC_ARGS + ["--out", folder] + extra), moments[-1] * wall):
                wall = min(wall, time.perf_counter() - t0)  # faster than the reference: aim anew
                break
            kills += 1
            moments.pop()
            _check_interrupted_mc(folder, ref_lines)
        _run(MC_ARGS + ["--out", folder, "--resume"])
        assert _csv_lines(folder / "montecarlo.csv") == ref_lines
        assert (folder / "montecarlo.csv").read_bytes() == ref_csv.read_bytes()
        # no stream, no stale temporary (the Parquet copy where pyarrow is installed)
        assert {p.name for p in folder.iterdir()} - {"montecarlo.parquet"} == {"montecarlo.csv"}


def _children(pid: int) -> list:
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids += [int(k) for k in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


#: Long enough that the pool's workers live for seconds (the flights are compiled: MC_ARGS's
#: whole run takes well under a second).
MC_LONG = ["montecarlo", "--n", "64", "--t-end", "30", "--rate", "100", "--executor", "local"]


def test_a_killed_local_worker_is_retried(tmp_path):
    """Killing one worker of the local pool broke the whole run (BrokenProcessPool, no CSV);
    now the samples it was running run again in a fresh pool, and the CSV is the same."""
    ref = tmp_path / "ref"
    _run(MC_LONG + ["--out", ref])
    proc = _start(MC_LONG + ["--out", tmp_path / "run"])
    deadline = time.monotonic() + 60
    while not _children(proc.pid) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.005)
    victims = _children(proc.pid)  # killed at once: starting, or at its first chunk
    assert victims, "no worker process seen"
    os.kill(victims[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-3000:]
    assert (tmp_path / "run" / "montecarlo.csv").read_bytes() == (ref / "montecarlo.csv").read_bytes()


WRITES = {"write_text", "write_bytes", "savefig", "to_csv", "save", "savez", "savez_compressed", "savetxt",
          "write_html", "tofile", "dump", "copyfile", "copy2", "symlink_to"}
MOVES = {"rename", "replace", "copy", "move"}  # as functions of os and shutil (str.replace is fine)


def _direct_writes(path: Path) -> list:
    """Calls in ``path`` that write a file other than through hierlin._util: a builtin or os
    ``open``, a write-mode ``.open``, or a writer method (WRITES) unless its first argument is
    a parameter of an enclosing function or lambda (the file object an atomic writer hands in,
    e.g. ``atomic_write(p, lambda f: np.savetxt(f, ...))``)."""
    import ast

    tree = ast.parse(path.read_text())
    found = []

    def visit(node, params):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            params = params | {a.arg for a in node.args.args + node.args.kwonlyargs}
        if isinstance(node, ast.Call):
            fn = node.func
            name = fn.id if isinstance(fn, ast.Name) else fn.attr if isinstance(fn, ast.Attribute) else None
            mode = next((a.value for a in node.args[:1] + [k.value for k in node.keywords if k.arg == "mode"]
                         if isinstance(a, ast.Constant) and isinstance(a.value, str)), "r")
            into_handed_file = bool(node.args) and isinstance(node.args[0], ast.Name) and node.args[0].id in params
            module = fn.value.id if isinstance(fn, ast.Attribute) and isinstance(fn.value, ast.Name) else None
            to_devnull = bool(node.args) and ast.unparse(node.args[0]) == "os.devnull"
            if name == "open" and (isinstance(fn, ast.Name) or module == "os") and not to_devnull:
                found.append(f"{path.name}:{node.lineno} {ast.unparse(node)[:60]}")
            elif name in MOVES and module in ("os", "shutil"):
                found.append(f"{path.name}:{node.lineno} {ast.unparse(node)[:60]}")
            elif name == "open" and set(mode) & set("wax+"):
                found.append(f"{path.name}:{node.lineno} {ast.unparse(node)[:60]}")
            elif name in WRITES and not into_handed_file:
                found.append(f"{path.name}:{node.lineno} {ast.unparse(node)[:60]}")
        for child in ast.iter_child_nodes(node):
            visit(child, params)

    visit(tree, frozenset())
    return found


def test_studies_and_the_command_line_write_only_through_the_atomic_helpers(tmp_path):
    src = Path(__file__).resolve().parents[1] / "src" / "hierlin"
    files = sorted((src / "studies").glob("*.py")) + [src / "cli.py"]
    assert len(files) >= 9
    found = [hit for f in files for hit in _direct_writes(f)]
    assert not found, found
    # the scan finds what it looks for
    sample = tmp_path / "sample.py"
    sample.write_text("import numpy as np\nfrom pathlib import Path\nfig = None\n"
                      "Path('a').write_text('x')\nfig.savefig('b.png')\nopen('c', 'w')\nnp.save('d', 1)\n"
                      "atomic_write('e', lambda f: np.savetxt(f, 1))\nPath('g').open('rb')\nimport os\n"
                      "os.replace('h', 'i')\n'j'.replace('_', '-')\n")
    assert [h.split()[0] for h in _direct_writes(sample)] == [f"{sample.name}:{k}" for k in (4, 5, 6, 7, 11)]
