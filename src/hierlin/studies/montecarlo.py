"""Monte Carlo over initial states, model mismatch, measurement noise and disturbances.

Every sample i draws everything random from its own child of
``numpy.random.SeedSequence(seed).spawn(n)``, so a result depends only on (spec, seed, i), never
on how the work is split: the local process pool and a Dask cluster give the same numbers,
sample for sample. The unit of work is a chunk of samples (:func:`run_samples`, at most
:data:`CHUNK`): one controller, the flights in C in one batch
(:func:`hierlin.sim.batch.simulate_batch`, a flight of a batch being the single flight bit for
bit) where the compiled flight can fly the controller, else one simulation each. Executors: ``"local"`` (processes on all cores, the default), ``"serial"``
and ``"dask"`` (``dask.distributed``, optional extra ``hierlin[dask]``: pass ``scheduler`` =
an address such as ``tcp://host:8786`` or a ``distributed.Client``; an address that does not
answer within ``connect_timeout`` seconds is an error that says so).

Nothing finished is lost. With ``stream=PATH`` every finished sample is appended at once to a
log of one JSON line per sample (:class:`hierlin._util.AppendLog`: whole lines, fsynced), after
a header line naming the spec, the seed and n. A local worker process that dies (killed, out
of memory, a crash in native code) breaks the pool and the samples in flight; the samples
already finished are kept, those in flight are run again one at a time in fresh pools (a sample
that kills its worker each time is thus found, and given up after ``retries`` lone attempts,
named in the error raised once every other sample has finished), and the rest goes on.
``resume=True`` reads the log of an interrupted run (a last line cut by the kill is dropped)
and runs only the samples it lacks. Rows pass through JSON whether they were computed now or
read back, so an interrupted and resumed run returns exactly the rows of an uninterrupted one
(:func:`rows_to_csv` then writes the same bytes).
"""

from __future__ import annotations

import contextlib
import functools
import json
import numbers
import os
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hierlin._util import AppendLog, atomic_write, progress_bar, read_log_lines, write_csv_atomic
from hierlin._version import __version__
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.references.base import Saddle
from hierlin.sim.api import simulate
from hierlin.sim.batch import simulate_batch
from hierlin.sim.conditions import Disturbance, MeasurementNoise, SampleAndHold, check_held_work
from hierlin.vehicles.wind import Aerodynamics, Dryden, Wind
from hierlin.sim.flight import held_compiled_unavailable
from hierlin.status import Status
from hierlin.studies.factories import CONTROLLER_KINDS, controller_kind, make_controller, make_reference

__all__ = ["MonteCarloSpec", "draw_sample", "run_sample", "run_samples", "monte_carlo", "rows_to_csv", "CONTROLLERS",
           "FIELDS", "TABLE_COLUMNS", "STREAM_FORMAT", "table_row", "rows_to_parquet", "spec_reference"]

#: The controller names (:data:`hierlin.studies.factories.CONTROLLER_KINDS`).
CONTROLLERS = CONTROLLER_KINDS

#: The columns of a sample's row (and of the CSV), in order.
FIELDS = ("i", "d_position", "swing", "swing_axis", "d_velocity", "m_L_factor", "l_factor", "noise_seed",
          "force_seed", "J_factor", "turbulence_seed", "status", "t_final", "max_error_m", "rms_error_m")

#: The columns of the CSV (and Parquet) table: :data:`FIELDS` with every list spread over one
#: column per entry (``d_position_x``, ...), so that each cell holds one number or word and the
#: table loads into pandas as it is (``docs/results.md``).
TABLE_COLUMNS = ("i", "d_position_x", "d_position_y", "d_position_z", "swing", "swing_axis_x", "swing_axis_y",
                 "d_velocity_x", "d_velocity_y", "d_velocity_z", "m_L_factor", "l_factor", "noise_seed",
                 "force_seed", "J_factor", "turbulence_seed", "status", "t_final", "max_error_m", "rms_error_m")
_SPREAD = {"d_position": ("x", "y", "z"), "swing_axis": ("x", "y"), "d_velocity": ("x", "y", "z")}

#: The header key of a stream file (its value is the format's version).
STREAM_FORMAT = "hierlin_montecarlo_stream"


