"""Plots of your own run: load tracking in 3-D and per axis, tracking errors, inputs against
their limits, the singularity monitors with their margins, the cable tension, and a dashboard
of all of them.

Every ``plot_*`` function takes a run — a :class:`~hierlin.sim.result.SimulationResult` (from
:func:`hierlin.simulate`) or a :class:`Run` (from :func:`load_run`, which reads the folder
``hierlin simulate SCENARIO --out DIR`` writes) — and returns a matplotlib Figure (Agg backend,
nothing is shown). :func:`write_plots` saves them all as PNGs; ``hierlin plot DIR`` and
``hierlin simulate ... --out DIR --plot`` call it.

>>> import hierlin as hl, hierlin.plots as hp
>>> model, ref = hl.QuadLoad(), hl.Saddle(7.0)
>>> res = hl.simulate(model, hl.HierarchicalController(model, ref), hl.paper_initial_state(), 7.0)
>>> fig = hp.plot_run(res, reference=ref)                         # doctest: +SKIP
>>> hp.write_plots(hp.as_run(res, reference=ref), "out")          # doctest: +SKIP

:func:`plot_comparison` overlays several runs of one reference (one per controller, say):
``hierlin compare`` draws one such figure per scenario.

Waypoints are drawn wherever the reference has them (``reference.points``): as markers in 3-D
and at their knot times per axis.
"""

from __future__ import annotations

import zipfile

import csv
import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierlin._util import save_figure_atomic
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.singularity import physical_conditions
from hierlin.quadload.state import yaw_of_quat
from hierlin.quadload.actuation import ActuatorLimits
from hierlin.references.kinds import make_reference

__all__ = ["Run", "as_run", "load_run", "plot_tracking", "plot_tracking_3d", "plot_errors", "plot_inputs",
           "plot_monitors", "plot_tension", "plot_run", "plot_comparison", "write_plots", "PLOT_FILES"]

#: The files :func:`write_plots` writes, in order.
PLOT_FILES = ("run.png", "tracking_3d.png", "tracking.png", "errors.png", "inputs.png", "monitors.png",
              "tension.png")

_AXES = ("x", "y", "z")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


@dataclass(frozen=True)
class Run:
    """A run as the plots need it (arrays over K samples, SI units).

    Attributes
    ----------
    t : numpy.ndarray, (K,)
        Times in s.
    x : numpy.ndarray, (K, 19)
        States [q, Omega_B, x_L, v_L, p, omega] (docs/symbols.md).
    u : numpy.ndarray, (K, 4)
        Inputs [f, M1, M2, M3] in N and N m.
    reference : numpy.ndarray or None, (K, 4)
        (x_d, y_d, z_d, psi_d) at ``t`` in m and rad.
    tension : numpy.ndarray or None, (K,)
        Cable tension in N.
    waypoints : numpy.ndarray or None, (M, 3)
        The reference's waypoints in m, when it has them.
    waypoint_times : numpy.ndarray or None, (M,)
        Their knot times in s.
    limits : ActuatorLimits or None
        The actuator limits of the run.
    l : float
        Cable length in m (the drone is at x_L - l p).
    title : str
        What the figures are titled with (scenario file and status, say).
    params : QuadLoadParams or None
        The vehicle the monitors are computed for (default: Table 2 with cable length l).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    reference: np.ndarray | None = None
    tension: np.ndarray | None = None
    waypoints: np.ndarray | None = None
    waypoint_times: np.ndarray | None = None
    limits: object = None
    l: float = 1.0
    title: str = ""
    params: object = None

    @property
    def x_L(self) -> np.ndarray:
        """Load position (K, 3) in m."""
        return self.x[:, 7:10]

    @property
    def x_B(self) -> np.ndarray:
        """Drone position x_L - l p (K, 3) in m."""
        return self.x[:, 7:10] - self.l * self.x[:, 13:16]

    @property
    def error(self) -> np.ndarray | None:
        """x_L - (x_d, y_d, z_d), (K, 3) in m, or None without a reference."""
        return None if self.reference is None else self.x_L - self.reference[:, 0:3]


def _waypoints_of(reference):
    pts = getattr(reference, "points", None)
    if pts is None:
        return None, None
    times = getattr(reference, "times", None)
    return np.asarray(pts, dtype=float)[:, 0:3], None if times is None else np.asarray(times, dtype=float)


def _limits_from_repr(text):
    """ActuatorLimits from its repr as simulate's settings store it, or None."""
    if not isinstance(text, str) or not text.startswith("ActuatorLimits("):
        return None

    def num(s):
        return float(s.strip())

    try:
        f_max = num(re.search(r"f_max=([^,)]+)", text).group(1))
        f_min = num(re.search(r"f_min=([^,)]+)", text).group(1))
        M = [num(v) for v in re.search(r"M_max=\(([^)]*)\)", text).group(1).split(",") if v.strip()]
        return ActuatorLimits(f_max=f_max, f_min=f_min, M_max=tuple(M))
    except (AttributeError, ValueError, InvalidInputError):
        warnings.warn(f"the run's actuator limits {text!r} cannot be read back; the input plots draw none "
                      f"(pass limits= to draw them)", RuntimeWarning, stacklevel=3)
        return None


