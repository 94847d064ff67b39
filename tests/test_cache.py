"""The on-disk kernel cache (hierlin.codegen.build): everything loaded from it is verified, an
unusable folder or compiler falls back to Python with one warning ("auto") or raises a
KernelBuildError naming the folder and the fix ("compiled"), and killed builds leave no
staging folders for ever."""
import contextlib
import errno
import json
import os
import shutil
import signal
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import hierlin as hl
import hierlin._util
from hierlin.codegen import build
from hierlin.codegen.build import KernelBuildError, compiler
from hierlin.control import hierarchical, linearizing
from hierlin.engine.symbolic import ControlAffineSystem, signal as sig
from tolerances import law_roundoff

FALLBACK = "hierlin: using the Python backend"


#: the module-scoped fixtures are built once: the parallel suite runs this module on one worker
pytestmark = pytest.mark.xdist_group("test_cache")


@pytest.fixture(scope="module")
def lin():
    """A small system (x'' = u, one layer), quick to compile."""
    system = ControlAffineSystem.from_fields("dbl", ["x", "xd"], ["u"], lambda xs: ([xs[1], 0], [[0, 1]]))
    return hl.linearize(system, [hl.Layer((system.states[0] - sig("x_d"),), ("u",))])


@pytest.fixture
def fresh(monkeypatch):
    """No kernel loaded by this process yet, and no fallback warned about yet (both are
    remembered per process: a real process meets each of them the first time)."""
    monkeypatch.setattr(build, "_LOADED", {})
    monkeypatch.setattr(linearizing, "_WARNED", set())


@pytest.fixture(scope="module")
def built(lin, tmp_path_factory):
    """The entry folder of ``lin``'s kernel, built once by LinearizingController into a cache
    folder of its own: the tests that tamper with an entry start from a copy of it (the files
    a build writes: extension, C source, meta.json; nothing in them names the folder), so that
    each test pays for the one build it checks, the rebuild."""
    cache = tmp_path_factory.mktemp("built") / "cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HIERLIN_CACHE_DIR", str(cache))
        mp.setattr(build, "_LOADED", {})
        ctrl = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert ctrl.backend == "compiled"
    (entry,) = [p for p in cache.iterdir() if not p.name.startswith(".")]
    return entry


def _copy_entry(entry: Path, cache: Path) -> Path:
    """A copy of the cache entry ``entry`` in the cache folder ``cache``; its path."""
    cache.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copytree(entry, cache / entry.name))


X = np.array([[0.3, -0.2], [1.0, 2.0], [-1.0, 0.5]])


def _script(path: Path, body: str) -> Path:
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(0o755)
    return path


def _running(pid: int) -> bool:
    """Whether pid is a live process (a killed child whose parent is gone may stay a zombie
    until init reaps it; a zombie runs no more)."""
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            return False
        if state in ("Z", "X"):
            return False
        time.sleep(0.05)
    return True


def _read_only_dir(tmp_path, monkeypatch):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    if os.geteuid() == 0:
        # root writes through the permission bits: make the kernel refuse as for a user
        real_mkdir = os.mkdir

        def mkdir(path, mode=0o777, *a, **k):
            if str(path).startswith(str(d) + os.sep):
                raise PermissionError(errno.EACCES, "Permission denied", str(path))
            return real_mkdir(path, mode, *a, **k)

        monkeypatch.setattr(os, "mkdir", mkdir)
    return d, "writable"