@dataclass(frozen=True)
class MonteCarloSpec:
    """What varies, and how much (standard deviations of Gaussian draws).

    Parameters
    ----------
    controller : str
        One of :data:`CONTROLLERS` (:mod:`hierlin.studies.factories`).
    period : float
        Saddle period in s; the run starts on the reference (plus the drawn offsets).
    reference : dict, optional
        Another reference than the saddle, as plain data: ``{"kind": name, **parameters}``
        (:func:`hierlin.studies.factories.make_reference`; a scenario file's ``[reference]``);
        ``period`` is then unused.
    t_end : float
        Duration in s.
    rate : float
        Control rate in Hz (sample-and-hold).
    position : float
        Initial load-position offset, m (per axis).
    swing : float
        Initial cable swing, rad (tilt of p about a random horizontal axis).
    velocity : float
        Initial load-velocity offset, m/s (per axis).
    m_L, l : float
        Relative mismatch of the plant's load mass and cable length.
    inertia : float
        Relative mismatch of the plant's drone inertia (all axes by one factor; drawn after
        every other quantity, so a spec without it draws the same samples as before).
    noise_position, noise_attitude : float
        Measurement noise (m, quaternion components).
    force : float
        Random force on the load, N (per axis, piecewise constant over 0.1 s).
    turbulence : {"light", "moderate", "severe"} or None
        Dryden turbulence (MIL-F-8785C low altitude, :class:`~hierlin.vehicles.wind.Dryden`,
        seeded per sample) acting on both bodies through the default drag
        (:class:`~hierlin.vehicles.wind.Aerodynamics`): smooth gusts, where ``force`` steps.
        Its seed is drawn after every other quantity, so a spec without it draws the same
        samples as before.
    settle : float
        Errors are measured for t >= settle (s), in [0, t_end) (the command line takes t_end / 2).
    controller_options : dict, optional
        Keyword options of the controller kind (:func:`~hierlin.studies.factories.make_controller`),
        plain data, e.g. ``{"observer_bandwidth": 120.0}`` for ``"robust"``.
    """

    controller: str = "sampled-data"
    period: float = 7.0
    t_end: float = 14.0
    rate: float = 200.0
    position: float = 0.1
    swing: float = 0.05
    velocity: float = 0.05
    m_L: float = 0.05
    l: float = 0.02
    inertia: float = 0.0
    noise_position: float = 0.0
    noise_attitude: float = 0.0
    force: float = 0.0
    turbulence: str | None = None
    settle: float = 7.0
    controller_options: dict | None = None
    reference: dict | None = None

    def __post_init__(self):
        if self.reference is not None:
            if not isinstance(self.reference, dict) or "kind" not in self.reference:
                raise InvalidInputError(f"reference must be a dict {{'kind': name, **parameters}} (or None: the "
                                        f"saddle); got reference = {self.reference!r}")
            try:  # as the stream's header reads it back (tuples become lists)
                object.__setattr__(self, "reference", json.loads(json.dumps(self.reference, allow_nan=False)))
            except (TypeError, ValueError):
                raise InvalidInputError(f"reference must be plain finite data (numbers, strings, lists); got "
                                        f"reference = {self.reference!r}") from None
            spec_reference(self)  # builds it: a bad kind or parameter is refused here, by name
        try:
            controller_kind(self.controller)
        except InvalidInputError as exc:
            raise InvalidInputError(f"controller: {exc}") from None
        for name in ("period", "t_end", "rate"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} must be positive; got {getattr(self, name)!r}")
        if isinstance(self.settle, bool) or not isinstance(self.settle, numbers.Real) \
                or not 0 <= self.settle < self.t_end:
            raise InvalidInputError(f"settle must be in [0, t_end) (errors are measured for t >= settle); got "
                                    f"settle = {self.settle!r} with t_end = {self.t_end!r}: no error would be "
                                    f"measured. Pass settle=t_end / 2, as the command line does")
        if self.controller_options is not None:
            if not isinstance(self.controller_options, dict):
                raise InvalidInputError(f"controller_options must be a dict of the controller's keyword options; "
                                        f"got controller_options = {self.controller_options!r}")
            try:  # as the stream's header and every worker read it back (tuples become lists)
                plain = json.loads(json.dumps(self.controller_options, allow_nan=False))
            except (TypeError, ValueError):
                raise InvalidInputError(f"controller_options must be plain finite data (numbers, strings, lists): "
                                        f"each worker rebuilds the controller from it; got "
                                        f"{self.controller_options!r}") from None
            object.__setattr__(self, "controller_options", plain)
            kind = controller_kind(self.controller)
            unknown = [] if kind.any_options else sorted(set(plain) - set(kind.options))
            if unknown:
                raise InvalidInputError(f"controller_options {unknown} are not options of the {self.controller!r} "
                                        f"controller; it takes {list(controller_kind(self.controller).options)}")
            if "delay" in plain or "limits" in plain:
                raise InvalidInputError("controller_options cannot set delay or limits: the Monte Carlo flights "
                                        "have neither (a law built for them would predict what does not happen)")
            try:  # the values, here rather than in every worker (cached for this process)
                _controller(self.controller, self.period, self.rate, _reference_key(self),
                            json.dumps(plain, sort_keys=True), threading.get_ident())
            except InvalidInputError as exc:
                raise InvalidInputError(f"controller_options: {exc}") from None
        check_held_work(SampleAndHold(self.rate), self.t_end, what="each sample's flight")
        if self.turbulence is not None:
            Dryden(severity=self.turbulence, duration=self.t_end + 1.0)  # a bad severity is refused by name