def as_run(result, *, reference=None, limits=None, l: float | None = None, title: str = "") -> Run:
    """A :class:`Run` from a SimulationResult (or a Run, returned as it is).

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional
        The run's reference; without it the reference is recovered from the outputs h
        (h1 = x_Lz - z_d, h2 = x_Lx - x_d, h3 = x_Ly - y_d), where the result has them.
    limits : ActuatorLimits, optional
        Default: those the result's settings name.
    l : float, optional
        Cable length in m (default: the result's parameters, else 1).
    title : str

    Returns
    -------
    Run
    """
    if isinstance(result, Run):
        return result
    for name in ("t", "x", "u"):
        if not hasattr(result, name):
            raise InvalidInputError(f"result must be a SimulationResult or a hierlin.plots.Run; got {type(result).__name__}")
    return _build_run(getattr(result, "t"), getattr(result, "x"), getattr(result, "u"), getattr(result, "h", None),
                      getattr(result, "tension", None), getattr(result, "settings", {}) or {}, reference=reference,
                      limits=limits, l=l,
                      title=title or str(getattr(getattr(result, "status", None), "value", "")))


def _build_run(t, x, u, h, tension, settings, *, reference=None, limits=None, l=None, title="") -> Run:
    t, x, u = (np.asarray(a, dtype=float) for a in (t, x, u))
    if x.ndim != 2 or x.shape[1] != 19:
        raise InvalidInputError(f"the plots are of the quad-load (19 states); got states of shape {x.shape}")
    ref = None
    wp = wpt = None
    if reference is not None:
        ref = np.asarray(reference.derivatives(t, 0)[:, 0, :], dtype=float)
        wp, wpt = _waypoints_of(reference)
    elif h is not None and np.shape(h) == (len(t), 4):
        h = np.asarray(h, dtype=float)
        ref = np.column_stack([x[:, 7] - h[:, 1], x[:, 8] - h[:, 2], x[:, 9] - h[:, 0],
                               yaw_of_quat(x[:, 0:4]) - h[:, 3]])
    params = None
    if isinstance(settings.get("params"), dict):
        try:
            params = QuadLoadParams(**settings["params"])
        except (InvalidInputError, TypeError) as exc:
            raise InvalidInputError(f"the result's settings hold parameters QuadLoadParams refuses ({exc}); "
                                    f"rerun the simulation") from None
    if l is None:
        l = params.l if params is not None else 1.0
    return Run(t=t, x=x, u=u, reference=ref, tension=None if tension is None else np.asarray(tension, dtype=float),
               waypoints=wp, waypoint_times=wpt,
               limits=limits if limits is not None else _limits_from_repr(settings.get("limits")),
               l=float(l), title=title, params=params)


# ---------------------------------------------------------------------------------------------
# Reading a result folder
# ---------------------------------------------------------------------------------------------

def _norm(name: str) -> str:
    """A column name without its unit ("x_L1 [m]", "x_L1 (m)") and separators."""
    name = re.sub(r"\s*[\[(].*?[\])]\s*$", "", name.strip())
    return re.sub(r"[\s_]", "", name)