def _full_disk(tmp_path, monkeypatch):
    def atomic_write(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(hierlin._util, "atomic_write", atomic_write)
    return tmp_path / "cache", "room"


def _setup(case, tmp_path, monkeypatch):
    """(cache folder, a word the fix must contain) for each way of being unusable."""
    if case == "a file":
        f = tmp_path / "cachefile"
        f.write_text("")
        return f, "file is in the way"
    if case == "under a file":
        f = tmp_path / "cachefile"
        f.write_text("")
        return f / "cache", "file is in the way"
    if case == "read-only":
        return _read_only_dir(tmp_path, monkeypatch)
    if case == "name too long":
        return tmp_path / ("c" * 300), "shorter path"
    if case == "disk full":
        return _full_disk(tmp_path, monkeypatch)
    if case == "cc writes nothing":
        monkeypatch.setenv("CC", str(_script(tmp_path / "fakecc", "exit 0")))
        return tmp_path / "cache", "CC"
    if case == "cc hangs":
        monkeypatch.setenv("CC", str(_script(tmp_path / "slowcc", f"echo $$ > {tmp_path}/cc.pid\n"
                                                                   f"sleep 60 & echo $! > {tmp_path}/sleep.pid\nwait")))
        monkeypatch.setenv("HIERLIN_CC_TIMEOUT", "2")
        return tmp_path / "cache", "HIERLIN_CC_TIMEOUT"
    if case == "bad timeout":
        monkeypatch.setenv("HIERLIN_CC_TIMEOUT", "soon")
        return tmp_path / "cache", "HIERLIN_CC_TIMEOUT"
    raise AssertionError(case)


CASES = ["a file", "under a file", "read-only", "name too long", "disk full", "cc writes nothing", "cc hangs",
         "bad timeout"]


@pytest.mark.parametrize("case", CASES)
def test_unusable_cache_or_compiler_falls_back_with_one_warning(lin, fresh, tmp_path, monkeypatch, case):
    """backend="auto": one RuntimeWarning that names the cause and the fix, and a working
    Python backend; no raw OSError."""
    folder, fix = _setup(case, tmp_path, monkeypatch)
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(folder))
    ref = hl.Saddle(7.0)
    t0 = time.monotonic()
    with pytest.warns(RuntimeWarning) as record:
        ctrl = hl.LinearizingController(lin, ref)
    elapsed = time.monotonic() - t0
    msgs = [str(w.message) for w in record]
    assert len(msgs) == 1 and msgs[0].startswith(FALLBACK), msgs
    assert fix in msgs[0] and "backend='python'" in msgs[0]
    if case not in ("cc writes nothing", "cc hangs", "bad timeout"):
        assert str(folder) in msgs[0]
    assert ctrl.backend == "python"
    expect = hl.LinearizingController(lin, ref, backend="python")(0.0, X)
    np.testing.assert_array_equal(ctrl(0.0, X), expect)
    if case == "cc hangs":
        assert elapsed < 15
        for name in ("cc.pid", "sleep.pid"):  # the compiler's whole process group was stopped
            assert not _running(int((tmp_path / name).read_text())), name


@pytest.mark.parametrize("case", CASES)
def test_unusable_cache_or_compiler_is_a_named_error_when_compiled_is_asked(lin, fresh, tmp_path,
                                                                             monkeypatch, case):
    folder, fix = _setup(case, tmp_path, monkeypatch)
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(folder))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning either: the error says it all
        with pytest.raises(KernelBuildError) as info:
            hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert isinstance(info.value, hl.HierlinError)
    assert fix in str(info.value) and "backend='python'" in str(info.value)
    if case not in ("cc writes nothing", "cc hangs", "bad timeout"):
        assert str(folder) in str(info.value) and info.value.directory == folder
    # nothing left behind in a folder that exists
    if os.path.isdir(folder):
        assert [p.name for p in folder.iterdir()] == []


def test_paper_controller_with_a_too_long_cache_path(fresh, tmp_path, monkeypatch):
    """The quad-load controller looks its kernel up before building it: a path it cannot
    even look at (ENAMETOOLONG) must still give the fallback, not an OSError."""
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(tmp_path / ("c" * 300)))
    with pytest.warns(RuntimeWarning, match="shorter path") as record:
        ctrl = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0))
    assert len(record) == 1 and ctrl.backend == "python"
    with pytest.raises(KernelBuildError, match="shorter path"):
        hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")