def draw_sample(spec: MonteCarloSpec, child: np.random.SeedSequence) -> dict:
    """The random draws of one sample (plain numbers), from its own seed sequence."""
    rng = np.random.default_rng(child)
    axis = rng.normal(size=2)
    return {"d_position": (spec.position * rng.normal(size=3)).tolist(),
            "swing": float(spec.swing * rng.normal()), "swing_axis": axis.tolist(),
            "d_velocity": (spec.velocity * rng.normal(size=3)).tolist(),
            "m_L_factor": float(1 + spec.m_L * rng.normal()), "l_factor": float(1 + spec.l * rng.normal()),
            "noise_seed": int(rng.integers(2**31)), "force_seed": int(rng.integers(2**31)),
            "J_factor": float(1 + spec.inertia * rng.normal()), "turbulence_seed": int(rng.integers(2**31))}


def _child(entropy: int, i: int) -> np.random.SeedSequence:
    """Sample i's seed sequence: ``SeedSequence(entropy).spawn(i + 1)[i]``, made directly (O(1),
    not O(i): spawning 10,000 children per sample of a large run is quadratic)."""
    return np.random.SeedSequence(entropy, spawn_key=(i,))


def _setup(spec: MonteCarloSpec, i: int, entropy: int):
    """Sample i's draws and what they make: (draws, plant parameters, x0, conditions)."""
    s = draw_sample(spec, _child(entropy, i))
    P = QuadLoadParams()
    params = QuadLoadParams(m_B=P.m_B, m_L=P.m_L * s["m_L_factor"], J_B=np.asarray(P.J_B) * s["J_factor"],
                            l=P.l * s["l_factor"], g=P.g)
    x0 = reference_state(spec_reference(spec), 0.0, P)
    a = np.array([*s["swing_axis"], 0.0])
    a = a / (np.linalg.norm(a) or 1.0)
    p = x0[13:16]
    ang = s["swing"]
    p = p * np.cos(ang) + np.cross(a, p) * np.sin(ang) + a * (a @ p) * (1 - np.cos(ang))
    x0[13:16] = p / np.linalg.norm(p)
    x0[16:19] -= (x0[16:19] @ x0[13:16]) * x0[13:16]
    x0[7:10] += s["d_position"]
    x0[10:13] += s["d_velocity"]
    noise = None
    if spec.noise_position or spec.noise_attitude:
        noise = MeasurementNoise(position=spec.noise_position, attitude=spec.noise_attitude, seed=s["noise_seed"])
    dist = Disturbance(random_load=spec.force, seed=s["force_seed"]) if spec.force else None
    aero = None
    if spec.turbulence is not None:
        aero = Aerodynamics(wind=Wind(turbulence=Dryden(severity=spec.turbulence, seed=s["turbulence_seed"],
                                                        duration=spec.t_end + 1.0)))
    return s, params, x0, SampleAndHold(spec.rate, noise=noise, disturbance=dist, aero=aero)


