"""Crash safety: ``hierlin reproduce`` and ``hierlin montecarlo`` killed with SIGKILL at each
stage of a run leave no final file that is partial or foreign and no temporary under a final
name, and a rerun (reproduce) or ``--resume`` (montecarlo) ends with the bytes of an
uninterrupted run. A killed local Monte Carlo worker costs nothing but its sample's retry.

The kills are aimed at the stages of a run by what the run has written so far (polled every
millisecond: the staging folder, the files and temporaries in it, the rows of the stream), not
at a delay: each stage is hit whatever the machine's speed or load. The mechanism itself (the
staged folder) is killed at 60 seeded random moments in the first test.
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
from conftest import run_cli

MC_ARGS = ["montecarlo", "--n", "6", "--t-end", "0.4", "--rate", "100", "--executor", "local"]


def _start(args):
    """The command line in its own session (its process group is killed whole: the Monte Carlo
    workers too)."""
    return subprocess.Popen([sys.executable, "-m", "hierlin.cli", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)


def _run(args, timeout=300):
    proc = _start(args)
    _, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err.decode()[-3000:]


def _kill_when(proc, ready, timeout=300) -> bool:
    """SIGKILL the process group as soon as ``ready()`` holds (polled every millisecond); True
    when it was killed, False when the run had finished (status 0) first."""
    deadline, late = time.monotonic() + timeout, False
    try:
        while proc.poll() is None:
            late = time.monotonic() > deadline
            if late or ready():
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.001)
        proc.wait()
        err = proc.stderr.read().decode()
    finally:
        proc.stderr.close()
    assert not late, f"the run reached neither the stage nor its end in {timeout} s"
    if proc.returncode == -signal.SIGKILL:
        return True
    assert proc.returncode == 0, err[-3000:]
    return False


def _names(folder: Path) -> list:
    try:
        return os.listdir(folder)
    except FileNotFoundError:
        return []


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


#: An old folder whose every file says it is old: after a kill the folder must be this one
#: byte for byte, or the new run's whole (a mix of the two, or a partial file, fails either way).
OLD = {name: f"old {name}\n".encode() for name in OUTPUT_FILES}


def _write_old(target: Path):
    target.mkdir(parents=True, exist_ok=True)
    for name, data in OLD.items():
        (target / name).write_bytes(data)


def _stage_of(parent: Path, pid: int):
    """The staging folder of the run ``pid`` beside ``parent / "out"``, or None."""
    return next((parent / n for n in _names(parent) if n.startswith(f".out.stage.{pid}.")), None)


def _stage_holds(parent: Path, pid: int, pattern: str):
    """ready(): the run's staging folder exists and (pattern not empty) holds a name matching it."""
    def ready():
        stage = _stage_of(parent, pid)
        return stage is not None and (not pattern or any(re.match(pattern, n) for n in _names(stage)))
    return ready


#: The stages of a reproduce run a kill is aimed at, each by what the run has written:
#: before its first write (its staging folder just made, empty: the controller, the simulation
#: and the analysis still ahead); in the middle of its writing (fig3.png being written, or just
#: written: figure 2 and its data are in, figure 3's data and figures 4 to 7 not yet); and at
#: the rename (summary.json written: only timing.json and the swap of the folder are left, so
#: the kill lands during the last write, just before the swap, or after it).
REPRODUCE_STAGES = {"before the first write": "", "mid-write": r"^\.?fig3\.png", "at the rename": r"^summary\.json$"}


@pytest.mark.xdist_group("reproduce")
def test_reproduce_killed_at_each_stage_leaves_the_old_folder_or_the_new_whole(tmp_path, reproduced, monkeypatch):
    # the reference: the suite's uninterrupted reproduce (conftest.reproduced, which also put
    # the kernels in the session's cache)
    ref = _files(reproduced[0])
    assert sorted(ref) == sorted(OUTPUT_FILES)
    parent = tmp_path / "run"
    target = parent / "out"
    for k, (stage, pattern) in enumerate(REPRODUCE_STAGES.items()):
        if k == 1:  # from the second kill on, an old folder that the killed runs must leave whole
            _write_old(target)
        for attempt in range(3):  # a run that finishes before its stage is not a kill: again
            old = target.exists()
            proc = _start(["reproduce", "--out", target] + (["--force"] if old else []))
            killed = _kill_when(proc, _stage_holds(parent, proc.pid, pattern))
            # the folder is the old one or the new one, whole; nothing else is visible beside it
            if target.exists():
                got = _files(target)
                if got != OLD:
                    _same_except_timing(got, ref)
            else:
                assert killed and not old
            # (a kill before the run created --out's parent leaves no parent at all)
            assert (_visible(parent) if parent.exists() else []) == (["out"] if target.exists() else [])
            for hidden in (p for p in (parent.iterdir() if parent.exists() else ()) if p.name.startswith(".")):
                # a staging folder (or the probe of the writability check) of a killed run only
                assert re.match(r"^\.(out\.stage|hierlin-probe)\.\d+\.", hidden.name), hidden.name
            if killed:
                break
            _write_old(target)  # it finished: the next try is killed over an old folder again
        else:
            pytest.fail(f"reproduce finished three times before the kill aimed {stage}")
    # the old folder survived the kills (or a kill after the swap left the new one, whole)
    assert target.exists()
    # the next run takes its place whole and removes the killed runs' staging folders; its
    # computation is the reference's files copied in (the folder's mechanics are what is tested
    # here, and the uninterrupted run is conftest.reproduced: a second one costs ~18 s)
    from hierlin.studies import reproduce as rp

    def copy_reference(out, period, progress):
        for name, data in ref.items():
            (out / name).write_bytes(data)
        return {}, 0.0

    monkeypatch.setattr(rp, "_reproduce_into", copy_reference)
    rp.reproduce(target, force=True)
    assert _files(target) == ref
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
    for hidden in (p.name for p in folder.iterdir() if p.name.startswith(".")):
        # a temporary of the killed run's CSV, Parquet or stream (or the writability probe) only
        assert re.match(r"^\.(montecarlo\.(csv|parquet|partial\.jsonl)\.\d+\..*\.tmp|hierlin-probe\.\d+\.)",
                        hidden), hidden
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