def test_stale_staging_folders_are_removed_by_the_next_build(lin, fresh, tmp_path, monkeypatch):
    """A build killed with SIGKILL leaves its staging folder; the next build removes it (its
    process is gone), and anyone's staging folder older than an hour; a live one is kept.
    The killed build is a forked child of this process (hierlin already imported), building
    ``lin``'s kernel with a compiler that hangs."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(cache))
    # (the build's OpenMP probe, before the staging folder, compiles; the build itself hangs)
    hang = _script(tmp_path / "slowcc", f'case "$*" in *probe.c*) exec {compiler()} "$@";; esac\n'
                                        f"sleep 60 & echo $! > {tmp_path}/sleep.pid\nwait")
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            os.environ["CC"] = str(hang)
            hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
        finally:
            os._exit(1)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "sleep.pid").exists():
            assert time.monotonic() < deadline and os.waitpid(pid, os.WNOHANG) == (0, 0), "the build never started"
            time.sleep(0.05)
    finally:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        if (tmp_path / "sleep.pid").exists():  # the compiler runs in its own session: stop it
            with contextlib.suppress(OSError, ValueError):
                os.kill(int((tmp_path / "sleep.pid").read_text()), signal.SIGKILL)
    # what a killed build leaves: its staging folder, and its lock's file (the lock itself the system released)
    killed = sorted(p.name for p in cache.iterdir())
    assert len(killed) == 2 and killed[1] == f".{killed[0].split('.')[1]}.lock", killed
    key = killed[0].split(".")[1]
    old = cache / f".{key}.abcdef01-1.xyz"   # another host's, two hours old
    old.mkdir()
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    legacy = cache / f".{key}.ready.12345"  # the old naming, two hours old
    legacy.mkdir()
    os.utime(legacy, (time.time() - 7200, time.time() - 7200))
    live = cache / f".{key}.{build._host_tag()}-{os.getpid()}.live"  # a build in progress here
    live.mkdir()
    ctrl = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert ctrl.backend == "compiled"
    assert sorted(p.name for p in cache.iterdir()) == sorted([key, live.name])  # the lock's file removed too


# ------------------------------------------------------------------ what is loaded is verified
def _tamper_law(meta: dict) -> None:
    """Scale the first output of the first layer's generated Python by 1.01."""
    layer = meta["law"]["layers"][0]
    assert "return (" in layer["source"]
    layer["source"] = layer["source"].replace("return (", "return (1.01*", 1)


def _tamper_digest(meta: dict) -> None:
    meta["digest"] = "0" * 64


def _drop_digest(meta: dict) -> None:
    del meta["digest"]


def _other_key(meta: dict) -> None:
    meta["key"] = "f" * 24


@pytest.mark.parametrize("tamper", [_tamper_law, _tamper_digest, _drop_digest, _other_key])
def test_every_part_of_meta_is_verified(lin, built, fresh, tmp_path, monkeypatch, tamper):
    """An entry whose meta.json was edited in any part is not loaded: lookup() warns, removes
    it and the next construction rebuilds it. (The entry is a copy of one the same
    construction built: :func:`built`; a copy as it is, in another folder, is a valid entry.)"""
    valid = _copy_entry(built, tmp_path / "valid")
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(valid.parent))
    assert build.lookup(valid.name) is not None
    cache = tmp_path / "cache"
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(cache))
    entry = _copy_entry(built, cache)
    meta_path = entry / "meta.json"
    meta = json.loads(meta_path.read_text())
    tamper(meta)
    meta_path.write_text(json.dumps(meta))
    monkeypatch.setattr(build, "_LOADED", {})  # a new process: nothing in memory
    with pytest.warns(RuntimeWarning, match="corrupt or stale"):
        assert build.lookup(entry.name) is None
    assert not entry.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert c.backend == "compiled" and entry.exists()
    assert Path(c.kernel_handle()[0].__file__).parent == entry  # the rebuilt extension answers