def _state_aliases() -> list:
    """Per state component the column names that may hold it (normalized by _norm): the old
    x0..x18 and the names of docs/symbols.md in their usual spellings."""
    out = []
    for i, base in enumerate(["q0", "q1", "q2", "q3"]):
        out.append({f"x{i}", base})
    for k, a in enumerate(_AXES):
        out.append({f"x{4 + k}", f"OmegaB{k + 1}", f"OmegaB{a}", f"Omega{k + 1}", f"Omega{a}", f"OmegaB{a.upper()}"})
    for k, a in enumerate(_AXES):
        out.append({f"x{7 + k}", f"xL{k + 1}", f"xL{a}", f"{a}L", f"xL{a.upper()}"})
    for k, a in enumerate(_AXES):
        out.append({f"x{10 + k}", f"vL{k + 1}", f"vL{a}", f"v{a}L", f"vL{a.upper()}"})
    for k, a in enumerate(_AXES):
        out.append({f"x{13 + k}", f"p{k + 1}", f"p{a}"})
    for k, a in enumerate(_AXES):
        out.append({f"x{16 + k}", f"omega{k + 1}", f"omega{a}"})
    return out


_INPUT_ALIASES = [{"f", "u0", "thrust"}, {"M1", "u1"}, {"M2", "u2"}, {"M3", "u3"}]
_REFERENCE_ALIASES = [{"xd", "xref"}, {"yd", "yref"}, {"zd", "zref"}, {"psid", "psiref"}]


def _read_csv_table(path: Path):
    text = path.read_text(encoding="utf-8-sig")
    rows = [r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))]
    if len(rows) < 2:
        raise HierlinError(f"{path} holds no samples (a header and at least one row are needed)")
    header = [_norm(c) for c in rows[0]]
    try:
        data = np.array([[float(c) for c in r] for r in rows[1:]], dtype=float)
    except ValueError as exc:
        raise HierlinError(f"{path}: a cell is not a number ({exc}); rerun hierlin simulate") from None
    if data.shape[1] != len(header):
        raise HierlinError(f"{path}: {data.shape[1]} values per row but {len(header)} column names")
    return header, data


def _pick(header, data, aliases, what, path, required=True):
    cols = []
    for k, names in enumerate(aliases):
        hit = [i for i, h in enumerate(header) if h in names]
        if not hit:
            if not required:
                return None
            raise HierlinError(f"{path}: no column for {what}[{k}] (looked for {sorted(names)}); the columns are "
                               f"{header[:40]}")
        cols.append(hit[0])
    return data[:, cols]


def _read_result_csv(path: Path) -> dict:
    """t, x, u (and the reference, the tension where present) from result.csv, with the old
    column names (t, x0..x18, f, M1..M3, h1..h4, tension) or named ones (x_L1 or x_L, ...)."""
    header, data = _read_csv_table(path)
    out = {"t": _pick(header, data, [{"t", "time"}], "t", path)[:, 0],
           "x": _pick(header, data, _state_aliases(), "x", path),
           "u": _pick(header, data, _INPUT_ALIASES, "u", path)}
    ref = _pick(header, data, _REFERENCE_ALIASES[:3], "reference", path, required=False)
    if ref is not None:
        psi = _pick(header, data, _REFERENCE_ALIASES[3:], "reference", path, required=False)
        out["reference"] = np.column_stack([ref, psi if psi is not None else np.zeros(len(ref))])
    else:
        h = _pick(header, data, [{"h1"}, {"h2"}, {"h3"}, {"h4"}], "h", path, required=False)
        if h is not None:
            out["h"] = h
    ten = _pick(header, data, [{"tension", "T"}], "tension", path, required=False)
    out["tension"] = None if ten is None else ten[:, 0]
    return out


