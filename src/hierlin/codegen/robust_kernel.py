"""The robust law's own compiled step: the law's C (the step a user puts on a vehicle,
:func:`hierlin.codegen.robust_c.robust_c_sources`, with its numbers read from a plan vector
instead of baked in: :func:`~hierlin.codegen.robust_c.robust_extension_sources` — gains,
reference, model parameters, rate, limits, filter constants) built into a small cached CPython
extension that :class:`~hierlin.control.robust.RobustController` steps at every control instant
(``robust_controller(..., backend="auto")``) and that the compiled flight steps too (``fly``,
``fly_batch``: :mod:`hierlin.sim.flight`).

The extension is ``robust_glue.c`` (package data) around that header and source; it is keyed by
their text (:func:`hierlin.codegen.build.cache_key`), so every law of one shape — the model's
kernel, the options' flags, the rings' sizes — shares one entry, built once (a few seconds) and
loaded once per process (:func:`hierlin.codegen.build.build_extension`).
:class:`CompiledRobustStep` owns the plan and the C struct of one law (float64 buffers) and
reads the struct back as plain data (:meth:`CompiledRobustStep.read`, the keys of
``RobustController``'s full state) or writes it (:meth:`CompiledRobustStep.write`), so that the
Python step can take over from the C's state exactly where the C refuses (a singular state, an
instant out of order) and say why in its own words.
"""
from __future__ import annotations

import hashlib
from importlib import resources

import numpy as np

from hierlin.codegen.abi import flight_c_source
from hierlin.codegen.build import build_extension, cache_key
from hierlin.codegen.c_kernel import flight_loop_template, plant_template
from hierlin.codegen.robust_c import robust_extension_sources
from hierlin.codegen import robust_state

__all__ = ["ROBUST_STEP_REVISION", "CompiledRobustStep", "build_robust_step", "extension_source"]

#: Bump when the extension changes for the same sources (part of the cache key).
ROBUST_STEP_REVISION = 3

#: The prefix of the C names inside the extension.
_PREFIX = "hlr"


def _glue() -> str:
    return resources.files("hierlin.codegen").joinpath("robust_glue.c").read_text(encoding="utf-8")


def extension_source(header: str, source: str, modname: str) -> str:
    """C source of the extension ``modname``: ``robust_glue.c`` with the exported header and
    source (its ``#include`` of the header dropped: the header is pasted in).

    Parameters
    ----------
    header, source : str
        :func:`hierlin.codegen.robust_c.robust_extension_sources` with the name ``"hlr"``.
    modname : str
        The extension module's name.

    Returns
    -------
    str
    """
    source = source.replace(f'#include "{_PREFIX}.h"\n', "", 1)
    text = _glue()
    for key, val in (("@HEADER@", header), ("@SOURCE@", source),
                     ("@FLIGHT_PLANT@", flight_c_source() + plant_template()), ("@FLIGHT_LOOP@", flight_loop_template()),
                     ("@FLAT_SIZE@", robust_state.c_flat_size()), ("@FLAT_BODY@", robust_state.c_flat_body()),
                     ("@N@", _PREFIX), ("@MODNAME@", modname)):
        text = text.replace(key, val)
    return text


def build_robust_step(law) -> CompiledRobustStep:
    """The compiled step of ``law``, from the cache or built.

    Parameters
    ----------
    law : RobustController

    Returns
    -------
    CompiledRobustStep
        Reset (a fresh run).

    Raises
    ------
    InvalidInputError
        The law has no C form (its model is not a QuadLoad, its reference has no C form).
    KernelBuildError
        No C compiler, an unusable cache folder or a failed build (the message says which).
    """
    header, source, plan = robust_extension_sources(law, name=_PREFIX)
    # the law's numbers are its plan: the laws of one shape (model, flags, rings) share this build
    digest = hashlib.sha256(extension_source(header, source, "").encode()).hexdigest()[:16]
    key = cache_key({"robust_step": ROBUST_STEP_REVISION, "state": robust_state.STATE_VERSION, "source": digest})
    module, _ = build_extension(key, lambda modname: extension_source(header, source, modname),
                                extra_meta={"robust_step": ROBUST_STEP_REVISION})
    window, history = robust_state.ring_lengths(law.observer_window, law.design.delay_periods)
    return CompiledRobustStep(module, window, history, plan)


