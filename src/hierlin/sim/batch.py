"""Many sample-and-hold flights of one controller at once: :func:`simulate_batch`.

Each flight has its own initial state, vehicle (the plant's :class:`QuadLoadParams`: model
mismatch), conditions (:class:`SampleAndHold`: rate, delay, limits, noise, forces) and seeds;
the controller is one. A law with a compiled flight (a compiled HierarchicalController, a
:class:`SampledDataController` of one, the robust law) flies in C across OpenMP threads, one
flight per task (``fly_batch`` in ``hierlin/codegen/flight_loop.c``), in chunks; each is then
finished exactly as a single flight (:func:`hierlin.sim.flight.run_held_compiled`) is: so a
flight of a batch is the single flight, bit for bit, whatever the others do (tested, with
flights that end at different times). Any other law (a user's, written to docs/contracts.md)
flies its flights one after the other in the sample-and-hold loop, each the single flight.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hierlin.codegen.abi import FLIGHT_LAYOUT
from hierlin.control.protocols import declared_flight_kernel, declared_sampling, state_snapshot
from hierlin.errors import InvalidInputError
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import F_DRONE, F_LOAD, X_L
from hierlin.references.base import FLAT_POSITION
from hierlin._util import positive_number
from hierlin.sim.conditions import MAX_SAMPLES, SampleAndHold, check_held_work, check_law_for_loop
from hierlin.sim.flight import finish_flight, held_compiled_unavailable, plan_flight
from hierlin.sim.sampled import run_sampled, total_forces
from hierlin.status import Status
from hierlin._util import progress_bar

__all__ = ["simulate_batch", "BatchResult", "flight_metrics"]


@dataclass(frozen=True)
class BatchResult:
    """The flights of :func:`simulate_batch`, flight i at index i (arrays read-only).

    Attributes
    ----------
    status : tuple of Status
        How each flight ended.
    message : tuple of str
        The status in words (as :func:`hierlin.simulate`'s ``message``).
    t_stop : numpy.ndarray, shape (N,)
        Where each flight stopped, s (t_end when completed).
    x_final : numpy.ndarray, shape (N, 19)
        The state at the last sample.
    n_steps : numpy.ndarray, shape (N,)
        Control periods flown.
    max_error, rms_error : numpy.ndarray, shape (N,)
        Largest and root-mean-square distance of the load from the reference position over the
        samples, m.
    peak_thrust : numpy.ndarray, shape (N,)
        Largest applied thrust f, N.
    min_tension : numpy.ndarray, shape (N,)
        Smallest cable tension over the samples (external forces included), N.
    trajectories : tuple of (T, X, U) or None
        Each flight's instants (K,), states (K, 19) and applied inputs (K, 4), when asked for.
    settings : dict
        How the batch was made (t_end, N, nthreads, chunk, norm_tol, singular_margin).
    """

    status: tuple
    message: tuple
    t_stop: np.ndarray
    x_final: np.ndarray
    n_steps: np.ndarray
    max_error: np.ndarray
    rms_error: np.ndarray
    peak_thrust: np.ndarray
    min_tension: np.ndarray
    trajectories: tuple | None
    settings: dict

    @property
    def completed(self) -> np.ndarray:
        """Whether each flight reached t_end, (N,) bool."""
        return np.array([s is Status.COMPLETED for s in self.status])

    def __len__(self) -> int:
        return len(self.status)

    def __repr__(self) -> str:
        """A summary (a batch of thousands of flights would print thousands of lines): the
        count of each status and the spread of the errors."""
        counts = {}
        for st in self.status:
            counts[st.value] = counts.get(st.value, 0) + 1
        done = self.completed
        err = (f", max_error median {np.median(self.max_error[done]):.4g} m (max {self.max_error[done].max():.4g})"
               if done.any() else "")
        return (f"BatchResult({len(self)} flights: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
                + f"{err}, t_end = {self.settings.get('t_end')})")


def flight_metrics(plant, reference, T, X, U, forces=None, *, tension=None, ref_position=None) -> tuple:
    """(max_error, rms_error, peak_thrust, min_tension) of one flight.

    Parameters
    ----------
    plant : QuadLoad
        The flight's plant (its parameters give the tension).
    reference : Reference
        The tracked reference (its position columns).
    T, X, U : numpy.ndarray
        Instants (K,), states (K, 19), applied inputs (K, 4) as a run returns them (U[k] is
        applied from sample k on).
    forces : (F_L, F_B), optional
        External forces at the samples, (K, 3) each.
    tension : numpy.ndarray, optional
        The tension at the samples when known already (the C loop's monitor), (K,).
    ref_position : numpy.ndarray, optional
        The reference's position at T when known already, (K, 3).

    Returns
    -------
    tuple of 4 floats
    """
    r = np.asarray(reference(T))[:, FLAT_POSITION] if ref_position is None else ref_position
    e = np.linalg.norm(X[:, X_L] - r, axis=1)
    if tension is None:
        held = U[np.maximum(np.arange(len(T)) - 1, 0)]  # the input held over the period ending at each sample
        tension = plant.monitor_values(T, X, held, forces=forces)[:, 0]
    return float(e.max()), float(np.sqrt(np.mean(e * e))), float(U[:, 0].max()), float(np.min(tension))


def _per_flight(name, value, n, kind, make=None):
    """A sequence of n values of type ``kind`` (one shared value repeated)."""
    if value is None or isinstance(value, kind):
        return [value] * n
    try:
        seq = list(value)
    except TypeError:
        raise InvalidInputError(f"{name} must be a {kind.__name__} or a sequence of {n} of them; "
                                f"got {type(value).__name__}") from None
    if len(seq) != n:
        raise InvalidInputError(f"{name} must hold one entry per flight ({n}); got {len(seq)}")
    for i, v in enumerate(seq):
        if not isinstance(v, kind):
            raise InvalidInputError(f"{name}[{i}] must be a {kind.__name__}; got {v!r}")
    return seq


def _seeds(name, seeds, n):
    if seeds is None:
        return [None] * n
    arr = np.asarray(seeds)
    if arr.shape != (n,) or arr.dtype.kind not in "iu" or np.any(arr < 0):
        raise InvalidInputError(f"{name} must be {n} nonnegative integers (one per flight); got {seeds!r}")
    return [int(s) for s in arr]


def simulate_batch(controller, x0, t_end, sampling, *, params=None, noise_seeds=None, disturbance_seeds=None,
                   norm_tol=1e-6, singular_margin=1e-6, trajectories=False, nthreads=None, chunk=128,
                   progress=False) -> BatchResult:
    """Fly N sample-and-hold flights of one controller (see the module docstring): in C where
    the law declares a compiled flight, else one after another in the Python loop.

    Parameters
    ----------
    controller : Controller
        The law (docs/contracts.md). One that declares a compiled flight (``flight_kernel()``:
        a compiled kernel, or the robust law's C) flies in C; any other (a user's declared law,
        a law on the Python backend, the supervised law) flies each flight in turn through the
        sample-and-hold loop of :func:`hierlin.simulate`, more slowly, with the single flights'
        results; a law whose compiled flight admits only some flights (the supervised law:
        those whose start its capture test accepts) flies the others in the Python loop
        (``settings["engine"]``: ``"compiled"``, ``"python"`` or ``"mixed"``; ``n_compiled``). Its ``reference`` is what the errors are
        measured from; its ``model``'s parameters are the nominal vehicle (``QuadLoadParams()``
        for a law without a model).
    x0 : array_like, shape (N, 19) or (19,)
        Initial states (one for all flights when 1-D; N then comes from the other arguments).
    t_end : float
        Length of every flight in s.
    sampling : SampleAndHold or sequence of N
        The conditions, shared or per flight.
    params : QuadLoadParams or sequence of N, optional
        Each flight's vehicle (default: the controller's model, no mismatch).
    noise_seeds, disturbance_seeds : sequence of N int, optional
        Replace the seeds of each flight's noise / random forces (its conditions must have them).
    norm_tol, singular_margin : float
        As for :func:`hierlin.simulate`.
    trajectories : bool
        Keep each flight's (T, X, U).
    nthreads : int, optional
        OpenMP threads of the compiled flights (default: the controller's).
    chunk : int
        Flights per call of the C loop (memory: chunk x samples x 19 doubles).
    progress : bool
        A progress bar over the flights on a terminal.

    Returns
    -------
    BatchResult

    Raises
    ------
    InvalidInputError
        A bad argument (named, with its value); a law built for another rate than a flight's;
        for a law with a compiled flight, conditions the compiled flight cannot fly
        (:func:`hierlin.sim.flight.held_compiled_unavailable`).

    Notes
    -----
    A stateful law (the robust law) flies each flight with a state of its own; a flight that
    stops early is flown again from its start by the Python loop with the law itself (so that
    its status and message are the Python loop's), and the law's state is put back afterwards
    where the law declares ``snapshot()`` and ``restore(snapshot)`` (the robust law does).
    """
    fk = declared_flight_kernel(controller)
    # a compiled law of the quad-load (else, a user's law or one on the Python backend: the Python loop)
    compiled = fk is not None and fk.model_params is not None and fk.law.kernel_handle() is not None
    base = fk.law if compiled else controller
    model = base.model if compiled else None
    nominal = model.params if compiled else getattr(getattr(controller, "model", None), "params", None)
    nominal = QuadLoadParams() if nominal is None else nominal
    if not compiled and not callable(getattr(getattr(controller, "reference", None), "derivatives", None)):
        raise InvalidInputError(f"simulate_batch measures each flight's error from the law's reference: "
                                f"{type(controller).__name__}.reference is not a hierlin reference (with "
                                f"derivatives(t, order)); got {getattr(controller, 'reference', None)!r}")
    declared = declared_sampling(controller)
    t_end = positive_number("t_end", t_end)
    norm_tol = positive_number("norm_tol", norm_tol)
    if isinstance(singular_margin, bool) or not isinstance(singular_margin, (int, float, np.floating)) \
            or not 0 <= singular_margin < 1:
        raise InvalidInputError(f"singular_margin must be a number in [0, 1); got singular_margin = {singular_margin!r}")
    for name, v in (("trajectories", trajectories), ("progress", progress)):
        if not isinstance(v, (bool, np.bool_)):
            raise InvalidInputError(f"{name} must be True or False; got {name} = {v!r}")
    for name, v in (("chunk", chunk), ("nthreads", nthreads)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise InvalidInputError(f"{name} must be a positive integer; got {name} = {v!r}")
    try:
        X0 = np.array(x0, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"x0 must be states of shape (N, 19) or (19,); got {type(x0).__name__}") from None
    lengths = {len(v) for v in (params, sampling, noise_seeds, disturbance_seeds)
               if v is not None and hasattr(v, "__len__")}  # one QuadLoadParams or SampleAndHold has no length
    if X0.ndim == 2:
        lengths.add(X0.shape[0])
    if len(lengths) > 1:
        raise InvalidInputError(f"the per-flight arguments (x0, params, sampling, seeds) disagree on the number "
                                f"of flights: {sorted(lengths)}")
    n = lengths.pop() if lengths else 1
    if n < 1:
        raise InvalidInputError("simulate_batch needs at least one flight; got 0")
    if X0.ndim == 1:
        X0 = np.broadcast_to(X0, (n, X0.size))
    if X0.ndim != 2 or X0.shape[1] != 19:
        raise InvalidInputError(f"x0 must be states of shape (N, 19) or (19,); got shape {np.shape(x0)}")
    vehicles = [nominal if p is None else p for p in _per_flight("params", params, n, QuadLoadParams)]
    conds = _per_flight("sampling", sampling, n, SampleAndHold)
    if any(c is None for c in conds):
        raise InvalidInputError("sampling must be a SampleAndHold (or one per flight); got None")
    nseeds, dseeds = _seeds("noise_seeds", noise_seeds, n), _seeds("disturbance_seeds", disturbance_seeds, n)
    plans, checked, python_only = [], set(), set()
    shared = all(c is conds[0] for c in conds)   # one SampleAndHold for every flight: its refusal names none
    for i in range(n):
        c = conds[i]
        if nseeds[i] is not None:
            if c.noise is None:
                raise InvalidInputError(f"noise_seeds[{i}] = {nseeds[i]} but flight {i}'s sampling has no noise")
            c = dataclasses.replace(c, noise=dataclasses.replace(c.noise, seed=nseeds[i]))
        if dseeds[i] is not None:
            if c.disturbance is None:
                raise InvalidInputError(f"disturbance_seeds[{i}] = {dseeds[i]} but flight {i}'s sampling has no "
                                        "disturbance")
            c = dataclasses.replace(c, disturbance=dataclasses.replace(c.disturbance, seed=dseeds[i]))
        plant = model if model is not None and vehicles[i] == model.params else QuadLoad(vehicles[i])
        check_held_work(c, t_end, what=f"flight {i}" if n > 1 else "the flight")
        judged = (c.control_rate, c.delay_periods, c.delay, c.limits)
        if judged not in checked:   # the rate refused, other delays and limits warned of (once), as simulate does
            checked.add(judged)
            try:
                check_law_for_loop(controller, declared, c)
            except InvalidInputError as exc:
                raise InvalidInputError(f"flight {i}: {exc}" if not shared else str(exc)) from None
        why = held_compiled_unavailable(plant, controller, c, t_end, batch=True) if compiled else None
        if why and fk.admits is not None:   # a law that flies such a flight in the Python loop (the supervised law)
            python_only.add(i)
        elif why:
            raise InvalidInputError(why if n == 1 else f"flight {i}: {why}")
        x = plant.validate_state(X0[i], f"x0[{i}]")
        conds[i] = c
        plans.append((plant, x, c))
    threads = int(nthreads) if nthreads is not None else int(getattr(base, "nthreads", None) or 1)
    out = dict(status=[None] * n, message=[None] * n, t_stop=np.empty(n), x_final=np.empty((n, 19)), n_steps=np.empty(n, dtype=np.int64),
               max_error=np.empty(n), rms_error=np.empty(n), peak_thrust=np.empty(n), min_tension=np.empty(n))
    trajs = [None] * n if trajectories else None
    # a chunk's buffers hold chunk x (instants + 1) x 19 doubles (and as many monitors): at most
    # MAX_SAMPLES instants of all its flights together, whatever chunk asks (~150 MB a buffer)
    longest = max(int(np.ceil(t_end * c.control_rate)) + 1 for c in conds)
    chunk = max(1, min(int(chunk), MAX_SAMPLES // longest))
    bar = progress_bar(progress, n, unit="flight")
    finish = dict(norm_tol=norm_tol, singular_margin=float(singular_margin))
    # a re-flown early stop (or every flight, in the Python loop) steps the law itself: put its state back after
    kept = state_snapshot(controller)
    # the flights the C loop flies (all, for a compiled law, but those its declaration does not
    # admit: a supervisor's whose capture test refuses the start), the rest in the Python loop
    in_c = [i for i, (p, x, c) in enumerate(plans)
            if compiled and i not in python_only and (fk.admits is None or fk.admits(p, x, c))]
    in_python = sorted(set(range(n)) - set(in_c))
    try:
        if in_c:
            _fly_compiled(controller, base, plans, in_c, t_end, threads, int(chunk), out, trajs, bar, finish)
        if in_python:
            _fly_in_python(controller, plans, in_python, t_end, out, trajs, bar, finish)
    finally:
        if bar is not None:
            bar.close()
        if kept is not None:
            restore, snapshot = kept
            restore(snapshot)
    arrays = {k: v for k, v in out.items() if isinstance(v, np.ndarray)}
    for v in arrays.values():
        v.setflags(write=False)
    return BatchResult(status=tuple(out["status"]), message=tuple(out["message"]), trajectories=
                       None if trajs is None else tuple(trajs),
                       settings=dict(t_end=t_end, n_flights=n, nthreads=threads if compiled else 1,
                                     chunk=int(chunk), norm_tol=norm_tol, singular_margin=float(singular_margin),
                                     engine="compiled" if not in_python else "python" if not in_c else "mixed",
                                     n_compiled=len(in_c), controller=repr(controller)),
                       **arrays)


def _fly_compiled(controller, base, plans, index, t_end, threads, chunk, out, trajs, bar, finish) -> None:
    """The flights ``index`` in C, chunk by chunk, each finished as a single flight is: a
    pipeline, while the C loop flies chunk i (in a worker thread, without the GIL), Python packs
    chunk i + 1 and finishes chunk i - 1 (a core would idle otherwise)."""
    n, singular_margin = len(index), finish["singular_margin"]
    with ThreadPoolExecutor(max_workers=1) as pool:
        prev = None
        for lo in range(0, n, chunk):
            packed = _pack_chunk(controller, plans, index[lo:min(n, lo + chunk)], t_end, singular_margin)
            if prev is not None:
                prev[1].result()
            flying = pool.submit(_run_chunk, packed, threads)
            if prev is not None:
                _finish_chunk(base, prev[0], out, trajs, **finish)
                if bar is not None:
                    bar.update(len(prev[0]["plans"]))
            prev = (packed, flying)
        prev[1].result()
        _finish_chunk(base, prev[0], out, trajs, **finish)
        if bar is not None:
            bar.update(len(prev[0]["plans"]))


def _fly_in_python(controller, plans, index, t_end, out, trajs, bar, finish) -> None:
    """The flights ``index`` of a law without a compiled flight (a user's law, a law on the
    Python backend) or that its compiled flight does not admit: one after the other by the
    sample-and-hold loop of :func:`hierlin.simulate` (which resets the law at each start), each
    finished as a compiled flight is."""
    ref = controller.reference
    for j in index:
        plant, x, c = plans[j]
        Ti, Xi, Ui, status, message, t_stop, n_steps, _, _ = run_sampled(plant, controller, x, t_end, c, **finish)
        _record(out, trajs, j, plant, ref, c, Ti, Xi, Ui, status, message, t_stop, n_steps, None, None)
        if bar is not None:
            bar.update(1)


def _record(out, trajs, j, plant, ref, c, Ti, Xi, Ui, status, message, t_stop, n_steps, forces_known, tension,
            ref_position=None) -> None:
    """Write flight j's entries of ``out`` (and its trajectory) from its samples."""
    out["status"][j], out["message"][j] = status, message
    out["t_stop"][j], out["x_final"][j], out["n_steps"][j] = t_stop, Xi[-1], n_steps
    forces = forces_known
    if forces is None and (c.disturbance is not None or c.aero is not None):
        forces = total_forces(c.disturbance, c.aero, plant, Ti, Xi)
    (out["max_error"][j], out["rms_error"][j], out["peak_thrust"][j],
     out["min_tension"][j]) = flight_metrics(plant, ref, Ti, Xi, Ui, forces, tension=tension, ref_position=ref_position)
    if trajs is not None:
        trajs[j] = (Ti, Xi, Ui)


def _pack_chunk(controller, flights, index, t_end, singular_margin) -> dict:
    """The plans of one chunk's flights (``flights[j]`` for j in ``index``, the batch's
    numbering) and the buffers of its call of ``fly_batch``."""
    plans = [plan_flight(flights[j][0], controller, flights[j][1], t_end, flights[j][2],
                         singular_margin=singular_margin, batch=True) for j in index]
    m = len(plans)
    cap = max(p.n_int for p in plans)
    noisy = any(p.noise is not None for p in plans)
    NOISE = np.zeros((m, cap, 19)) if noisy else None
    ntab = max((0 if p.table is None else len(p.table)) for p in plans)
    RTAB = np.zeros((m, max(ntab, 1), 6)) if ntab else None
    for i, p in enumerate(plans):
        if p.noise is not None:
            NOISE[i, :p.n_int] = p.noise
        if p.table is not None:
            RTAB[i, :len(p.table)] = p.table
    forced = [p.sampling.disturbance is not None or p.sampling.aero is not None for p in plans]
    nm = plans[0].n_monitors
    if any(p.n_monitors != nm for p in plans):
        raise InvalidInputError("the flights of a batch must have the same monitors (the same kind of plant)")
    return dict(plans=plans, index=list(index), forced=forced, cap=cap, X0=np.stack([p.x0 for p in plans]),
                FC=np.stack([p.fc for p in plans]), NOISE=NOISE, RTAB=RTAB, T=np.empty((m, cap + 1)),
                X=np.empty((m, cap + 1, 19)), U=np.empty((m, cap, 4)),
                FR=np.zeros((m, cap + 1, 6)) if any(forced) else None,
                G=np.empty((m, cap + 1, nm)) if nm else None, OUT=np.empty((m, 4)))


def _run_chunk(c: dict, threads: int) -> None:
    """The C loop over one chunk (it releases the GIL: the next chunk is packed meanwhile)."""
    p0 = c["plans"][0]
    p0.module.fly_batch(c["X0"], c["FC"], p0.ctx, c["NOISE"], c["RTAB"], c["T"], c["X"], c["U"], c["FR"], c["G"],
                        c["OUT"], c["cap"], p0.fc.size, threads)


def _finish_chunk(base, c: dict, out, trajs, *, norm_tol, singular_margin) -> None:
    """Finish the flights of one flown chunk as single flights are finished, writing their
    entries of ``out``."""
    T, X, U, FR, G, OUT = c["T"], c["X"], c["U"], c["FR"], c["G"], c["OUT"]
    ref = base.reference
    ref_T, ref_R = np.zeros(0), np.zeros((0, 3))
    for i, p in enumerate(c["plans"]):
        fr = FR[i] if c["forced"][i] else None
        code, k_stop, n_saved, n_rhs = (int(v) for v in OUT[i])
        Ti, Xi, Ui, status, message, t_stop, n_steps, _, _ = finish_flight(
            p, code, k_stop, n_saved, n_rhs, T[i], X[i], U[i], fr, None if G is None else G[i], norm_tol=norm_tol,
            singular_margin=singular_margin)
        j = c["index"][i]
        forces = None
        if fr is not None and len(Ti) <= n_saved:
            forces = (fr[:len(Ti), F_LOAD], fr[:len(Ti), F_DRONE])
        # else, where the Python loop flew on past the C loop's stop: its forces, from the conditions
        known = len(Ti) <= n_saved and G is not None and p.fc[FLIGHT_LAYOUT["tension"]]
        tension = G[i, :len(Ti), -1] if known else None  # the C loop's (equal to the Python one to 1e-12)
        if len(Ti) > len(ref_T) or not np.array_equal(ref_T[:len(Ti)], Ti):  # flights share their instants
            ref_T, ref_R = Ti, np.asarray(ref(Ti))[:, FLAT_POSITION]
        _record(out, trajs, j, p.plant, ref, p.sampling, Ti, Xi, Ui, status, message, t_stop, n_steps, forces, tension,
                ref_position=ref_R[:len(Ti)])