def load_run(result_dir) -> Run:
    """Read the folder ``hierlin simulate SCENARIO --out DIR`` wrote.

    The samples come from ``result.npz`` where it is there, else from ``result.csv`` (whose
    columns may carry the old names ``x0 … x18`` or the named ones, ``x_L1`` / ``x_L``, ...,
    with or without units); ``result.json`` gives the scenario, whose reference (and its
    waypoints) is rebuilt, the cable length and the actuator limits.

    Parameters
    ----------
    result_dir : str or path

    Returns
    -------
    Run

    Raises
    ------
    HierlinError
        The folder holds no readable result; the message names the file and what to do.
    """
    d = Path(result_dir)
    redo = f"rerun hierlin simulate SCENARIO --out {d}"
    if not d.is_dir():
        raise HierlinError(f"{d} is not a folder; pass the folder hierlin simulate SCENARIO --out DIR wrote")
    meta = {}
    if (d / "result.json").is_file():
        try:
            meta = json.loads((d / "result.json").read_bytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise HierlinError(f"{d / 'result.json'} is not valid JSON ({type(exc).__name__}: {exc}); {redo}") from None
        if not isinstance(meta, dict):
            raise HierlinError(f"{d / 'result.json'} is not a result of hierlin simulate; {redo}")
    if (d / "result.npz").is_file():
        try:
            with np.load(d / "result.npz", allow_pickle=False) as z:
                arrays = {k: np.asarray(z[k], dtype=float) for k in ("t", "x", "u", "h", "tension") if k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise HierlinError(f"{d / 'result.npz'} cannot be read ({type(exc).__name__}: {exc}); {redo}") from None
        missing = [k for k in ("t", "x", "u") if k not in arrays]
        if missing:
            raise HierlinError(f"{d / 'result.npz'} has no {', '.join(missing)}; {redo}")
    elif (d / "result.csv").is_file():
        arrays = _read_result_csv(d / "result.csv")
    else:
        raise HierlinError(f"{d} holds no result.npz or result.csv (write one with hierlin simulate SCENARIO --out DIR)")
    t, x, u = arrays["t"], arrays["x"], arrays["u"]
    if t.ndim != 1 or t.size == 0 or x.shape != (t.size, 19) or u.shape != (t.size, 4):
        raise HierlinError(f"{d}: t of shape {t.shape}, x {x.shape}, u {u.shape}; a result has t (K,), x (K, 19) "
                           f"and u (K, 4); {redo}")
    reference = None
    scenario = meta.get("scenario")
    if isinstance(scenario, dict) and isinstance(scenario.get("reference"), dict):
        spec = dict(scenario["reference"])
        try:
            reference = make_reference(spec.pop("kind"), **spec)
        except (InvalidInputError, KeyError) as exc:
            raise HierlinError(f"{d / 'result.json'}: its reference cannot be rebuilt ({exc}); {redo}") from None
    settings = meta.get("settings", {}) if isinstance(meta.get("settings"), dict) else {}
    name = Path(str(meta.get("scenario_file", d.name))).name
    title = f"{name}: {meta['status']}" if "status" in meta else name
    run = _build_run(t, x, u, arrays.get("h"), arrays.get("tension"), settings, reference=reference, title=title)
    if reference is None and "reference" in arrays:
        run = Run(**{**run.__dict__, "reference": arrays["reference"]})
    return run


# ---------------------------------------------------------------------------------------------
# The plots
# ---------------------------------------------------------------------------------------------

def _run_of(result, reference):
    return as_run(result, reference=reference) if not isinstance(result, Run) else result


def _draw_3d(ax, run: Run):
    ax.plot(*run.x_L.T, color="C0", lw=1.5, label="load $x_L$")
    ax.plot(*run.x_B.T, color="C2", lw=0.8, alpha=0.7, label="drone $x_B = x_L - l p$")
    if run.reference is not None:
        ax.plot(*run.reference[:, 0:3].T, "--", color="k", lw=1, label="load reference")
    if run.waypoints is not None:
        ax.scatter(*run.waypoints.T, color="C3", marker="D", s=30, depthshade=False, label="waypoints", zorder=5)
    ax.scatter(*run.x_L[0], color="C0", marker="o", s=20, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def _title(fig, run: Run, what: str):
    fig.suptitle(f"{what}: {run.title}" if run.title else what, fontsize=10)


def _outside_legend(fig, axes, ncol=None, extra=()):
    """One legend for the figure, below the axes (outside them: never on a curve); ``extra``:
    more handles (proxy artists) after those of the axes."""
    handles, labels, seen = [], [], set()
    for ax in np.atleast_1d(axes).ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in seen:
                seen.add(lab)
                handles.append(h)
                labels.append(lab)
    for h in extra:
        handles.append(h)
        labels.append(h.get_label())
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=ncol or min(len(labels), 5), fontsize=8)


def plot_tracking_3d(result, *, reference=None):
    """The load's path in 3-D with the drone's, the reference and its waypoints.

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional
        The run's reference (a Run carries its own).

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    plt = _plt()
    fig = plt.figure(figsize=(7.5, 6.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    _draw_3d(ax, run)
    _outside_legend(fig, ax, ncol=3)
    _title(fig, run, "load tracking in 3-D")
    return fig


def plot_tracking(result, *, reference=None):
    """The load position per axis against the reference (waypoints at their knot times).

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True, layout="constrained")
    for k, ax in enumerate(axes):
        ax.plot(run.t, run.x_L[:, k], color="C0", label="load $x_L$")
        if run.reference is not None:
            ax.plot(run.t, run.reference[:, k], "--", color="k", lw=1, label="reference")
        if run.waypoints is not None and run.waypoint_times is not None:
            ax.plot(run.waypoint_times, run.waypoints[:, k], "D", color="C3", ms=5, label="waypoints")
        ax.set_ylabel(f"{_AXES[k]} [m]")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    _outside_legend(fig, axes)
    _title(fig, run, "load position per axis")
    return fig


def plot_errors(result, *, reference=None):
    """The load's tracking error per axis and its norm, in m (log scale for the norm).

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    if run.error is None:
        raise InvalidInputError("plot_errors needs the reference: pass reference= (or a result with outputs h)")
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True, layout="constrained")
    e = run.error
    for k in range(3):
        axes[0].plot(run.t, e[:, k], color=f"C{k}", label=f"{_AXES[k]}$_L$ - {_AXES[k]}$_d$")
    axes[0].axhline(0, color="k", lw=0.6)
    axes[0].set_ylabel("error [m]")
    n = np.linalg.norm(e, axis=1)
    axes[1].semilogy(run.t, np.maximum(n, 1e-16), color="C3", label=r"$\|x_L - x_d\|$")
    axes[1].set_ylabel(r"$\|x_L - x_d\|$ [m]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].set_title(f"max {n.max():.3g} m, final {n[-1]:.3g} m", fontsize=9)
    _outside_legend(fig, axes, ncol=4)
    _title(fig, run, "tracking error")
    return fig


def plot_inputs(result, limits=None, *, reference=None):
    """Thrust and moments against the actuator limits (dashed; the run's own by default).

    Parameters
    ----------
    result : SimulationResult or Run
    limits : ActuatorLimits, optional
        Default: the run's (none drawn where there are none).
    reference : Reference, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    limits = limits if limits is not None else run.limits
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True, layout="constrained")
    names = ("f [N]", "$M_1$ [N m]", "$M_2$ [N m]", "$M_3$ [N m]")
    for k, ax in enumerate(axes):
        ax.plot(run.t, run.u[:, k], color=f"C{k}", lw=1, label="input" if k == 0 else None)
        if limits is not None:
            bounds = (limits.f_min, limits.f_max) if k == 0 else (-limits.M_max[k - 1], limits.M_max[k - 1])
            for b in bounds:
                if np.isfinite(b):
                    ax.axhline(b, color="r", ls="--", lw=1, label="limit")
        ax.set_ylabel(names[k])
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("actuator limits dashed" if limits is not None else "no actuator limits in this run",
                      fontsize=9, loc="right")
    _outside_legend(fig, axes, ncol=2)
    _title(fig, run, "inputs")
    return fig


def _monitors(run: Run):
    """The margins of the singular conditions along the run (> 0: regular), as name -> array."""
    P = run.params if run.params is not None else QuadLoadParams(l=run.l)
    with np.errstate(all="ignore"):
        N1 = np.asarray(QuadLoad(P).dynamics(run.x, run.u), dtype=float)[:, 12] + P.g
        c = physical_conditions(run.x, N1, P)
    out = {r"$N_1 = \ddot x_{Lz} + g$ [m/s$^2$]": c["N1"], r"$-p_3$": -c["p3"], r"$R(3,3)$": c["R33"],
           r"$-(p, R e_3)$": -c["pRe3"]}
    if run.tension is not None:
        out["tension [N]"] = run.tension
    return out


def plot_monitors(result, *, reference=None):
    """The singular conditions of §3.3 along the run as margins (> 0: regular; the singular
    side shaded), each with its smallest value.

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    mons = _monitors(run)
    plt = _plt()
    fig, axes = plt.subplots(len(mons), 1, figsize=(9, 1.7 * len(mons) + 1), sharex=True, layout="constrained")
    for ax, (name, v) in zip(axes, mons.items()):
        ax.plot(run.t, v, color="C0", lw=1, label="margin")
        ax.axhline(0, color="k", lw=0.8)
        top = max(float(np.nanmax(v)), 0.0) if np.any(np.isfinite(v)) else 1.0
        ax.set_ylim(min(float(np.nanmin(v)), 0.0) - 0.08 * (top + 1e-12), top * 1.1 + 1e-12)
        ax.axhspan(ax.get_ylim()[0], 0, color="r", alpha=0.12, label="singular side")
        k = int(np.nanargmin(v))
        ax.plot(run.t[k], v[k], "v", color="C3", label="smallest margin")
        ax.set_ylabel(name, fontsize=8)
        ax.set_title(f"min {v[k]:.4g} at t = {run.t[k]:.3g} s", fontsize=8, loc="right")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    _outside_legend(fig, axes, ncol=3)
    _title(fig, run, "singularity margins (> 0: regular)")
    return fig


def plot_tension(result, *, reference=None):
    """The cable tension in N (zero: a slack cable, where the model stops holding).

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    if run.tension is None:
        raise InvalidInputError("plot_tension needs the tension; the result has none")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.5), layout="constrained")
    ax.plot(run.t, run.tension, color="C1", label="tension")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tension [N]")
    ax.set_title(f"min {np.min(run.tension):.4g} N", fontsize=9, loc="right")
    ax.grid(alpha=0.3)
    _title(fig, run, "cable tension")
    return fig


