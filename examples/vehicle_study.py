"""The numbers of docs/vehicle.md: the saddle flown with rotors and motors, and in Dryden wind.

    python examples/vehicle_study.py rotors
    python examples/vehicle_study.py wind --severity light --flights 25 --first-seed 0 --csv light_0.csv
    python examples/vehicle_study.py summarize light_*.csv moderate_*.csv

``rotors``: the T = 7 saddle from its reference state at 100 Hz, robust law
(``hl.robust_controller(model, hl.Saddle(7.0), 100.0)``), on RotorQuadLoad with 20 ms motor lag
and rotor limits at 1.5 x (and 2 x) hover thrust, with the certificate's verdict; the periods
the certificate finds flyable within 1.5 x hover.

``wind``: seeded flights (seed = 0 .. flights - 1) of the T = 7 saddle from its reference
state at 100 Hz in Dryden turbulence (MIL-F-8785C low altitude, h = 10 ft, V = 3 m/s) with the
default drag (hl.Aerodynamics()), for the robust law and the geometric controller; per flight
the largest and the RMS load position error (``--csv``: one row per flight), summarized over
the flights (``summarize``: over several such files, for runs split by seeds).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

import hierlin as hl
from hierlin.vehicles.rotors import rotor_thrusts
from hierlin.quadload.flatness import flat_reference, reference_state


def _errors(res):
    e = res.tracking_error()
    return float(e.max()), float(np.sqrt(np.mean(e ** 2)))


def rotors(t_end: float = 7.0, observer_bandwidth: float | None = None) -> list[str]:
    model = hl.QuadLoad()
    layout = hl.RotorLayout()
    lines = ["| saddle T [s] | rotor thrust along the reference [N] | motor lag tau | rotor limits | rotors start at "
             "| certificate | status | t_final [s] | max error [m] | RMS error [m] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for T, tau, ratio, start in ((7.0, 0.02, None, "reference"), (7.0, 0.02, 1.5, "reference"),
                                 (7.0, 0.02, 2.0, "reference"), (7.0, 0.02, None, "hover"),
                                 (8.0, 0.02, 1.5, "reference"), (8.5, 0.02, 1.5, "reference")):
        ref = hl.Saddle(T)
        x0 = reference_state(ref, 0.0)
        u_ref = flat_reference(ref, 0.0).u[0]  # the rotors start at the reference's thrusts
        demand = rotor_thrusts(flat_reference(ref, np.linspace(0.0, T, 2001)).u, layout)
        limits = None if ratio is None else hl.RotorLimits.from_hover(ratio=ratio)
        plant = hl.RotorQuadLoad(model, layout, limits, tau=tau)
        ctrl = hl.robust_controller(model, ref, 100.0, observer_bandwidth=observer_bandwidth)
        x0r = plant.extend_state(x0, u_ref if start == "reference" else None)
        res = hl.fly(plant, ctrl, x0r, t_end, control_rate=100)
        if limits is None:
            verdict = "-"
        else:
            cert = hl.certify(ref, rotors=(layout, limits), search=False)
            v = cert.first_violation
            verdict = "FLYABLE" if cert.flyable else (f"NOT FLYABLE: {v[2]} ({v[3]:.5f} vs {v[4]:.5f} N) "
                                                       f"at t = {v[1]:.3f} s")
        mx, rms = _errors(res)
        limit_text = "none" if ratio is None else f"{ratio:g} x hover"
        lines.append(f"| {T:g} | {demand.min():.3f} to {demand.max():.3f} | {tau * 1e3:g} ms | {limit_text} | {start} "
                     f"thrust | {verdict} | {res.status.name} | {res.t_final:.2f} | {mx:.4f} | {rms:.4f} |")
    lim = hl.RotorLimits.from_hover(ratio=1.5)
    flyable = [T for T in np.arange(6.0, 12.01, 0.5)
               if hl.certify(hl.Saddle(float(T)), rotors=(layout, lim), search=False).flyable]
    lines.append("")
    lines.append(f"Saddle periods in 6, 6.5, ..., 12 s FLYABLE within 1.5 x hover rotor thrust: "
                 f"{', '.join(f'{T:g}' for T in flyable) or 'none'}")
    return lines


def wind_flights(severity: str, flights: int, t_end: float, first_seed: int = 0) -> pd.DataFrame:
    """One row per flight: severity, controller, seed, status, message, max and RMS error, wall s."""
    model, ref = hl.QuadLoad(), hl.Saddle(7.0)
    x0 = reference_state(ref, 0.0)
    rows = []
    builders = {"robust": lambda: hl.robust_controller(model, ref, 100.0),
                "robust + estimate": lambda: hl.robust_controller(model, ref, 100.0, observer_bandwidth=120.0),
                "geometric": lambda: hl.GeometricController(model, ref)}
    for name, build in builders.items():
        for seed in range(first_seed, first_seed + flights):
            t0 = time.perf_counter()
            ctrl = build()
            aero = hl.Aerodynamics(wind=hl.Wind(turbulence=hl.Dryden(severity=severity, seed=seed,
                                                                     duration=t_end + 1.0)))
            res = hl.fly(model, ctrl, x0, t_end, control_rate=100, aero=aero)
            mx, rms = _errors(res)
            rows.append({"severity": severity, "controller": name, "seed": seed, "status": res.status.name,
                         "message": res.message, "max_error_m": mx, "rms_error_m": rms,
                         "wall_s": time.perf_counter() - t0})
    return pd.DataFrame(rows)


def summary(df: pd.DataFrame) -> list[str]:
    """The table of docs/vehicle.md from per-flight rows (:func:`wind_flights`)."""
    lines = ["| Dryden | controller | flights | completed | mean RMS [m] | 95 % RMS [m] | mean max [m] "
             "| 95 % max [m] | worst max [m] | wall per flight [s] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for (sev, name), g in df.groupby(["severity", "controller"], sort=False):
        done = int((g["status"] == "COMPLETED").sum())
        lines.append(f"| {sev} | {name} | {len(g)} | {done}/{len(g)} | {g['rms_error_m'].mean():.4f} | "
                     f"{np.percentile(g['rms_error_m'], 95):.4f} | {g['max_error_m'].mean():.4f} | "
                     f"{np.percentile(g['max_error_m'], 95):.4f} | {g['max_error_m'].max():.4f} | "
                     f"{g['wall_s'].mean():.1f} |")
    failed = df[df["status"] != "COMPLETED"]
    lines += ["", "Failed flights: " + ("; ".join(f"{r.controller} {r.severity} seed {r.seed}: {r.message}"
                                                 for r in failed.itertuples()) or "none")]
    return lines


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def rotor_figure(t_end: float = 7.0):
    """The rotor thrusts of the T = 7 saddle within 1.5 x and 2 x hover limits (robust law at
    100 Hz, 20 ms motors, from the reference state), with the largest rotor thrust the
    reference asks for and t_max: a matplotlib Figure with two axes."""
    plt = _pyplot()
    model, ref = hl.QuadLoad(), hl.Saddle(7.0)
    x0 = reference_state(ref, 0.0)
    u_ref = flat_reference(ref, 0.0).u[0]
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, ratio in zip(axes, (1.5, 2.0)):
        plant = hl.RotorQuadLoad(model, limits=hl.RotorLimits.from_hover(ratio=ratio), tau=0.02)
        res = hl.fly(plant, hl.robust_controller(model, ref, 100.0), plant.extend_state(x0, u_ref), t_end,
                          control_rate=100)
        for i in range(4):
            ax.plot(res.t, res.x[:, 19 + i], label=f"rotor {i + 1}")
        demand = rotor_thrusts(flat_reference(ref, res.t).u, plant.layout)
        ax.plot(res.t, demand.max(axis=1), "k:", label="reference, largest rotor")
        ax.axhline(plant.limits.t_max, color="r", ls="--", label="t_max")
        ax.set_ylabel("thrust [N]")
        ax.set_title(f"rotor limits {ratio:g} x hover: {res.status.name} at t = {res.t_final:.2f} s")
        ax.legend(fontsize=7, ncol=3, loc="lower left")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def dryden_figure(duration: float = 4000.0):
    """Welch spectra of a seeded light Dryden record (h = 10 ft, V = 3 m/s, sampled every 20 ms)
    against the MIL-F-8785C spectra: a matplotlib Figure, six lines."""
    from scipy.signal import welch

    from hierlin.vehicles.wind import dryden_psd
    plt = _pyplot()
    d = hl.Dryden(severity="light", seed=0, duration=duration, dt=0.02)
    P = d.parameters()
    _, U = d.series()
    f, S = welch(U, fs=1 / d.dt, nperseg=min(2 ** 13, len(U)), axis=0)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    comps = (("u", P["sigma_u"], P["L_u"], True), ("v", P["sigma_v"], P["L_v"], False),
             ("w", P["sigma_w"], P["L_w"], False))
    for j, (name, sig, L, lon) in enumerate(comps):
        line, = ax.loglog(f[1:], S[1:, j], lw=0.8, alpha=0.7, label=f"{name}: generated (Welch)")
        ax.loglog(f[1:], dryden_psd(2 * np.pi * f[1:], sig, L, P["V"], lon) * 2 * np.pi, color=line.get_color(),
                  lw=2, ls="--", label=f"{name}: MIL-F-8785C")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [(m/s)^2 / Hz]")
    ax.set_title("Dryden light, h = 10 ft, V = 3 m/s, seed 0 (sampled at 50 Hz)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def figures(out: Path) -> list[Path]:
    """Write :func:`rotor_figure` and :func:`dryden_figure` as PNGs into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in (("rotor_thrusts_saddle7.png", rotor_figure()), ("dryden_psd.png", dryden_figure())):
        fig.savefig(out / name, dpi=100)
        _pyplot().close(fig)
        paths.append(out / name)
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("rotors")
    r.add_argument("--t-end", type=float, default=7.0)
    r.add_argument("--observer-bandwidth", type=float, default=None, metavar="RAD_S",
                   help="fly the robust law with the disturbance estimate at this bandwidth (default: none)")
    w = sub.add_parser("wind")
    w.add_argument("--severity", choices=("light", "moderate", "severe"), default="light")
    w.add_argument("--flights", type=int, default=20)
    w.add_argument("--first-seed", type=int, default=0)
    w.add_argument("--t-end", type=float, default=7.0)
    w.add_argument("--csv", help="also write the per-flight rows here")
    fg = sub.add_parser("figures")
    fg.add_argument("--out", type=Path, required=True)
    m = sub.add_parser("summarize")
    m.add_argument("csv", nargs="+", help="per-flight CSV files of 'wind --csv'")
    a = ap.parse_args(argv)
    if a.what == "rotors":
        lines = rotors(a.t_end, a.observer_bandwidth)
    elif a.what == "wind":
        df = wind_flights(a.severity, a.flights, a.t_end, a.first_seed)
        if a.csv:
            df.to_csv(a.csv, index=False)
        lines = summary(df)
    elif a.what == "figures":
        lines = [str(p) for p in figures(a.out)]
    else:
        lines = summary(pd.concat([pd.read_csv(p) for p in a.csv], ignore_index=True))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