def _row(spec, i, s, reference, status, t_final, T, X) -> dict:
    """The row of sample i from its samples: the load's position error ‖x_L - x_d‖ for t >=
    settle (the same arithmetic for every path, so a row does not depend on which ran it)."""
    sel = T >= spec.settle
    e = np.linalg.norm(X[sel, 7:10] - np.asarray(reference(T[sel]))[:, 0:3], axis=1)
    ok = status is Status.COMPLETED and e.size > 0
    return {"i": i, **s, "status": status.value, "t_final": float(t_final),
            "max_error_m": float(e.max()) if ok else None,
            "rms_error_m": float(np.sqrt(np.mean(e**2))) if ok else None}


def spec_reference(spec: "MonteCarloSpec"):
    """The reference of a spec: ``Saddle(spec.period)``, or ``spec.reference`` built by
    :func:`~hierlin.studies.factories.make_reference` (made once per process)."""
    return _reference(_reference_key(spec), spec.period)


def _reference_key(spec) -> str | None:
    """The spec's reference as a hashable key (None: the saddle of ``spec.period``)."""
    return None if spec.reference is None else json.dumps(spec.reference, sort_keys=True)


@functools.lru_cache(maxsize=8)
def _reference(key, period):
    if key is None:
        return Saddle(period)
    params = json.loads(key)
    kind = params.pop("kind")
    return make_reference(kind, **params)


@functools.lru_cache(maxsize=16)
def _controller(kind: str, period: float, rate: float, reference_key=None, options_key=None, thread=None):
    """(model, reference, controller) of a spec, made once per process and thread (the LQR
    design and the kernel's loading cost ~0.1 s, more than flying a chunk of samples); the
    controllers are reset by every run (a stateful one, the robust law, starts each flight
    afresh). ``thread``: the calling thread's id — a stateful controller must not fly two
    samples at once, as two threads of a Dask worker would with one shared object."""
    model = QuadLoad(QuadLoadParams())
    ref = _reference(reference_key, period)
    options = {} if options_key is None else json.loads(options_key)
    return model, ref, make_controller(kind, model, ref, rate=rate, **options)


def run_samples(spec_dict: dict, indices, entropy: int, nthreads: int | None = None) -> list:
    """Run the samples ``indices`` (a plain function of plain data, for any executor): one
    controller for all, the flights in C in one batch (:func:`hierlin.sim.batch.simulate_batch`)
    where the compiled flight can fly the controller, else one :func:`hierlin.simulate` each.
    A sample's row is the same whichever samples share its batch (a batch flight is the single
    flight, bit for bit).

    Parameters
    ----------
    spec_dict : dict
        The :class:`MonteCarloSpec` as a dict.
    indices : sequence of int
        The sample indices.
    entropy : int
        The run's seed.
    nthreads : int, optional
        Threads of the batch (default: the controller's; 1 in a worker of a pool).

    Returns
    -------
    list of dict
        The rows, in the order of ``indices``.
    """
    spec = MonteCarloSpec(**spec_dict)
    model, ref, ctrl = _controller(spec.controller, spec.period, spec.rate, _reference_key(spec),
                                   None if spec.controller_options is None
                                   else json.dumps(spec.controller_options, sort_keys=True),
                                   threading.get_ident())
    setups = [_setup(spec, int(i), entropy) for i in indices]
    if not setups:
        return []
    if held_compiled_unavailable(model, ctrl, setups[0][3], spec.t_end, batch=True) is None:
        batch = simulate_batch(ctrl, np.array([x0 for _, _, x0, _ in setups]), spec.t_end,
                               [c for *_, c in setups], params=[p for _, p, _, _ in setups],
                               trajectories=True, nthreads=nthreads)
        return [_row(spec, int(i), s, ref, st, t, T, X)
                for i, (s, *_), st, t, (T, X, _) in zip(indices, setups, batch.status, batch.t_stop,
                                                        batch.trajectories)]
    rows = []
    for i, (s, params, x0, cond) in zip(indices, setups):
        res = simulate(QuadLoad(params), ctrl, x0, t_end=spec.t_end, sampling=cond)
        rows.append(_row(spec, int(i), s, ref, res.status, res.t_final, res.t, res.x))
    return rows


