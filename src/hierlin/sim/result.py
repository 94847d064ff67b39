"""What a run returns: :class:`SimulationResult` (and :class:`~hierlin.status.Status`), built
the same way by every loop (:func:`make_result`), and how a run is written for reading
(:func:`result_columns`, :func:`result_metrics`, :func:`write_result_tables`; the column names
are documented in ``docs/results.md`` and stay stable)."""

from __future__ import annotations

from dataclasses import dataclass, field

import importlib.util
from pathlib import Path

import numpy as np

from hierlin._util import atomic_write
from hierlin._version import __version__
from hierlin.engine.gains import linear_response
from hierlin.errors import InvalidInputError, SimulationError
from hierlin.quadload.model import STATE_NAMES
from hierlin.quadload.state import CABLE, MOMENTS, QUAT, X_L, yaw_of_quat
from hierlin.references.base import FLAT_POSITION
from hierlin.status import Status

__all__ = ["Status", "SimulationResult", "linear_response", "make_result", "result_columns", "result_metrics",
           "write_result_tables", "format_metrics", "parquet_available", "REFERENCE_COLUMNS", "ERROR_COLUMNS"]

#: The reference's columns of a quad-load run's table: x_d, y_d, z_d in m, psi_d in rad.
REFERENCE_COLUMNS = ("x_d", "y_d", "z_d", "psi_d")
#: The tracking errors: e_x = x_L1 - x_d, e_y = x_L2 - y_d, e_z = x_L3 - z_d (m), e_psi = psi - psi_d
#: wrapped into [-pi, pi) (rad).
ERROR_COLUMNS = ("e_x", "e_y", "e_z", "e_psi")