def test_edited_generated_python_in_the_cache_is_rebuilt(fresh, tmp_path, monkeypatch):
    """The issue's case: the quad-load controller executes the generated Python stored in
    meta.json. Scaling one output there by 1.01 must not be accepted (it was, and
    ctrl.diagnostics(t, x).u then differed from ctrl(t, x)).

    The entry is a copy of the paper controller's own (built in the session's cache, as the
    rest of the suite uses it), in a cache folder of its own; each construction below starts
    as a new process does: no extension loaded, no law remembered (``build._LOADED``,
    ``hierarchical._QL_LAW``; the rebuilt extension lies in another folder than the copy that
    was loaded, so it is the rebuilt binary that answers)."""
    session = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="compiled")
    module = session.kernel_handle()[0]
    (source,) = [Path(p) for p, (m, _) in build._LOADED.items() if m is module]

    def construct(cache):
        monkeypatch.setenv("HIERLIN_CACHE_DIR", str(cache))
        monkeypatch.setattr(build, "_LOADED", {})
        monkeypatch.setattr(hierarchical, "_QL_LAW", {})
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            c = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0))
        return c, any("corrupt" in str(m.message) for m in w)

    first, warned = construct(_copy_entry(source, tmp_path / "first").parent)
    assert (first.backend, warned) == ("compiled", False)  # the copy is a valid entry
    entry = _copy_entry(source, tmp_path / "cache")
    meta = json.loads((entry / "meta.json").read_text())
    _tamper_law(meta)
    (entry / "meta.json").write_text(json.dumps(meta))
    c, warned = construct(entry.parent)
    assert (c.backend, warned) == ("compiled", True)
    assert Path(c.kernel_handle()[0].__file__).parent == entry  # rebuilt in place of the edited entry
    x = hl.paper_initial_state()
    p = hl.HierarchicalController(hl.QuadLoad(), hl.Saddle(7.0), backend="python")
    diff = max(np.max(np.abs(c.diagnostics(t, x).u - c(t, x))) for t in (0.0, 0.7, 2.1))
    ref = max(np.max(np.abs(c.diagnostics(t, x).u - p(t, x))) for t in (0.0, 0.7, 2.1))
    scale = max(np.max(np.abs(p(t, x))) for t in (0.0, 0.7, 2.1))
    # the law evaluated two ways (the rebuilt kernel's two calls; it and the generated Python): its rounding,
    # where the tampered output was 1 % off
    tol = law_roundoff(float(scale))
    assert float(diff) <= tol and float(ref) <= tol


def test_a_build_past_its_timeout_takes_the_entry_another_process_built(lin, built, fresh, tmp_path, monkeypatch):
    """A builder that runs past HIERLIN_CC_TIMEOUT (e.g. stopped with SIGSTOP while another
    process, done waiting for the lock, built the entry) uses that entry instead of failing
    (found by an adversarial run: the resumed builder fell back to Python with a warning)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(cache))

    def the_other_process_built_it(cmd, timeout):
        _copy_entry(built, cache)   # what the waiter built meanwhile
        raise build.KernelBuildError(f"the C compiler {cmd[0]} did not finish within {timeout:g} s")

    monkeypatch.setattr(build, "_run_compiler", the_other_process_built_it)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
    assert c.backend == "compiled" and Path(c.kernel_handle()[0].__file__).parent == cache / built.name

    def nobody_built_it(cmd, timeout):
        raise build.KernelBuildError(f"the C compiler {cmd[0]} did not finish within {timeout:g} s")

    monkeypatch.setattr(build, "_run_compiler", nobody_built_it)
    monkeypatch.setenv("HIERLIN_CACHE_DIR", str(tmp_path / "other"))
    monkeypatch.setattr(build, "_LOADED", {})
    with pytest.raises(KernelBuildError, match="did not finish"):
        hl.LinearizingController(lin, hl.Saddle(7.0), backend="compiled")