def plot_run(result, *, reference=None, limits=None):
    """A dashboard of the run: 3-D tracking, the load per axis, the error, the thrust and
    moments (with the limits), the monitors' margins and the tension.

    Parameters
    ----------
    result : SimulationResult or Run
    reference : Reference, optional
    limits : ActuatorLimits, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    run = _run_of(result, reference)
    limits = limits if limits is not None else run.limits
    plt = _plt()
    fig = plt.figure(figsize=(16, 9), layout="constrained")
    gs = fig.add_gridspec(3, 3)
    ax3 = fig.add_subplot(gs[0:2, 0], projection="3d")
    _draw_3d(ax3, run)
    ax3.set_title("load tracking", fontsize=9)
    axes = []
    for k in range(3):
        ax = fig.add_subplot(gs[k, 1])
        ax.plot(run.t, run.x_L[:, k], color="C0")
        if run.reference is not None:
            ax.plot(run.t, run.reference[:, k], "--", color="k", lw=1)
        if run.waypoints is not None and run.waypoint_times is not None:
            ax.plot(run.waypoint_times, run.waypoints[:, k], "D", color="C3", ms=4)
        ax.set_ylabel(f"{_AXES[k]} [m]")
        ax.grid(alpha=0.3)
        axes.append(ax)
    axes[-1].set_xlabel("t [s]")
    ax = fig.add_subplot(gs[2, 0])
    if run.error is not None:
        ax.semilogy(run.t, np.maximum(np.linalg.norm(run.error, axis=1), 1e-16), color="C3")
        ax.set_ylabel(r"$\|x_L - x_d\|$ [m]")
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(gs[0, 2])
    ax.plot(run.t, run.u[:, 0], color="C0", lw=1)
    ax.set_ylabel("f [N]")
    ax2 = fig.add_subplot(gs[1, 2], sharex=ax)
    for k in range(1, 4):
        ax2.plot(run.t, run.u[:, k], color=f"C{k}", lw=1, label=f"$M_{k}$")
    ax2.set_ylabel("M [N m]")
    ax2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    if limits is not None:
        for b in (limits.f_min, limits.f_max):
            if np.isfinite(b):
                ax.axhline(b, color="r", ls="--", lw=1)
    for a in (ax, ax2):
        a.grid(alpha=0.3)
    ax = fig.add_subplot(gs[2, 2])
    mons = _monitors(run)
    scale = {name: max(float(np.nanmax(np.abs(v))), 1e-12) for name, v in mons.items()}
    for j, (name, v) in enumerate(mons.items()):
        ax.plot(run.t, v / scale[name], lw=1, color=f"C{j}", label=name.replace(" [m/s$^2$]", "").replace(" [N]", ""))
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("margin / its max (> 0: regular)", fontsize=8)
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3)
    # the 3-D legend goes below the axes, where it covers nothing
    _outside_legend(fig, ax3, ncol=5)
    _title(fig, run, "run")
    return fig


def _stopped(result):
    """The status of a run that ended before its end time, else None (a Run carries no status)."""
    status = getattr(result, "status", None)
    return None if status is None or getattr(status, "value", status) == "completed" else status


_ERROR_FLOOR = 1e-9  # m: plot_comparison draws smaller errors (exactly zero at an exact start) here


def _zoom_on_reference(ax, ref, paths, axes="xy"):
    """Limit ``ax`` to the reference's extent padded by its span (at least 1 m) where a
    path leaves that box; return the labels of the paths that leave it."""
    lo, hi = np.nanmin(ref, axis=0), np.nanmax(ref, axis=0)
    pad = max(float(np.max(hi - lo)), 1.0)
    lo, hi = lo - pad, hi + pad
    away = [label for label, P in paths.items()
            if np.any(~np.isfinite(P)) or np.any(P < lo) or np.any(P > hi)]
    if away:
        for k, name in enumerate(axes):
            getattr(ax, f"set_{name}lim")(lo[k], hi[k])
        if ax.get_aspect() != "auto":
            ax.set_adjustable("box")  # equal aspect with both limits fixed: the box gives way, not the limits
    return away


def _left_view(labels):
    """The title's note naming the runs that leave a zoomed view ("" when none does)."""
    if not labels:
        return ""
    return f"\n(zoomed on the reference; {', '.join(labels)} leave{'s' if len(labels) == 1 else ''} the view)"