@dataclass(frozen=True)
class SimulationResult:
    """A closed-loop run and how it was made.

    Attributes
    ----------
    t : numpy.ndarray, shape (K,)
        Sample times in s (``t_eval`` clipped to where the run ended; the accepted steps for
        the compiled loop, the control instants under sample-and-hold).
    x : numpy.ndarray, shape (K, n)
        States (for the quad-load [q, Omega_B, x_L, v_L, p, omega], n = 19).
    u : numpy.ndarray, shape (K, m)
        Inputs: k(t, x) for continuous control, the applied (held, limited) input otherwise.
    h : numpy.ndarray, shape (K, n_outputs)
        Virtual outputs h_i (for a controller without linearized coordinates: the plant's
        ``tracking_outputs``, or an empty (K, 0) array).
    xi : tuple of numpy.ndarray
        Linearized states xi_i, each (K, r_i).
    linear : tuple of numpy.ndarray
        Linear responses exp((A_i + B_i F_i) t) xi_i(0), each (K, r_i).
    deviation : numpy.ndarray, shape (K, n_outputs)
        h_i(t) - L_i(t) (first entries of ``xi`` minus ``linear``).
    dets : numpy.ndarray, shape (K, n_layers)
        Determinant of each layer's decoupling matrix (beta1, det beta2).
    tension : numpy.ndarray or None
        Cable tension in N, where the plant declares a "tension" monitor.
    status : Status
    message : str
        A sentence saying how the run ended.
    t_final : float
        Time at which the integration stopped (never past ``t_end``).
    x_final : numpy.ndarray
        State at ``t_final``.
    settings : dict
        Solver, tolerances, parameters, gains, reference and package version.
    n_steps, n_rhs : int
        Accepted steps and right-hand-side evaluations.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    h: np.ndarray
    xi: tuple
    linear: tuple
    deviation: np.ndarray
    dets: np.ndarray
    tension: object
    status: Status
    message: str
    t_final: float
    x_final: np.ndarray
    settings: dict = field(default_factory=dict)
    n_steps: int = 0
    n_rhs: int = 0

    @property
    def beta1(self) -> np.ndarray:
        """beta1 along the run."""
        return self.dets[:, 0]

    @property
    def det_beta2(self) -> np.ndarray:
        """det(beta2) along the run."""
        return self.dets[:, 1]

    @property
    def max_deviation(self):
        """max_t |h_i(t) - L_i(t)| for each output (None for a controller without linearized
        coordinates)."""
        return None if self.deviation is None else np.max(np.abs(self.deviation), axis=0)

    def tracking_error(self, t_from: float = 0.0) -> np.ndarray:
        """‖(h1, h2, h3)‖ at the samples with t >= t_from: for the quad-load the load's
        position error ‖x_L - x_d‖ in m."""
        sel = self.t >= t_from
        h = self.h[sel]
        return np.linalg.norm(h[:, 0:3], axis=1)  # h1, h2, h3: outputs (any controller), not the state

    @property
    def ok(self) -> bool:
        return self.status is Status.COMPLETED


def _plant_monitor(plant, name, ts, X, U, forces=None):
    specs = tuple(plant.monitor_specs()) if hasattr(plant, "monitor_specs") else ()
    names = [s.name for s in specs]
    if name not in names or len(ts) == 0:
        return None
    with np.errstate(all="ignore"):
        vals = np.asarray(plant.monitor_values(ts, X, U) if forces is None
                          else plant.monitor_values(ts, X, U, forces=forces(ts, X)), dtype=float)
    return vals[:, names.index(name)]


def _evaluable(controller, ts, X, u_applied, status):
    """The controller's trajectory values at the samples; for a run that ended because the law
    (its reference) failed, the samples where it still evaluates (the failing last ones are
    dropped: their law values do not exist; t_final and x_final keep the stop)."""
    n = len(ts)
    while True:
        try:
            traj = controller.trajectory_values(ts[:n], X[:n])
            break
        except Exception:  # noqa: BLE001 - the failure the run ended with; re-raised if it did not
            if status is Status.COMPLETED or n <= 1:
                raise
            n -= 1
    return traj, ts[:n], X[:n], None if u_applied is None else u_applied[:n]


def make_result(plant, controller, ts, X, status, message, t_stop, x_stop, settings, n_steps,
                n_rhs, throw, u_applied=None, traj=None, forces=None) -> SimulationResult:
    """The result of a run from its samples (every loop ends here). With linearized
    coordinates (a controller with ``closed_loop`` and ``trajectory_values``) xi, the linear
    responses from the first sample and the deviations are computed; else h comes from the
    plant's ``tracking_outputs`` where it has one. ``traj``: the controller's
    ``trajectory_values`` at the samples, when the loop computed them already. A held run
    (``u_applied``: the input applied from each sample on) has its tension computed as its
    loop's monitor computes it: with the input held over the period ending at each sample and
    the external forces (``forces``: (times, states) -> (F_L, F_B)) there."""
    ts = np.asarray(ts, dtype=float)
    X = np.asarray(X, dtype=float).reshape(len(ts), -1)
    if hasattr(controller, "closed_loop") and hasattr(controller, "trajectory_values") and len(ts):
        if traj is None:
            traj, ts, X, u_applied = _evaluable(controller, ts, X, u_applied, status)
        u_ctrl, xi, dets = traj
        linear = tuple(linear_response(M, a[0], ts - ts[0]) for M, a in zip(controller.closed_loop, xi))
        h = np.stack([a[:, 0] for a in xi], axis=-1)
        Lh = np.stack([a[:, 0] for a in linear], axis=-1)
        dev = h - Lh
        for j, period in getattr(controller, "periodic_outputs", {}).items():
            dev[:, j] = dev[:, j] - period * np.floor(dev[:, j] / period + 0.5)
        u = u_ctrl if u_applied is None else u_applied
    else:  # a baseline: no linearized coordinates
        m = getattr(plant, "input_dim", None)
        if u_applied is not None:
            u = np.asarray(u_applied, dtype=float)
        elif len(ts):
            u = np.array([controller.control_unchecked(float(t), np.ascontiguousarray(x)) for t, x in zip(ts, X)])
        else:
            u = np.zeros((0, m or 0))
        xi, linear, dev = (), (), None
        if hasattr(plant, "tracking_outputs") and len(ts):
            h = plant.tracking_outputs(ts, X, controller.reference)
        else:
            h = np.zeros((len(ts), 0))
        dets = np.zeros((len(ts), 0))
    held = u if u_applied is None or len(u) == 0 else u[np.maximum(np.arange(len(u)) - 1, 0)]
    tension = _plant_monitor(plant, "tension", ts, X, held, forces)
    settings = dict(settings)
    params = getattr(plant, "params", None)
    settings.update({
        "params": params.as_dict() if hasattr(params, "as_dict") else (None if params is None else repr(params)),
        "plant": settings.get("plant", type(plant).__name__),
        "gains": [np.asarray(F).tolist() for F in getattr(controller, "gains", ())],
        "reference": repr(getattr(controller, "reference", None)),
        "controller": type(getattr(controller, "wrapped", controller)).__name__,
        "hierlin_version": __version__,
    })
    for key in ("state_names", "input_names"):
        if hasattr(plant, key):
            settings.setdefault(key, [str(n) for n in getattr(plant, key)])
    result = SimulationResult(
        t=ts, x=X, u=u, h=h, xi=xi, linear=linear, deviation=dev, dets=dets,
        tension=tension, status=status, message=message, t_final=float(t_stop),
        x_final=np.array(x_stop, dtype=float), settings=settings, n_steps=n_steps, n_rhs=n_rhs)
    if throw and status is not Status.COMPLETED:
        raise SimulationError(message, result=result)
    return result


def _quadload_layout(res) -> bool:
    return tuple(res.settings.get("state_names", ())) == STATE_NAMES or (
        "state_names" not in res.settings and res.x.ndim == 2 and res.x.shape[1] == 19)


def result_columns(res: SimulationResult, reference=None) -> dict:
    """The run as named columns (1-D arrays over the samples, in this order), as
    ``result.csv`` and ``result.parquet`` hold them (``docs/results.md``).

    ``t`` (s); the state by the plant's ``state_names`` (for the quad-load ``q0 ... q3``,
    ``Omega_B1 ... Omega_B3``, ``x_L1 ... x_L3``, ``v_L1 ... v_L3``, ``p1 ... p3``,
    ``omega1 ... omega3``, paper Table 1 order); the input by its ``input_names`` (``f``,
    ``M1``, ``M2``, ``M3``). For the quad-load with a reference also ``x_d, y_d, z_d, psi_d``
    (:data:`REFERENCE_COLUMNS`), ``e_x, e_y, e_z, e_psi`` (:data:`ERROR_COLUMNS`), the yaw
    ``psi`` and the drone position ``x_B1 ... x_B3`` = x_L - l p; then ``tension`` (N) where the
    plant monitors it, ``beta1`` and ``det_beta2`` where the controller has layers, and
    ``h_minus_L1 ...`` (h_i - L_i, the deviation from the linear response) where it has
    linearized coordinates.

    Parameters
    ----------
    res : SimulationResult
    reference : Reference, optional
        What the run tracked (``controller.reference``); without it no reference or error
        columns.

    Returns
    -------
    dict of str to numpy.ndarray
    """
    cols = {"t": np.asarray(res.t, dtype=float)}
    n, m = res.x.shape[1], res.u.shape[1] if res.u.ndim == 2 else 0
    names = list(res.settings.get("state_names") or [f"x{i}" for i in range(n)])
    inputs = list(res.settings.get("input_names") or [f"u{i}" for i in range(m)])
    if len(names) != n or len(inputs) != m:
        raise SimulationError(f"the result's state_names {names} / input_names {inputs} do not match its "
                              f"arrays x {res.x.shape}, u {res.u.shape}")
    cols.update({name: res.x[:, i] for i, name in enumerate(names)})
    cols.update({name: res.u[:, i] for i, name in enumerate(inputs)})
    if reference is not None and _quadload_layout(res) and len(res.t):
        r = np.asarray(reference.derivatives(np.asarray(res.t, dtype=float), 0)[:, 0, :], dtype=float)
        psi = yaw_of_quat(res.x[:, QUAT])
        e = np.column_stack([res.x[:, X_L] - r[:, FLAT_POSITION], psi - r[:, 3]])
        e[:, 3] -= 2 * np.pi * np.floor(e[:, 3] / (2 * np.pi) + 0.5)
        cols.update({name: r[:, i] for i, name in enumerate(REFERENCE_COLUMNS)})
        cols.update({name: e[:, i] for i, name in enumerate(ERROR_COLUMNS)})
        cols["psi"] = psi
        l = (res.settings.get("params") or {}).get("l")
        if l is not None:
            x_B = res.x[:, X_L] - float(l) * res.x[:, CABLE]
            cols.update({f"x_B{i + 1}": x_B[:, i] for i in range(3)})
    if res.tension is not None:
        cols["tension"] = np.asarray(res.tension, dtype=float)
    if res.dets.ndim == 2 and res.dets.shape[1] == 2:
        cols["beta1"], cols["det_beta2"] = res.dets[:, 0], res.dets[:, 1]
    elif res.dets.ndim == 2:
        cols.update({f"det_layer{j + 1}": res.dets[:, j] for j in range(res.dets.shape[1])})
    if res.deviation is not None:
        cols.update({f"h_minus_L{j + 1}": res.deviation[:, j] for j in range(res.deviation.shape[1])})
    k = len(cols["t"])
    bad = [name for name, v in cols.items() if len(v) != k]
    if bad:
        raise SimulationError(f"columns {bad} do not have the {k} samples of t")
    return cols


def result_metrics(res: SimulationResult, reference=None) -> dict:
    """The key numbers of a run (plain floats and lists, for JSON and the terminal).

    Returns
    -------
    dict
        ``status``, ``message``, ``t_final`` (s); ``error_window`` [t_from, t_to] (s) and
        ``error_window_kind`` (``"last period"`` for a periodic reference flown at least one
        period, else ``"whole run"``); ``max_error_m``, ``rms_error_m``: the load's position error
        ‖x_L - x_d‖ over the window, ``max_error_whole_run_m``, ``max_abs_e_psi_rad`` (over the
        window); ``min_tension_N``, ``max_thrust_N``, ``max_abs_moment_Nm`` (3), ``min_beta1``,
        ``min_abs_det_beta2``, ``max_abs_h_minus_L`` where the run has them (None otherwise).
    """
    t = np.asarray(res.t, dtype=float)
    out = {"status": res.status.value, "message": res.message, "t_final": float(res.t_final),
           "error_window": None, "error_window_kind": None, "max_error_m": None, "rms_error_m": None,
           "max_error_whole_run_m": None, "max_abs_e_psi_rad": None,
           "min_tension_N": None, "max_thrust_N": None, "max_abs_moment_Nm": None,
           "min_beta1": None, "min_abs_det_beta2": None, "max_abs_h_minus_L": None}
    if not len(t):
        return out
    cols = result_columns(res, reference)
    if "e_x" in cols:
        period = getattr(reference, "period", None)
        if period is not None and t[-1] - t[0] >= period:
            t_from, kind = float(t[-1] - period), "last period"
        else:
            t_from, kind = float(t[0]), "whole run"
        sel = t >= t_from
        err = np.sqrt(cols["e_x"] ** 2 + cols["e_y"] ** 2 + cols["e_z"] ** 2)
        out.update({"error_window": [t_from, float(t[-1])], "error_window_kind": kind,
                    "max_error_m": float(err[sel].max()), "rms_error_m": float(np.sqrt(np.mean(err[sel] ** 2))),
                    "max_error_whole_run_m": float(err.max()),
                    "max_abs_e_psi_rad": float(np.abs(cols["e_psi"][sel]).max())})
    if "tension" in cols:
        out["min_tension_N"] = float(np.min(cols["tension"]))
    if _quadload_layout(res) and res.u.ndim == 2 and res.u.shape[1] == 4:
        out["max_thrust_N"] = float(res.u[:, 0].max())
        out["max_abs_moment_Nm"] = np.abs(res.u[:, MOMENTS]).max(axis=0).tolist()
    if "beta1" in cols:
        out["min_beta1"] = float(np.min(cols["beta1"]))
        out["min_abs_det_beta2"] = float(np.min(np.abs(cols["det_beta2"])))
    if res.max_deviation is not None:
        out["max_abs_h_minus_L"] = res.max_deviation.tolist()
    return out


def format_metrics(metrics: dict) -> list:
    """The metrics as terminal lines (those the run has)."""
    m = metrics
    lines = [f"  status            {m['status']} ({m['message']})"]
    if m["max_error_m"] is not None:
        a, b = m["error_window"]
        whole = ("" if m["error_window_kind"] == "whole run"
                 else f"; max over the run {m['max_error_whole_run_m']:.4g} m")
        lines.append(f"  load error        max {m['max_error_m']:.4g} m, RMS {m['rms_error_m']:.4g} m over the "
                     f"{m['error_window_kind']} (t in [{a:.4g}, {b:.4g}] s){whole}; max |e_psi| "
                     f"{m['max_abs_e_psi_rad']:.3g} rad")
    if m["min_tension_N"] is not None or m["max_thrust_N"] is not None:
        parts = []
        if m["min_tension_N"] is not None:
            parts.append(f"min tension {m['min_tension_N']:.4g} N")
        if m["max_thrust_N"] is not None:
            parts.append(f"max thrust {m['max_thrust_N']:.4g} N, max |M| "
                         f"{np.round(m['max_abs_moment_Nm'], 4).tolist()} N m")
        lines.append("  vehicle           " + ", ".join(parts))
    if m["min_beta1"] is not None:
        lines.append(f"  singularity       min beta1 {m['min_beta1']:.4g}, min |det beta2| {m['min_abs_det_beta2']:.4g}")
    if m["max_abs_h_minus_L"] is not None:
        lines.append("  max |h_i - L_i|   " + ", ".join(f"{v:.2e}" for v in m["max_abs_h_minus_L"]))
    return lines


def parquet_available() -> bool:
    """Whether ``pyarrow`` (the optional writer of ``.parquet`` tables) is installed."""
    return importlib.util.find_spec("pyarrow") is not None


def write_result_tables(res: SimulationResult, out, reference=None, *, csv: bool = True,
                        parquet: bool | None = None, stem: str = "result") -> list:
    """Write :func:`result_columns` as ``stem.csv`` (header row of the column names, one row
    per sample, shortest round-trip numbers) and, where pyarrow is installed, ``stem.parquet``
    (atomically, into the folder ``out``, which must exist).

    Parameters
    ----------
    res : SimulationResult
    out : str or path
        The folder.
    reference : Reference, optional
        The run's reference (for the reference and error columns).
    csv : bool
        Write ``stem.csv``.
    parquet : bool, optional
        Write ``stem.parquet`` (default: when pyarrow is installed; True without it raises).
    stem : str
        File name without suffix.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    if parquet and not parquet_available():
        raise InvalidInputError("parquet=True needs pyarrow: pip install pyarrow (or pass parquet=None)")
    parquet = parquet_available() if parquet is None else parquet
    out = Path(out)
    cols = result_columns(res, reference)
    written = []
    if csv:
        names = list(cols)
        table = np.column_stack([cols[k] for k in names]) if names else np.zeros((0, 0))

        def write(f):
            f.write(",".join(names) + "\n")
            for row in table:
                f.write(",".join(repr(float(v)) for v in row) + "\n")

        written.append(atomic_write(out / f"{stem}.csv", write, text=True))
    if parquet:
        import pyarrow as pa
        import pyarrow.parquet as pq

        tab = pa.table({k: pa.array(np.asarray(v, dtype=float)) for k, v in cols.items()})
        written.append(atomic_write(out / f"{stem}.parquet", lambda f: pq.write_table(tab, f)))
    return written