def _run_in_process(args):
    """The command line in this process (conftest.run_cli): the runs that are not killed."""
    proc = run_cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.fixture(scope="module")
def mc_reference(tmp_path_factory):
    """The CSV of an uninterrupted run, in process (which also puts its kernels in the session's
    cache)."""
    out = tmp_path_factory.mktemp("mc-ref")
    _run_in_process(MC_ARGS + ["--out", out / "ref"])
    return out / "ref" / "montecarlo.csv"


def _stream_rows(folder: Path) -> int:
    """The complete rows in the stream (its header aside), 0 when there is none."""
    try:
        data = (folder / "montecarlo.partial.jsonl").read_bytes()
    except FileNotFoundError:
        return 0
    return max(0, data.count(b"\n") - 1)


#: The stages of a Monte Carlo run a kill is aimed at, each by what the run has written: before
#: its first row (the stream just made: its header only, or not even that, the pool starting);
#: in the middle of the stream (3 of the 6 rows in, the other samples running or being
#: appended); and at the final write (the CSV's temporary or the CSV there, the stream not yet
#: removed). The first kill's folder is resumed and killed again mid-stream (a resumed run
#: killed resumes too); each folder is then resumed to the end.
MC_STAGES = {
    "before the first row": lambda d: (d / "montecarlo.partial.jsonl").exists(),
    "mid-stream": lambda d: _stream_rows(d) >= 3,
    "at the final write": lambda d: any(n.startswith((".montecarlo.csv.", "montecarlo.csv")) for n in _names(d)),
}
MC_PLAN = ((("before the first row", False), ("mid-stream", True)), (("at the final write", False),))


def _mc_kills(folder: Path, kills, ref_lines: list) -> bool:
    """The kills of ``kills`` in ``folder``, each checked; False when a run finished before its
    stage (then the folder holds the whole CSV)."""
    for stage, resume in kills:
        proc = _start(MC_ARGS + ["--out", folder] + (["--resume"] if resume else []))
        if not _kill_when(proc, lambda: MC_STAGES[stage](folder)):
            assert _csv_lines(folder / "montecarlo.csv") == ref_lines
            return False
        _check_interrupted_mc(folder, ref_lines)
    return True


def test_montecarlo_killed_at_each_stage_resumes_to_the_same_bytes(tmp_path, mc_reference):
    ref_csv = mc_reference
    ref_lines = _csv_lines(ref_csv)
    assert len(ref_lines) == 7
    for pair, kills in enumerate(MC_PLAN):
        # a run that finishes before its stage is not a kill: the plan again, in a new folder
        folder = next((f for f in (tmp_path / f"run{pair}-{k}" for k in range(3)) if _mc_kills(f, kills, ref_lines)),
                      None)
        assert folder is not None, f"montecarlo finished three times before the kills {kills}"
        _run_in_process(MC_ARGS + ["--out", folder, "--resume"])  # (the killed runs are subprocesses)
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


#: Long enough that the pool's workers live for a second or more (24 samples of 10 s, in chunks
#: of 3 on two cores; the flights are compiled: MC_ARGS's whole run takes well under a second),
#: so the poll below (every 5 ms) sees them while the chunks are still ahead or in flight.
MC_LONG = ["montecarlo", "--n", "24", "--t-end", "10", "--rate", "100", "--executor", "local"]


def test_a_killed_local_worker_is_retried(tmp_path):
    """Killing one worker of the local pool broke the whole run (BrokenProcessPool, no CSV);
    now the samples it was running run again in a fresh pool, and the CSV is the same."""
    ref = tmp_path / "ref"
    _run_in_process(MC_LONG + ["--out", ref])  # the uninterrupted run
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