def plot_comparison(results, *, reference=None, title: str = ""):
    """Several runs of one reference side by side (one per controller, say): the load's path
    from above (x-y) and its altitude against time, each with the reference, and the load's
    tracking error on a log axis.

    A run that stopped before the others (a SimulationResult whose status is not
    ``completed``) is drawn up to where it stopped and marked there with a cross; its legend
    entry says when and why it stopped. Where a run goes far from the reference (beyond its
    extent padded by its span, at least 1 m), the top view and the altitude are zoomed
    on the reference and their titles say which runs leave the view (the error axis shows
    them whole). Errors below 1 nm (an exact start on the reference, say) are drawn at 1 nm.
    The legend sits below the axes.

    Parameters
    ----------
    results : mapping of str to SimulationResult or Run
        The runs by the label they get in the legend (at most 10: the colours C0-C9).
    reference : Reference, optional
        The runs' common reference; without it each run's reference is recovered from its
        outputs h (see :func:`as_run`).
    title : str
        The figure's title (the scenario, say).

    Returns
    -------
    matplotlib.figure.Figure
        Three axes (top view, altitude, error); in each, one line per run labelled as in
        ``results``, and the reference as a dashed black line labelled ``"reference"``.

    Raises
    ------
    InvalidInputError
        ``results`` is not a non-empty mapping of at most 10 runs, or a run has no reference.
    """
    if not hasattr(results, "items") or len(results) == 0 or len(results) > 10:
        raise InvalidInputError(f"results must be a mapping of 1 to 10 labels to runs (SimulationResult or Run); "
                                f"got {type(results).__name__}"
                                + (f" of {len(results)}" if hasattr(results, "__len__") else "")
                                + "; pass e.g. {'geometric': result, ...}")
    runs = {}
    for label, res in results.items():
        run = _run_of(res, reference)
        if run.reference is None:
            raise InvalidInputError(f"results[{label!r}] has no reference: pass reference= (or results with "
                                    f"outputs h)")
        runs[str(label)] = (run, _stopped(res))
    plt = _plt()
    from matplotlib.lines import Line2D

    fig = plt.figure(figsize=(15, 5.6), layout="constrained")
    gs = fig.add_gridspec(1, 3, width_ratios=(1.0, 1.2, 1.2))
    top, alt, err = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[0, 2])
    longest = max((r for r, _ in runs.values()), key=lambda r: r.t[-1] - r.t[0])
    ref = longest.reference
    top.plot(ref[:, 0], ref[:, 1], "--", color="k", lw=1.2, label="reference", zorder=5)
    alt.plot(longest.t, ref[:, 2], "--", color="k", lw=1.2, label="reference", zorder=5)
    any_stopped = False
    for j, (label, (run, stopped)) in enumerate(runs.items()):
        color, lw = f"C{j}", 2.4 - 0.2 * j  # the first lines wider: visible under those drawn over them
        name = label if stopped is None else (f"{label}: stopped at t = {run.t[-1]:.3g} s "
                                              f"({getattr(stopped, 'value', stopped)})")
        n = np.maximum(np.linalg.norm(run.error, axis=1), _ERROR_FLOOR)
        top.plot(run.x_L[:, 0], run.x_L[:, 1], color=color, lw=lw, label=name)
        alt.plot(run.t, run.x_L[:, 2], color=color, lw=lw, label=name)
        err.semilogy(run.t, n, color=color, lw=lw, label=name)
        if stopped is not None:
            any_stopped = True
            mark = dict(marker="X", ms=10, color=color, mec="k", mew=0.8, ls="none", zorder=6)
            top.plot(run.x_L[-1, 0], run.x_L[-1, 1], **mark)
            alt.plot(run.t[-1], run.x_L[-1, 2], **mark)
            err.plot(run.t[-1], n[-1], **mark)
    top.plot(*longest.reference[0, 0:2], "o", color="k", ms=5, ls="none", label="reference at t = 0")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_aspect("equal", adjustable="datalim")
    away = _zoom_on_reference(top, ref[:, 0:2], {label: run.x_L[:, 0:2] for label, (run, _) in runs.items()})
    top.set_title("load path from above" + _left_view(away), fontsize=9)
    alt.set_xlabel("t [s]")
    alt.set_ylabel("z [m]")
    away = _zoom_on_reference(alt, ref[:, 2:3], {label: run.x_L[:, 2:3] for label, (run, _) in runs.items()},
                              axes="y")
    alt.set_title("load altitude" + _left_view(away), fontsize=9)
    err.set_xlabel("t [s]")
    err.set_ylabel(r"$\|x_L - x_d\|$ [m]")
    floored = any(np.nanmin(np.linalg.norm(run.error, axis=1)) < _ERROR_FLOOR for run, _ in runs.values())
    err.set_title("load tracking error" + ("\n(values below 1 nm drawn at 1 nm)" if floored else ""), fontsize=9)
    for ax in (top, alt, err):
        ax.grid(alpha=0.3, which="both")
    extra = [Line2D([], [], marker="X", ms=9, color="0.6", mec="k", ls="none", label="where a run stopped")]
    _outside_legend(fig, (top, alt, err), ncol=3, extra=extra if any_stopped else ())
    fig.suptitle(title or "runs compared", fontsize=10)
    return fig