def run_sample(spec_dict: dict, i: int, entropy: int) -> dict:
    """Run sample i alone (:func:`run_samples` of one).

    Parameters
    ----------
    spec_dict : dict
        The :class:`MonteCarloSpec` as a dict.
    i : int
        The sample index.
    entropy : int
        The run's seed.

    Returns
    -------
    dict
    """
    return run_samples(spec_dict, [i], entropy)[0]


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise InvalidInputError(f"seed must be a nonnegative integer (the root of numpy's SeedSequence); "
                                f"got seed = {seed!r}")
    return int(seed)


def _normalized(row: dict) -> dict:
    """The row as it reads back from JSON (what the stream holds and the CSV is written from)."""
    return json.loads(json.dumps({k: row[k] for k in FIELDS}, allow_nan=False))


def _header(spec_d: dict, n: int, seed: int) -> dict:
    return {STREAM_FORMAT: 1, "hierlin_version": __version__, "spec": spec_d, "n": n, "seed": seed}


def _read_stream(path: Path, header: dict) -> dict:
    """The rows of a stream file by sample index; refuses a file of another run."""
    lines, _ = read_log_lines(path)
    bad = f"{path} is not the stream of this Monte Carlo run"
    try:
        head = json.loads(lines[0]) if lines else None
    except json.JSONDecodeError:
        head = None
    if not isinstance(head, dict) or STREAM_FORMAT not in head:
        raise InvalidInputError(f"{bad} (no stream header); remove it, or pass --force to start over")
    differ = sorted(k for k in ("hierlin_version", "spec", "n", "seed") if head.get(k) != header[k])
    if differ:
        was = ", ".join(f"{k} = {head.get(k)!r}" for k in differ)
        raise InvalidInputError(f"{bad}: it was started with {was}; resume with the same options, or pass "
                                f"--force to start over")
    rows = {}
    for number, line in enumerate(lines[1:], start=2):
        try:
            row = json.loads(line)
            k = row["i"]
            ok = isinstance(k, int) and 0 <= k < header["n"] and set(row) == set(FIELDS)
        except (json.JSONDecodeError, KeyError, TypeError):
            ok = False
        if not ok:
            raise InvalidInputError(f"{path}: line {number} is not a sample of this run; pass --force to "
                                    f"start over")
        rows.setdefault(k, row)
    return rows


#: Largest number of samples flown in one batch (one task of a pool or a Dask cluster).
CHUNK = 256