class CompiledRobustStep:
    """The C struct of one robust law and its calls (module docstring).

    Parameters
    ----------
    module : module
        The extension (:func:`build_robust_step`).
    window, history : int
        The struct's rings: the estimate's measurements (``observer_window``) and the held
        inputs (``observer_window + delay_periods + 2``).
    plan : numpy.ndarray
        The law's numbers (:func:`hierlin.codegen.robust_c.robust_extension_sources`), which
        every call hands the C.
    """

    backend = "compiled"

    def __init__(self, module, window: int, history: int, plan):
        self._m = module
        self._W, self._H = int(window), int(history)
        n = module.state_size()
        plan = np.asarray(plan, dtype=float)
        # one buffer, the flight's ctx: the plan, then the struct (a view, what the calls step)
        self._ctx = np.zeros(plan.size + n)
        self._ctx[:plan.size] = plan
        self._p = self._ctx[:plan.size]
        self._p.setflags(write=False)
        self._s = self._ctx[plan.size:]
        self._before = np.zeros(n)
        self._flat = np.zeros(module.flat_size())
        if self._flat.size != robust_state.flat_size(self._W, self._H):
            raise ValueError(f"the robust step's state has {self._flat.size} entries; expected "
                             f"{robust_state.flat_size(self._W, self._H)} (window {self._W}, history {self._H})")
        module.reset(self._s)

    def reset(self) -> None:
        """A fresh run (``{name}_robust_reset``)."""
        self._m.reset(self._s)

    def flight_handle(self) -> tuple:
        """(the extension, the plan followed by this struct) for the compiled flight (``fly``,
        ``fly_batch``: the loop every law shares). A single flight steps this struct from a
        reset, so the law's state after it is the flight's last, as after the Python loop; the
        flights of a batch step one state each and leave this struct alone."""
        return self._m, self._ctx

    def step(self, t: float, x: np.ndarray):
        """u (4,) at the control instant t from the measurement x (C-contiguous float64, (19,)),
        or None where the C refuses (the state is then as it was before the call)."""
        u = np.empty(4)
        if self._m.step(self._p, self._s, self._before, t, x, u) != 0:
            return None
        return u

    def evaluate(self, t: float, x: np.ndarray):
        """(u, dets, v, z_d''(t)) of the law at (t, x) with the present state (new arrays and a
        float), or None where the kernel refuses."""
        u, d, v, zdd = np.empty(4), np.empty(2), np.empty(4), np.empty(1)
        if self._m.fast(self._p, self._s, t, x, u, d, v, zdd) != 0:
            return None
        return u, d, v, float(zdd[0])

    def read(self) -> dict:
        """The whole state as plain data: ``z``, ``on``, ``dhat``, ``c``, ``dc``, ``n_updates``,
        ``h_prev``, ``t_prev``, ``t0`` (None before the first instant), ``n``, ``gaps``,
        ``x_used`` (None before the first instant), ``meas`` (the estimate's measurements,
        oldest first: (tau, y (19,), c (16,))), ``inputs`` (the held inputs: (t, u (4,), d^ (4,)),
        u with what the predictions add, d^ the estimates then). Read by name through the
        state's schema (:mod:`hierlin.codegen.robust_state`)."""
        self._m.dump(self._s, self._flat)
        W, H = self._W, self._H
        f = robust_state.unflatten(self._flat, W, H)
        started = bool(f["started"])
        meas = [(float(f["meas_t"][s]), f["meas_y"][s].copy(), f["meas_c"][s].copy())
                for s in ((f["meas_first"] + j) % W for j in range(f["n_meas"]))]
        inputs = [(float(f["input_t"][s]), f["input_u"][s].copy(), f["input_dhat"][s].copy())
                  for s in ((f["inputs_first"] + j) % H for j in range(f["n_inputs"]))]
        st = {key: f[name] for key, name in robust_state.SNAPSHOT_VECTORS.items()}
        st["on"] = st["on"] != 0
        if not started:   # what the last instant left: nothing yet
            st["h_prev"] = st["x_used"] = None
        return {**st, "t_prev": f["t_prev"] if started else None, "t0": f["t0"] if started else None,
                "n_updates": f["n_updates"], "n": f["n"], "gaps": f["gaps"], "meas": meas, "inputs": inputs}

    def write(self, st: dict) -> None:
        """Set the whole state from plain data with :meth:`read`'s keys (the rings from their
        first slot)."""
        W, H = self._W, self._H
        if len(st["meas"]) > W or len(st["inputs"]) > H:
            raise ValueError(f"the state holds {len(st['meas'])} measurements and {len(st['inputs'])} inputs; "
                             f"the struct has room for {W} and {H}")
        started = st["t_prev"] is not None
        f = {name: st[key] for key, name in robust_state.SNAPSHOT_VECTORS.items() if st[key] is not None}
        f.update(integrating=np.asarray(st["on"], dtype=float), n_updates=st["n_updates"], n=st["n"],
                 gaps=st["gaps"], started=float(started), n_meas=len(st["meas"]), n_inputs=len(st["inputs"]))
        if started:
            f.update(t_prev=st["t_prev"], t0=st["t0"])
        rings = {fl.name: np.zeros(fl.dims(W, H)) for fl in robust_state.FIELDS if fl.shape and fl.shape[0] in ("W", "H")}
        for j, (tau, y, c) in enumerate(st["meas"]):
            rings["meas_t"][j], rings["meas_y"][j], rings["meas_c"][j] = tau, y, c
        for j, (ti, u, d) in enumerate(st["inputs"]):
            rings["input_t"][j], rings["input_u"][j], rings["input_dhat"][j] = ti, u, d
        self._m.load(self._s, robust_state.flatten({**f, **rings}, W, H))