def write_plots(run, out_dir, *, reference=None, limits=None, force: bool = True) -> list:
    """Save every plot of the run as PNG in ``out_dir`` (:data:`PLOT_FILES`).

    Parameters
    ----------
    run : SimulationResult or Run
    out_dir : str or path
        Created if missing.
    reference : Reference, optional
    limits : ActuatorLimits, optional
    force : bool
        Overwrite PNGs that exist (default True; ``hierlin plot`` passes its --force).

    Returns
    -------
    list of Path
        The files written, in the order of :data:`PLOT_FILES` (tension.png only where the run
        has the tension).
    """
    run = _run_of(run, reference)
    out = Path(out_dir)
    makers = {"run.png": lambda: plot_run(run, limits=limits), "tracking_3d.png": lambda: plot_tracking_3d(run),
              "tracking.png": lambda: plot_tracking(run), "errors.png": lambda: plot_errors(run),
              "inputs.png": lambda: plot_inputs(run, limits), "monitors.png": lambda: plot_monitors(run),
              "tension.png": lambda: plot_tension(run)}
    names = [n for n in PLOT_FILES if not (n == "errors.png" and run.error is None)
             and not (n == "tension.png" and run.tension is None)]
    if not force:
        there = [n for n in names if (out / n).exists()]
        if there:
            raise HierlinError(f"{out / there[0]} exists; pass --force to overwrite the plots")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        save_figure_atomic(out / name, makers[name](), dpi=100)
        written.append(out / name)
    return written