def _chunks(todo, parts: int) -> list:
    """``todo`` in consecutive chunks: at least ``parts`` of them where there are enough samples
    (every worker busy), at most :data:`CHUNK` samples each."""
    size = max(1, min(CHUNK, -(-len(todo) // max(1, parts))))
    return [tuple(todo[j:j + size]) for j in range(0, len(todo), size)]


def _done_all(done, chunk, rows):
    for k, r in zip(chunk, rows):
        done(k, r)


def _pool_pass(spec_d, chunks, seed, window, done):
    """Run ``chunks`` in a fresh local pool, at most ``window`` in flight (one thread each).
    Returns (the samples of the chunks in flight when a dead worker broke the pool, the chunks
    not started then)."""
    queue = list(chunks)
    with ProcessPoolExecutor(max_workers=window) as pool:
        inflight = {}
        while queue or inflight:
            while queue and len(inflight) < window:
                c = queue.pop(0)
                try:
                    inflight[pool.submit(run_samples, spec_d, c, seed, 1)] = c
                except BrokenProcessPool:
                    return sorted(k for ch in inflight.values() for k in ch), [c] + queue
            finished, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = False
            for f in finished:
                c = inflight.pop(f)
                try:
                    rows = f.result()
                except BrokenProcessPool:
                    inflight[f] = c
                    broken = True
                    continue
                _done_all(done, c, rows)
            if broken:  # the pool is gone: everything in flight failed with it
                return sorted(k for ch in inflight.values() for k in ch), queue
    return [], []


def _run_local(spec_d, todo, seed, workers, retries, done):
    """The local process pool, a chunk of samples a task. A dead worker breaks the pool and
    every chunk in flight: their samples are run again one at a time (so that a sample that
    kills its worker every time is found and only it is charged), up to ``retries`` times
    alone; the rest goes on in a fresh pool. A sample given up is named in the error raised once
    every other sample has finished."""
    queue, suspects, given_up = _chunks(list(todo), 4 * workers), [], []
    attempts = dict.fromkeys(todo, 0)
    while queue or suspects:
        alone = bool(suspects)
        batch = [(suspects.pop(0),)] if alone else queue
        lost, rest = _pool_pass(spec_d, batch, seed, 1 if alone else workers, done)
        if not alone:
            queue = rest
            suspects += lost
        elif lost:
            k = lost[0]
            attempts[k] += 1
            if attempts[k] > retries:
                given_up.append(k)
            else:
                suspects.insert(0, k)
    if given_up:
        raise HierlinError(f"samples {sorted(given_up)} lost their worker process {retries + 1} times when run "
                           f"alone (killed, out of memory, or a crash in native code); every other sample "
                           f"finished and is kept")


def monte_carlo(spec: MonteCarloSpec, n: int, *, seed: int = 0, executor: str = "local",
                scheduler=None, workers: int | None = None, progress: bool = False,
                stream=None, resume: bool = False, retries: int = 2,
                connect_timeout: float = 5.0) -> list:
    """Run n samples; returns one dict per sample (the columns :data:`FIELDS`), in sample order.

    Parameters
    ----------
    spec : MonteCarloSpec
    n : int
        Number of samples.
    seed : int
        Root of the seed sequence (a nonnegative integer).
    executor : {"local", "serial", "dask"}
    scheduler : str or distributed.Client, optional
        For ``executor="dask"``.
    workers : int, optional
        Processes of the local executor (default: all cores).
    progress : bool
        Progress bar (tqdm).
    stream : str or path, optional
        Append every finished sample to this file as it finishes (see the module docstring);
        a new run replaces the file.
    resume : bool
        Continue the run whose stream is ``stream``: its samples are read back, not run again.
        Without an existing stream the run starts from the beginning.
    retries : int
        How often a sample whose worker process died is run again (local and Dask executors).
    connect_timeout : float
        Seconds to wait for a Dask scheduler given by address.

    Raises
    ------
    InvalidInputError
        A bad n, seed, executor, retries, timeout or scheduler address, or (with ``resume``) a
        stream of another run.
    HierlinError
        An unreachable Dask scheduler, or a sample whose worker died more than ``retries``
        times (the finished samples are in ``stream``).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInputError(f"n must be a positive integer; got {n!r}")
    n = int(n)
    seed = _check_seed(seed)
    if executor not in ("local", "serial", "dask"):
        raise InvalidInputError(f"executor must be 'local', 'serial' or 'dask'; got {executor!r}")
    if isinstance(retries, bool) or not isinstance(retries, numbers.Integral) or retries < 0:
        raise InvalidInputError(f"retries must be a nonnegative integer; got retries = {retries!r}")
    if not (isinstance(connect_timeout, numbers.Real) and np.isfinite(connect_timeout) and connect_timeout > 0):
        raise InvalidInputError(f"connect_timeout must be a positive number of s; got {connect_timeout!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, numbers.Integral)
                                or workers < 1):
        raise InvalidInputError(f"workers must be a positive integer; got workers = {workers!r}")
    if resume and stream is None:
        raise InvalidInputError("resume=True needs stream (the file of the interrupted run)")
    spec_d = asdict(spec)
    header = _header(spec_d, n, seed)
    out = [None] * n
    client = None
    log, fresh, appended = None, False, []
    if stream is not None:
        stream = Path(stream)
        if resume and os.path.lexists(stream):
            for k, row in _read_stream(stream, header).items():
                out[k] = row
            log, _ = AppendLog.reopen(stream)
        else:
            log = AppendLog.create(stream, json.dumps(header, sort_keys=True, allow_nan=False))
            fresh = True
    todo = [k for k in range(n) if out[k] is None]
    bar = progress_bar(progress, n, unit="sample")
    if bar is not None:
        bar.update(n - len(todo))

    def done(k, r):
        row = _normalized(r)
        if log is not None:
            log.append(json.dumps(row, allow_nan=False))
            appended.append(k)
        out[k] = row
        if bar is not None:
            bar.update(1)

    try:
        if executor == "dask" and todo:
            client = _dask_client(scheduler, float(connect_timeout))
        if not todo:
            pass
        elif executor == "serial":  # in this process, each batch on the controller's threads
            for c in _chunks(todo, 1):
                _done_all(done, c, run_samples(spec_d, c, seed))
        elif executor == "local":
            _run_local(spec_d, todo, seed, workers or os.cpu_count() or 1, int(retries), done)
        else:
            _run_dask(spec_d, todo, seed, client, int(retries), done)
    except BaseException:
        if log is not None and fresh and not appended:  # nothing worth resuming: no stream left
            log.close()
            with contextlib.suppress(OSError):
                os.unlink(stream)
        raise
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if client is not None and not _is_client(scheduler):
            client.close()
    return out


def _is_client(scheduler) -> bool:
    try:
        from distributed import Client
    except ImportError:
        return False
    return isinstance(scheduler, Client)


def _dask_client(scheduler, connect_timeout):
    """The Dask client: ``scheduler`` itself, or one connected to its address (a quick, clear
    error when nothing answers)."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise InvalidInputError("executor='dask' needs the optional extra: pip install 'hierlin[dask]'") from exc
    if isinstance(scheduler, Client):
        return scheduler
    try:
        return Client(scheduler, timeout=connect_timeout)
    except (OSError, TimeoutError) as exc:
        raise HierlinError(f"no Dask scheduler answered at {scheduler} within {connect_timeout:g} s ({exc}); "
                           f"start one (dask scheduler) and pass its address, e.g. tcp://host:8786, or "
                           f"use --executor local") from None
    except (ValueError, TypeError) as exc:
        raise InvalidInputError(f"scheduler must be a Dask address such as tcp://host:8786; got "
                                f"{scheduler!r} ({exc})") from None


def _run_dask(spec_d, todo, seed, client, retries, done):
    from distributed import as_completed as dask_as_completed

    workers = max(1, sum(client.nthreads().values())) if hasattr(client, "nthreads") else 1
    chunks = _chunks(list(todo), 4 * workers)  # one task a chunk of flights, each on one thread
    futs = client.map(run_samples, [spec_d] * len(chunks), chunks, [seed] * len(chunks), [1] * len(chunks),
                      pure=False, retries=retries)
    index = {f.key: c for c, f in zip(chunks, futs)}
    for f in dask_as_completed(futs):
        _done_all(done, index[f.key], f.result())


def table_row(row: dict) -> dict:
    """A row of :func:`monte_carlo` as the table holds it: the columns :data:`TABLE_COLUMNS`, a
    list (``d_position``, ``swing_axis``, ``d_velocity``) spread over one column per entry.

    Parameters
    ----------
    row : dict
        The columns :data:`FIELDS`.

    Returns
    -------
    dict
    """
    out = {}
    for k in FIELDS:
        if k in _SPREAD:
            values = row[k]
            if len(values) != len(_SPREAD[k]):
                raise InvalidInputError(f"row {row.get('i')!r}: {k} must have {len(_SPREAD[k])} entries; got {values!r}")
            out.update({f"{k}_{a}": v for a, v in zip(_SPREAD[k], values)})
        else:
            out[k] = row[k]
    return out


def rows_to_csv(path, rows) -> Path:
    """Write the rows of :func:`monte_carlo` as a tidy CSV (atomically): sorted by sample
    index, the columns :data:`TABLE_COLUMNS` (:func:`table_row`), numbers as Python writes
    them (shortest round-trip), a missing error (a sample that did not complete) an empty
    cell, so equal rows give equal bytes and ``pandas.read_csv`` reads it as it is.

    Parameters
    ----------
    path : str or path
    rows : sequence of dict
    """
    rows = sorted((_normalized(r) for r in rows), key=lambda r: r["i"])
    return write_csv_atomic(path, [table_row(r) for r in rows], fieldnames=TABLE_COLUMNS)


def rows_to_parquet(path, rows) -> Path:
    """Write the table of :func:`rows_to_csv` as Parquet (atomically; needs the optional
    ``pyarrow``).

    Parameters
    ----------
    path : str or path
    rows : sequence of dict
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise InvalidInputError("a Parquet table needs pyarrow: pip install pyarrow") from exc
    rows = [table_row(r) for r in sorted((_normalized(r) for r in rows), key=lambda r: r["i"])]
    tab = pa.table({k: [r[k] for r in rows] for k in TABLE_COLUMNS})
    return atomic_write(path, lambda f: pq.write_table(tab, f))
