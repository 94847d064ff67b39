"""Monte Carlo over initial states, model mismatch, measurement noise and disturbances.

Every sample i draws everything random from its own child of
``numpy.random.SeedSequence(seed).spawn(n)``, so a result depends only on (spec, seed, i), never
on how the work is split: the local process pool and a Dask cluster give the same numbers,
sample for sample. Executors: ``"local"`` (processes on all cores, the default), ``"serial"``
and ``"dask"`` (``dask.distributed``, optional extra ``hierlin[dask]``: pass ``scheduler`` =
an address such as ``tcp://host:8786`` or a ``distributed.Client``).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass

import numpy as np

from hierlin._util import progress_bar
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.references.base import Saddle
from hierlin.sim.api import simulate
from hierlin.sim.conditions import Disturbance, MeasurementNoise
from hierlin.studies.factories import CONTROLLER_KINDS, controller_kind, make_controller

__all__ = ["MonteCarloSpec", "draw_sample", "run_sample", "monte_carlo", "CONTROLLERS"]

#: The controller names (:data:`hierlin.studies.factories.CONTROLLER_KINDS`).
CONTROLLERS = CONTROLLER_KINDS


@dataclass(frozen=True)
class MonteCarloSpec:
    """What varies, and how much (standard deviations of Gaussian draws).

    Parameters
    ----------
    controller : str
        One of :data:`CONTROLLERS` (:mod:`hierlin.studies.factories`).
    period : float
        Saddle period in s; the run starts on the reference (plus the drawn offsets).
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
    noise_position, noise_attitude : float
        Measurement noise (m, quaternion components).
    force : float
        Random force on the load, N (per axis, piecewise constant over 0.1 s).
    settle : float
        Errors are measured for t >= settle (s).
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
    noise_position: float = 0.0
    noise_attitude: float = 0.0
    force: float = 0.0
    settle: float = 7.0

    def __post_init__(self):
        try:
            controller_kind(self.controller)
        except InvalidInputError:
            raise InvalidInputError(f"controller must be one of {list(CONTROLLER_KINDS)}; "
                                    f"got controller = {self.controller!r}") from None
        for name in ("period", "t_end", "rate"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} must be positive; got {getattr(self, name)!r}")


def draw_sample(spec: MonteCarloSpec, child: np.random.SeedSequence) -> dict:
    """The random draws of one sample (plain numbers), from its own seed sequence."""
    rng = np.random.default_rng(child)
    axis = rng.normal(size=2)
    return {"d_position": (spec.position * rng.normal(size=3)).tolist(),
            "swing": float(spec.swing * rng.normal()), "swing_axis": axis.tolist(),
            "d_velocity": (spec.velocity * rng.normal(size=3)).tolist(),
            "m_L_factor": float(1 + spec.m_L * rng.normal()), "l_factor": float(1 + spec.l * rng.normal()),
            "noise_seed": int(rng.integers(2**31)), "force_seed": int(rng.integers(2**31))}


def run_sample(spec_dict: dict, i: int, entropy: int) -> dict:
    """Run sample i (a plain function of plain data, for any executor)."""
    spec = MonteCarloSpec(**spec_dict)
    child = np.random.SeedSequence(entropy).spawn(i + 1)[i]
    s = draw_sample(spec, child)
    P = QuadLoadParams()
    model = QuadLoad(P)
    plant = QuadLoad(QuadLoadParams(m_B=P.m_B, m_L=P.m_L * s["m_L_factor"], J_B=P.J_B,
                                    l=P.l * s["l_factor"], g=P.g))
    ref = Saddle(spec.period)
    x0 = reference_state(ref, 0.0, P)
    a = np.array([*s["swing_axis"], 0.0])
    a = a / (np.linalg.norm(a) or 1.0)
    p = x0[13:16]
    ang = s["swing"]
    p = p * np.cos(ang) + np.cross(a, p) * np.sin(ang) + a * (a @ p) * (1 - np.cos(ang))
    x0[13:16] = p / np.linalg.norm(p)
    x0[16:19] -= (x0[16:19] @ x0[13:16]) * x0[13:16]
    x0[7:10] += s["d_position"]
    x0[10:13] += s["d_velocity"]
    ctrl = make_controller(spec.controller, model, ref, rate=spec.rate)
    noise = None
    if spec.noise_position or spec.noise_attitude:
        noise = MeasurementNoise(position=spec.noise_position, attitude=spec.noise_attitude, seed=s["noise_seed"])
    dist = Disturbance(random_load=spec.force, seed=s["force_seed"]) if spec.force else None
    res = simulate(plant, ctrl, x0, t_end=spec.t_end, control_rate=spec.rate, noise=noise, disturbance=dist)
    e = res.tracking_error(spec.settle)
    ok = res.ok and e.size > 0
    return {"i": i, **s, "status": res.status.value, "t_final": float(res.t_final),
            "max_error_m": float(e.max()) if ok else None,
            "rms_error_m": float(np.sqrt(np.mean(e**2))) if ok else None}


def monte_carlo(spec: MonteCarloSpec, n: int, *, seed: int = 0, executor: str = "local",
                scheduler=None, workers: int | None = None, progress: bool = False) -> list:
    """Run n samples; returns one dict per sample, in sample order.

    Parameters
    ----------
    spec : MonteCarloSpec
    n : int
        Number of samples.
    seed : int
        Root of the seed sequence.
    executor : {"local", "serial", "dask"}
    scheduler : str or distributed.Client, optional
        For ``executor="dask"``.
    workers : int, optional
        Processes of the local executor (default: all cores).
    progress : bool
        Progress bar (tqdm).
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInputError(f"n must be a positive integer; got {n!r}")
    spec_d = asdict(spec)
    bar = progress_bar(progress, n, unit="sample")
    out = [None] * n

    def done(k, r):
        out[k] = r
        if bar is not None:
            bar.update(1)

    if executor == "serial":
        for k in range(n):
            done(k, run_sample(spec_d, k, seed))
    elif executor == "local":
        with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
            futs = {pool.submit(run_sample, spec_d, k, seed): k for k in range(n)}
            for f in as_completed(futs):
                done(futs[f], f.result())
    elif executor == "dask":
        try:
            from distributed import Client, as_completed as dask_as_completed
        except ImportError as exc:
            raise InvalidInputError("executor='dask' needs the optional extra: pip install 'hierlin[dask]'") from exc
        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
        try:
            futs = client.map(run_sample, [spec_d] * n, list(range(n)), [seed] * n, pure=False)
            index = {f.key: k for k, f in enumerate(futs)}
            for f in dask_as_completed(futs):
                done(index[f.key], f.result())
        finally:
            if not isinstance(scheduler, Client):
                client.close()
    else:
        raise InvalidInputError(f"executor must be 'local', 'serial' or 'dask'; got {executor!r}")
    if bar is not None:
        bar.close()
    return out
