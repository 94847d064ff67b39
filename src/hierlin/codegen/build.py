"""Compiled controller kernels: generated C, built with the system C compiler into a small
CPython extension, cached on disk.

What is compiled: the whole control law (the reference jet from its C form, every layer's
expressions, eq. 13, the numeric solve of beta), the manifold checks, a batched loop over
states (OpenMP over the cores), the model's vector fields (generated from the same symbolic
system) and a DOP853 integrator (SciPy's coefficients) for the fast closed loop.

Cache: ``$HIERLIN_CACHE_DIR``, else ``$XDG_CACHE_HOME/hierlin``, else ``~/.cache/hierlin``.
An entry is keyed by a SHA-256 of everything that changes the expressions or the binary
(package version, model and parameters, layer outputs, compiler and flags, Python version,
platform); it holds the extension, the generated Python of the fallback path and a metadata
file with the content hash of the extension. Entries are written to a temporary name and
renamed into place (concurrent processes race harmlessly), and an entry whose metadata or
checksum does not match is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from importlib import resources
from pathlib import Path

from hierlin.codegen import abi
from hierlin.codegen.c_kernel import (KERNEL_REVISION, LANES, batch_kernel_source, dynamics_c_source,
                                      kernel_source, reference_c_source, reference_template, taylor_enabled)
from hierlin.errors import HierlinError

__all__ = ["cache_dir", "cache_key", "build_extension", "compiler", "compiler_available", "extension_source",
           "lookup"]

CFLAGS = ["-O2", "-march=native", "-fno-math-errno", "-fPIC", "-shared", "-fopenmp", "-std=c99",
          "-Wno-unused-variable", "-Wno-unused-function"]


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
    return (f"static const double DOP_A[12][12] = {{\n{rows}}};\n" + vec("DOP_B", c.B) + "\n"
            + vec("DOP_C", c.C[:12]) + "\n" + vec("DOP_E3", c.E3) + "\n" + vec("DOP_E5", c.E5) + "\n")


def glue_template() -> str:
    """The extension's C around the kernel, ``glue.c`` (package data) with its @NAME@
    placeholders."""
    return resources.files("hierlin.codegen").joinpath("glue.c").read_text(encoding="utf-8")


def extension_source(spec, system, modname: str) -> str:
    """C source of the extension ``modname``: ``glue.c`` with the ABI (:func:`hierlin.codegen.abi.c_source`),
    the kernels, the references' C forms, the model's dynamics and SciPy's DOP853 tableau filled in.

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
                     ("@DOPCOEF@", _dop_coefficients()), ("@MODNAME@", modname)):
        src = src.replace(key, val)
    return src


def _cpu_flags() -> str:
    """The CPU's instruction-set flags (the kernels are built with -march=native, so a cache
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
    """SHA-256 of the C that does not come from the expressions (glue, references, ABI): an
    edit to it changes the key even where KERNEL_REVISION was not bumped."""
    h = hashlib.sha256()
    for text in (glue_template(), reference_template(), abi.c_source()):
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
    full.update(python=sys.version, platform=platform.platform(), machine=platform.machine(),
                cflags=CFLAGS, cpu=_cpu_flags(), kernel=KERNEL_REVISION, taylor=taylor_enabled(),
                sources=_sources_digest())
    return hashlib.sha256(json.dumps(full, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


_LOADED: dict = {}


def lookup(key: str):
    """(module, meta) for a valid cache entry, else None; a corrupt or stale entry is removed
    (with a warning) so that it is rebuilt."""
    if key in _LOADED:
        return _LOADED[key]
    modname, entry, so, meta_path = _paths(key)
    if not entry.exists():
        return None
    try:
        meta = json.loads(meta_path.read_text())
        if meta.get("key") == key and meta.get("sha256") == _sha256_file(so):
            _LOADED[key] = (_load_module(so, modname), meta)
            return _LOADED[key]
    except (OSError, ValueError, ImportError):
        pass
    warnings.warn(f"hierlin: cache entry {entry} is corrupt or stale; rebuilding it", RuntimeWarning)
    shutil.rmtree(entry, ignore_errors=True)
    return None


def build_extension(key: str, make_source, *, extra_meta: dict | None = None):
    """Load the extension for ``key`` from the cache or build it.

    Parameters
    ----------
    key : str
        Cache key (see :func:`cache_key`).
    make_source : callable
        ``modname -> C source``; only called on a miss.
    extra_meta : dict, optional
        Stored beside the binary and returned on a hit (e.g. the generated Python sources).

    Returns
    -------
    (module, meta) : the loaded extension and the stored metadata.
    """
    cc = compiler()
    if cc is None:
        raise HierlinError("no C compiler found (set CC); the compiled backend is unavailable")
    hit = lookup(key)
    if hit is not None:
        return hit
    root = cache_dir()
    modname, entry, so, meta_path = _paths(key)
    root.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=root))
    try:
        src = tmpdir / f"{modname}.c"
        src.write_text(make_source(modname))
        out = tmpdir / so.name
        inc = sysconfig.get_paths()["include"]
        cmd = [cc, *CFLAGS, f"-I{inc}", str(src), "-o", str(out), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise HierlinError(f"compiling the controller kernel failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
        meta = {"key": key, "sha256": _sha256_file(out), "modname": modname, **(extra_meta or {})}
        (tmpdir / "meta.json").write_text(json.dumps(meta))
        staged = root / f".{key}.ready.{os.getpid()}"
        os.replace(tmpdir, staged)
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
    hit = lookup(key)
    if hit is None:
        raise HierlinError(f"cache entry {entry} could not be loaded after building it")
    return hit
