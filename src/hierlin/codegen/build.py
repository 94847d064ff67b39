"""Compiled controller kernels: generated C, built with the system C compiler into a small
CPython extension, cached on disk.

What is compiled: the whole control law (the reference jet from its C form, every layer's
expressions, eq. 13, the numeric solve of beta), the manifold checks, a batched loop over
states (OpenMP over the cores), the model's vector fields (generated from the same symbolic
system) and a DOP853 integrator (SciPy's coefficients) for the fast closed loop.

Cache: ``$HIERLIN_CACHE_DIR``, else ``$XDG_CACHE_HOME/hierlin``, else ``~/.cache/hierlin``.
An entry is keyed by a SHA-256 of everything that changes the expressions or the binary
(package version, model and parameters, layer outputs, compiler and flags, Python version,
platform); it holds the extension, its C source and ``meta.json``: the content hash of the
extension, the generated Python of the fallback path (which is executed) and a SHA-256
(``digest``) over all of that content. Everything loaded from the cache is verified: an entry
whose key, digest or extension checksum does not match is removed with a warning and rebuilt,
never trusted. (The checksums catch corruption and edits of the files; they are not a
signature: whoever can write to the cache folder can also replace the extension, so keep the
folder private, as the default under the home directory is.)

Entries are built in a staging folder ``.KEY.HOST-PID.xxxx`` beside them, renamed into place
(concurrent processes race harmlessly); staging folders left by a killed build (their process
gone, or older than an hour) are removed by the next build. Processes that miss the same entry
at once build it once: the first holds a lock (``.KEY.lock``), the others wait for it and load
what it built.

Failures: an unusable cache folder (a file, under a file, read-only, a full disk, a name too
long), no C compiler, a compiler that fails, exits 0 without writing the extension, or runs
longer than ``$HIERLIN_CC_TIMEOUT`` seconds (default 300; its whole process group is killed)
raise :class:`KernelBuildError`, whose message names the folder or the compiler and the fix;
``backend="auto"`` turns it into one ``RuntimeWarning`` and the Python backend.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import importlib.machinery
import importlib.util
import json
import math
import os
import platform
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import sysconfig
import tempfile
import time
import warnings
from importlib import resources
from pathlib import Path

import numpy

from hierlin import _util
from hierlin.codegen import abi
from hierlin.codegen.c_kernel import (KERNEL_REVISION, LANES, atan2_source, batch_kernel_source, dynamics_c_source,
                                      flight_template, kernel_source, plant_template, quadload_plant_c_source,
                                      reference_c_source, reference_template, taylor_enabled)
from hierlin.errors import HierlinError

__all__ = ["cache_dir", "cache_key", "cflags", "build_flags", "openmp_available", "march", "build_extension",
           "compiler", "compiler_available", "compile_timeout", "extension_source", "flight_source", "plant_source", "lookup", "KernelBuildError"]

#: Layout of a cache entry (meta.json's digest since 2); part of every key, so an entry of
#: another layout is never read, and no upgrade reports one as corrupt.
CACHE_FORMAT = 2

#: The compiler's flags but the target (see :func:`cflags`, which adds ``-march``).
CFLAGS = ["-O2", "-fno-math-errno", "-fPIC", "-shared", "-fopenmp", "-std=c99",
          "-Wno-unused-variable", "-Wno-unused-function"]

#: The default instruction-set target of the kernels: the building CPU's own.
DEFAULT_MARCH = "native"


def march() -> str:
    """The ``-march`` target of the kernels: ``$HIERLIN_MARCH`` when set, else ``native``.

    ``native`` (the default) builds for the CPU at hand (AVX2, AVX-512, FMA where it has them);
    a portable target such as ``x86-64-v2`` (SSE4.2, no FMA) or ``x86-64-v3`` gives the same
    binary, and the same rounding, on every CPU of that level, e.g. to compare two machines
    bit for bit or to share a cache folder between them. ``HIERLIN_MARCH=none`` passes no
    ``-march`` (the compiler's default target). The target is part of the cache key.

    Raises
    ------
    KernelBuildError
        The value is not a plausible target name (letters, digits, ``-``, ``_``, ``.``, ``+``).
    """
    value = os.environ.get("HIERLIN_MARCH", "").strip() or DEFAULT_MARCH
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}", value):
        raise KernelBuildError(f"HIERLIN_MARCH={value!r} is not a -march target; set it to e.g. native, "
                               "x86-64-v2 or x86-64-v3 (or none for the compiler's default), or unset it")
    return value


def cflags() -> list[str]:
    """The flags the kernels are compiled with: :data:`CFLAGS` and ``-march=`` :func:`march`."""
    target = march()
    return [*CFLAGS, *([] if target == "none" else [f"-march={target}"])]


_OPENMP_PROBE = """#include <omp.h>
int hl_openmp_probe(void)
{
    int n = 0;
    #pragma omp parallel reduction(+:n)
    n += 1;
    return n + omp_get_max_threads();
}
"""
#: Whether a compiler lacks OpenMP, per (path, modification time), this process; the compilers
#: warned of.
_NO_OPENMP: dict = {}
_WARNED_NO_OPENMP: set = set()


def _compiles(cc: str, flags: list, source: str, timeout: float) -> bool:
    """Whether ``cc`` builds ``source`` into a shared library this process loads (a
    KernelBuildError where it runs past the timeout: the build would too)."""
    import ctypes

    with tempfile.TemporaryDirectory(prefix="hierlin-probe-") as tmp:
        src, out = Path(tmp) / "probe.c", Path(tmp) / "probe.so"
        src.write_text(source)
        rc, _ = _run_compiler([cc, *flags, "-fPIC", "-shared", str(src), "-o", str(out)], timeout)
        if rc != 0 or not out.is_file():
            return False
        try:   # linked but not loadable (an OpenMP runtime missing at load time)
            ctypes.CDLL(str(out))
        except OSError:
            return False
        return True


def openmp_available(cc: str) -> bool:
    """Whether the C compiler ``cc`` builds OpenMP: False only where it compiles a plain
    shared library but not one with ``-fopenmp`` (e.g. Apple's clang without libomp); a
    compiler that builds neither is left to the build to report. Probed once a process, when a
    kernel is built."""
    try:
        stamp = (cc, os.stat(cc).st_mtime_ns)
    except OSError:
        stamp = (cc, None)
    if stamp not in _NO_OPENMP:
        timeout = min(60.0, compile_timeout())
        _NO_OPENMP[stamp] = (not _compiles(cc, ["-fopenmp"], _OPENMP_PROBE, timeout)
                             and _compiles(cc, [], "int hl_probe(void) { return 1; }\n", timeout))
    return not _NO_OPENMP[stamp]


def build_flags(cc: str) -> list[str]:
    """The flags a kernel is built with by ``cc``: :func:`cflags`, without ``-fopenmp`` where the
    compiler has no OpenMP (:func:`openmp_available`; warned of once): the kernels are the same
    and their batches fly on one thread, with the same numbers (OpenMP only spreads the flights
    or states over threads; the ``#pragma`` lines are then ignored)."""
    flags = cflags()
    if "-fopenmp" in flags and not openmp_available(cc):
        flags.remove("-fopenmp")
        if cc not in _WARNED_NO_OPENMP:
            _WARNED_NO_OPENMP.add(cc)
            warnings.warn(f"hierlin: the C compiler {cc} does not build OpenMP (-fopenmp failed): the kernels are "
                          "built without it, and batches (simulate_batch, control_batch, the vector env) fly on "
                          "one thread, with the same numbers; install the compiler's OpenMP runtime (libgomp, "
                          "libomp) for threads", RuntimeWarning, stacklevel=4)
    return flags


def cache_dir() -> Path:
    """Where compiled kernels live (see the module docstring)."""
    env = os.environ.get("HIERLIN_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hierlin"


def compiler() -> str | None:
    """The C compiler: $CC when set (and only it), else Python's configured one, cc or gcc."""
    env = os.environ.get("CC")
    if env:
        return shutil.which(env.split()[0])
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(cc) or shutil.which("cc") or shutil.which("gcc")


def compiler_available() -> bool:
    return compiler() is not None


def _dop_coefficients() -> str:
    """SciPy's DOP853 tableau (Hairer's coefficients) as C constants."""
    from scipy.integrate._ivp import dop853_coefficients as c

    rows = ",\n".join("{" + ", ".join(repr(float(v)) for v in row) + "}" for row in c.A[:12, :12])
    vec = lambda name, v: (f"static const double {name}[{len(v)}] = {{"
                           + ", ".join(repr(float(x)) for x in v) + "};")
    extra = ",\n".join("{" + ", ".join(repr(float(v)) for v in row) + "}" for row in c.A[13:16, :16])
    dense = ",\n".join("{" + ", ".join(repr(float(v)) for v in row) + "}" for row in c.D)
    return (f"static const double DOP_A[12][12] = {{\n{rows}}};\n" + vec("DOP_B", c.B) + "\n"
            + vec("DOP_C", c.C[:12]) + "\n" + vec("DOP_E3", c.E3) + "\n" + vec("DOP_E5", c.E5) + "\n"
            # the dense output (SciPy's Dop853DenseOutput): three more stages and the interpolant
            + f"static const double DOP_A_EXTRA[3][16] = {{\n{extra}}};\n" + vec("DOP_C_EXTRA", c.C[13:16]) + "\n"
            + f"static const double DOP_D[4][16] = {{\n{dense}}};\n")


def glue_template() -> str:
    """The extension's C around the kernel, ``glue.c`` (package data) with its @NAME@
    placeholders."""
    return resources.files("hierlin.codegen").joinpath("glue.c").read_text(encoding="utf-8")


def extension_source(spec, system, modname: str) -> str:
    """C source of the extension ``modname``: ``glue.c`` with the ABI (:func:`hierlin.codegen.abi.c_source`),
    the kernels, the references' C forms, the model's dynamics, SciPy's DOP853 tableau and the
    compiled flight (:func:`flight_source`) filled in.

    Parameters
    ----------
    spec : KernelSpec
        From :func:`hierlin.codegen.c_kernel.kernel_spec`.
    system : ControlAffineSystem
        The model whose vector fields the closed loop integrates.
    modname : str
        The extension module's name.

    Returns
    -------
    str
    """
    src = glue_template()
    n_p = sum((k + 1) * r for r, k in zip(spec.degrees, spec.vjet_orders))  # entries of P (eq. 13)
    for key, val in (("@ABI@", abi.c_source()), ("@NX@", str(spec.n_states)), ("@NU@", str(spec.n_inputs)),
                     ("@NL@", str(len(spec.layers))), ("@KREF@", str(spec.ref_order)), ("@NOUT@", str(spec.n_outputs)),
                     ("@KERNEL@", kernel_source(spec)), ("@BATCHKERNEL@", batch_kernel_source(spec)),
                     ("@LANES@", str(LANES)), ("@NOPS@", str(spec.n_operations)),
                     ("@NXI@", str(spec.n_xi)), ("@NP@", str(n_p)), ("@REFERENCE@", reference_c_source()),
                     ("@DYNAMICS@", dynamics_c_source(system, spec.n_inputs)),
                     ("@DOPCOEF@", _dop_coefficients()), ("@FLIGHT@", flight_source()), ("@MODNAME@", modname)):
        src = src.replace(key, val)
    return src


def plant_source() -> str:
    """The C of the quad-load plant held over a control period: the flight context's layout
    (:func:`hierlin.codegen.abi.flight_c_source`), the quad-load plant with runtime parameters
    (:func:`hierlin.codegen.c_kernel.quadload_plant_c_source`) and ``plant.c`` (package data:
    the forces and the RK4 substeps). Shared by :func:`flight_source` and the plant's hold
    extension (:mod:`hierlin.codegen.hold_kernel`); needs ``NX`` defined before it.

    Returns
    -------
    str
    """
    return abi.flight_c_source() + quadload_plant_c_source() + plant_template()


def flight_source() -> str:
    """The C of the compiled sample-and-hold flight put into every extension: the plant held
    over a period (:func:`plant_source`) and ``flight.c`` (package data).

    Returns
    -------
    str
    """
    return plant_source() + flight_template()


def _cpu_flags() -> str:
    """The CPU's instruction-set flags (the kernels are built with -march=native by default, so a cache
    shared between machines, e.g. a home directory on a cluster, must not hand one CPU's
    kernel to another)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    return platform.processor()


def _sources_digest() -> str:
    """SHA-256 of the C that does not come from the expressions (glue, references, atan2, ABI):
    an edit to it changes the key even where KERNEL_REVISION was not bumped."""
    h = hashlib.sha256()
    for text in (glue_template(), reference_template(), atan2_source(), abi.c_source(), _dop_coefficients(),
                 flight_source()):
        h.update(text.encode())
    return h.hexdigest()[:16]


def cache_key(parts: dict) -> str:
    """The cache key of a kernel: a SHA-256 of ``parts`` (what determines the expressions) and of
    everything else that changes the binary (see the module docstring).

    Parameters
    ----------
    parts : dict
        JSON-serializable description of the system, its layers and parameters.

    Returns
    -------
    str
    """
    full = dict(parts)
    full.update(python=sys.version, numpy=numpy.__version__, platform=platform.platform(), machine=platform.machine(),
                cflags=cflags(), cpu=_cpu_flags(), kernel=KERNEL_REVISION, taylor=taylor_enabled(),
                sources=_sources_digest(), cache_format=CACHE_FORMAT)
    return hashlib.sha256(json.dumps(full, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _meta_digest(content: dict) -> str:
    """SHA-256 of the metadata (everything in ``meta.json`` but the digest itself, the extension's
    checksum included), over its canonical JSON."""
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _load_module(path: Path, modname: str):
    loader = importlib.machinery.ExtensionFileLoader(modname, str(path))
    spec = importlib.util.spec_from_file_location(modname, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _paths(key: str):
    modname = f"_hierlin_{key}"
    entry = cache_dir() / key
    so = entry / (modname + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
    return modname, entry, so, entry / "meta.json"


#: Extensions loaded by this process, by entry folder (verified when loaded).
_LOADED: dict = {}


def _verified(key: str):
    """((module, meta), None) for a valid cache entry, (None, None) when there is none, and
    (None, reason) for an entry that exists but fails verification."""
    try:
        modname, entry, so, meta_path = _paths(key)
    except (OSError, RuntimeError):  # no home folder: no cache either
        return None, None
    if str(entry) in _LOADED:
        return _LOADED[str(entry)], None
    try:
        if not entry.exists():
            return None, None
    except OSError:  # a name too long, a folder that cannot be searched: no entry here
        return None, None
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if not isinstance(meta, dict):
            return None, "meta.json is not an object"
        digest = meta.pop("digest", None)
        if digest != _meta_digest(meta):
            return None, "meta.json does not match its digest"
        if meta.get("key") != key:
            return None, "meta.json names another key"
        if meta.get("sha256") != _sha256_file(so):
            return None, "the extension does not match its checksum"
        _LOADED[str(entry)] = (_load_module(so, modname), meta)
        return _LOADED[str(entry)], None
    except (OSError, ValueError, ImportError) as exc:
        return None, f"{type(exc).__name__}: {exc}"


def lookup(key: str):
    """(module, meta) for a valid cache entry, else None; an entry that fails verification
    (meta.json's digest, the key, the extension's checksum; see the module docstring) is removed
    with a warning so that it is rebuilt.

    Parameters
    ----------
    key : str
        Cache key (see :func:`cache_key`).

    Returns
    -------
    (module, dict) or None
        The loaded extension and the verified metadata (without the digest).
    """
    hit, problem = _verified(key)
    if hit is not None or problem is None:
        return hit
    entry = _paths(key)[1]
    warnings.warn(f"hierlin: cache entry {entry} is corrupt or stale ({problem}); rebuilding it",
                  RuntimeWarning, stacklevel=2)
    shutil.rmtree(entry, ignore_errors=True)
    return None


class KernelBuildError(HierlinError):
    """The compiled backend cannot be built here: the cache folder is unusable, there is no C
    compiler, or the compiler failed, hung or wrote nothing. The message names the folder (or
    the compiler) and the fix; ``backend="auto"`` falls back to Python with it as a warning.

    Attributes
    ----------
    directory : pathlib.Path or None
        The cache folder concerned, where the cause is the folder.
    """

    def __init__(self, message: str, *, directory: Path | None = None):
        super().__init__(message)
        self.directory = directory


_NO_ROOM = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}
_NO_WRITE = {errno.EACCES, errno.EPERM, errno.EROFS}
_IN_THE_WAY = {errno.EEXIST, errno.ENOTDIR}


def _unusable(root: Path, exc: BaseException, doing: str) -> KernelBuildError:
    """The error for an OSError met while ``doing`` something in the cache folder ``root``."""
    code = getattr(exc, "errno", None)
    reason = getattr(exc, "strerror", None) or str(exc)
    if code in _NO_ROOM:
        fix = "free space on its disk, or set HIERLIN_CACHE_DIR to a folder on a disk with room"
    elif code in _NO_WRITE:
        fix = "make it writable, or set HIERLIN_CACHE_DIR to a folder you can write to"
    elif code == errno.ENAMETOOLONG:
        fix = ("a component of the path is longer than the file system allows; set HIERLIN_CACHE_DIR "
               "to a shorter path")
    elif code in _IN_THE_WAY:
        fix = "a file is in the way of the folder; remove it, or set HIERLIN_CACHE_DIR to a folder"
    else:
        fix = "set HIERLIN_CACHE_DIR to a writable folder"
    return KernelBuildError(f"the kernel cache folder {root} cannot be used: {doing} failed ({reason}); "
                            f"{fix} (or pass backend='python')", directory=root)


DEFAULT_CC_TIMEOUT = 300.0
#: Staging folders older than this (s) are left by a killed build whatever their process.
STALE_AFTER = 3600.0


def compile_timeout() -> float:
    """Seconds a compilation may take: ``$HIERLIN_CC_TIMEOUT``, default 300."""
    raw = os.environ.get("HIERLIN_CC_TIMEOUT", "").strip()
    if not raw:
        return DEFAULT_CC_TIMEOUT
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise KernelBuildError(f"HIERLIN_CC_TIMEOUT must be a positive number of seconds; got {raw!r}; "
                               "unset it for the default of 300 s (or pass backend='python')")
    return value


def _host_tag() -> str:
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


_STAGING = re.compile(r"\.[0-9a-f]{24}\.(?:(?P<host>[0-9a-f]{8})-(?P<pid>\d+)\.)?")


def _remove_stale_staging(root: Path) -> list:
    """Remove the staging folders of builds that cannot finish: this host's whose process is
    gone, and anyone's older than :data:`STALE_AFTER`. Returns the names removed."""
    removed = []
    host, now = _host_tag(), time.time()
    try:
        names = os.listdir(root)
    except OSError:
        return removed
    for name in names:
        m = _STAGING.match(name)
        if not m:
            continue
        path = root / name
        try:
            st = path.lstat()
        except OSError:
            continue
        if not stat.S_ISDIR(st.st_mode):
            continue
        dead = m.group("host") == host and not _util.pid_alive(int(m.group("pid")))
        if dead or now - st.st_mtime > STALE_AFTER:
            shutil.rmtree(path, ignore_errors=True)
            removed.append(name)
    return removed


def _run_compiler(cmd: list, timeout: float):
    """Run the compiler in its own process group: (returncode, stderr); the whole group is
    killed when it runs past ``timeout`` (a wrapper script's children too) or when we are
    interrupted."""
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True)
    except OSError as exc:
        raise KernelBuildError(f"the C compiler {cmd[0]} could not be started ({exc.strerror or exc}); "
                               "set CC to a working C compiler (or pass backend='python')") from None
    try:
        _, err = proc.communicate(timeout=timeout)
        return proc.returncode, err
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.kill()
        proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
        if isinstance(exc, subprocess.TimeoutExpired):
            raise KernelBuildError(
                f"the C compiler {cmd[0]} did not finish within {timeout:g} s and was stopped; set "
                "HIERLIN_CC_TIMEOUT to more seconds, or CC to a working compiler (or pass "
                "backend='python')") from None
        raise


def build_extension(key: str, make_source, *, extra_meta: dict | None = None):
    """Load the extension for ``key`` from the cache or build it.

    Parameters
    ----------
    key : str
        Cache key (see :func:`cache_key`).
    make_source : callable
        ``modname -> C source``; only called on a miss.
    extra_meta : dict, optional
        Stored beside the binary (JSON) and returned on a hit (e.g. the generated Python
        sources); covered by the entry's digest.

    Returns
    -------
    (module, meta) : the loaded extension and the stored metadata.

    Raises
    ------
    KernelBuildError
        The cache folder cannot be used, or there is no working C compiler (see the module
        docstring); the message names the folder or compiler and the fix.
    """
    hit = lookup(key)
    if hit is not None:
        return hit
    cc = compiler()
    if cc is None:
        raise KernelBuildError("no C compiler found; set CC to one (e.g. CC=gcc), or pass backend='python'")
    timeout = compile_timeout()
    flags = build_flags(cc)
    if "-fopenmp" not in flags:
        # a build without OpenMP never stands for one with it: its own entry, which a process whose
        # compiler lacks OpenMP finds (and one whose compiler has it builds the threaded one)
        key = hashlib.sha256(f"{key}:no-openmp".encode()).hexdigest()[:24]
        hit = lookup(key)
        if hit is not None:
            return hit
    try:
        root = cache_dir()
    except RuntimeError as exc:  # Path.home() without a home folder
        raise KernelBuildError(f"no cache folder: {exc}; set HIERLIN_CACHE_DIR to a writable folder "
                               "(or pass backend='python')") from None
    modname, entry, so, _ = _paths(key)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _unusable(root, exc, "creating it") from None
    with _build_lock(root, key, timeout):
        # another process may have built it while this one waited for the lock
        hit = lookup(key)
        if hit is not None:
            return hit
        return _build_entry(key, make_source, extra_meta, cc, flags, timeout, root, modname, entry, so)


@contextlib.contextmanager
def _build_lock(root: Path, key: str, timeout: float):
    """One process at a time builds ``key`` in ``root``: an exclusive lock (``flock``) on
    ``.KEY.lock`` beside the entries, so that the processes of a pool, a Dask cluster or a test
    run that meet the same missing kernel at once compile it once (the others wait, then load
    it). The lock file is removed by the process that built; a killed build's lock is released
    by the system (its file stays, hidden, and the next build of the key removes it). Where
    locks are not available (no ``fcntl``, a file system without them) or the lock is not had
    within the compile timeout and a minute (a builder stopped, not killed), the build goes on
    without it: concurrent builds race harmlessly (see the module docstring)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    path = root / f".{key}.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        yield
        return
    locked = False
    try:
        deadline = time.monotonic() + timeout + 60.0
        while not locked and time.monotonic() <= deadline:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                locked = True
            except BlockingIOError:
                time.sleep(0.05)
            except OSError:  # no locks on this file system
                break
        yield
    finally:
        if locked:
            with contextlib.suppress(OSError):
                os.unlink(path)
        os.close(fd)


def _build_entry(key, make_source, extra_meta, cc, flags, timeout, root, modname, entry, so):
    """Compile ``key``'s extension in a staging folder and rename it into place (under
    :func:`_build_lock`); the loaded, verified entry."""
    _remove_stale_staging(root)
    try:
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{key}.{_host_tag()}-{os.getpid()}.", dir=root))
    except OSError as exc:
        raise _unusable(root, exc, "creating a staging folder in it") from None
    try:
        src = tmpdir / f"{modname}.c"
        text = make_source(modname)
        try:
            _util.write_text_atomic(src, text)
        except OSError as exc:
            raise _unusable(root, exc, "writing the kernel's C source") from None
        out = tmpdir / so.name
        inc = sysconfig.get_paths()["include"]
        cmd = [cc, *flags, f"-I{inc}", f"-I{numpy.get_include()}", str(src), "-o", str(out), "-lm"]
        try:
            rc, err = _run_compiler(cmd, timeout)
        except KernelBuildError:
            # past the timeout (e.g. this process was stopped meanwhile): another process that
            # waited for the lock as long may have built the entry; use it rather than fail
            hit = lookup(key)
            if hit is not None:
                return hit
            raise
        if rc != 0:
            raise KernelBuildError(f"compiling the controller kernel failed ({' '.join(cmd)}):\n{err[-2000:]}")
        try:
            built = out.is_file() and out.stat().st_size > 0
        except OSError:
            built = False
        if not built:
            raise KernelBuildError(f"the C compiler {cc} exited with status 0 but wrote no {out.name}; set CC "
                                   "to a working C compiler (or pass backend='python')")
        meta = json.loads(json.dumps({**(extra_meta or {}), "key": key, "sha256": _sha256_file(out),
                                      "modname": modname}))
        meta["digest"] = _meta_digest(meta)
        try:
            _util.write_text_atomic(tmpdir / "meta.json", json.dumps(meta))
        except OSError as exc:
            raise _unusable(root, exc, "writing meta.json") from None
        staged = root / f".{key}.{_host_tag()}-{os.getpid()}.ready"
        try:
            os.replace(tmpdir, staged)
        except OSError as exc:
            raise _unusable(root, exc, "renaming the staging folder") from None
        # Another process may have finished first: a valid entry is never replaced (a process
        # may be loading it); lookup() removes an invalid one, so the rename below only meets
        # an entry that appeared in between, and then that one is used.
        hit = lookup(key)
        if hit is not None:
            shutil.rmtree(staged, ignore_errors=True)
            return hit
        try:
            os.replace(staged, entry)
        except OSError:
            shutil.rmtree(staged, ignore_errors=True)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    hit, problem = _verified(key)
    if hit is None:
        shutil.rmtree(entry, ignore_errors=True)
        raise KernelBuildError(f"the kernel built in {entry} could not be loaded ({problem or 'it is missing'}); "
                               "set CC to a working C compiler, or HIERLIN_CACHE_DIR to a local folder "
                               "(or pass backend='python')", directory=root)
    return hit
