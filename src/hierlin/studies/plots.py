"""The paper's figures (§4), drawn with matplotlib (Agg backend, files only).

Every function takes plain arrays and returns a matplotlib Figure; :mod:`hierlin.studies.reproduce`
saves them. Quantities are named as in the paper.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fig2_load_position", "fig3_monitors", "fig4_period_sweep", "fig5_trajectories_3d",
           "fig6_state_period", "fig7_outputs"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def fig2_load_position(t, x_L, x_ref, period):
    """Analytic load position x_L(t) with the reference (Fig. 2)."""
    plt = _plt()
    fig = plt.figure(figsize=(12, 4.8))
    labels = ("$x_{Lx}$", "$x_{Ly}$", "$x_{Lz}$")
    for i in range(3):
        ax = fig.add_subplot(3, 2, 2 * i + 1)
        ax.plot(t, x_L[:, i], label=f"{labels[i]} analytic")
        ax.plot(t, x_ref[:, i], "--", label="reference")
        ax.set_ylabel(f"{labels[i]} [m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        if i == 2:
            ax.set_xlabel("t [s]")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    ax.plot(*x_L.T, label="load, analytic solution")
    ax.plot(*x_ref.T, "--", label="load reference")
    ax.scatter(*x_L[0], color="k", s=15, label="x_L(0), eq. (18)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8)
    fig.suptitle(f"Fig. 2: load position from the analytic closed-loop solution, T = {period:g} s")
    fig.tight_layout()
    return fig


def fig3_monitors(t, beta1, det_beta2, t_sim=None, beta1_sim=None, det_sim=None, period=7.0):
    """beta1 and det(beta2) along the analytic solution (Fig. 3), the simulation overlaid."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    axes[0].plot(t, beta1, label="analytic solution")
    axes[1].plot(t, det_beta2, label="analytic solution")
    if t_sim is not None:
        step = max(1, len(t_sim) // 60)
        axes[0].plot(t_sim[::step], beta1_sim[::step], "o", ms=3, mfc="none", label="simulation")
        axes[1].plot(t_sim[::step], det_sim[::step], "o", ms=3, mfc="none", label="simulation")
    axes[0].set_ylabel(r"$\beta_1 = \mathcal{L}_{g_{01}}\dot h_1$ [1/kg]")
    axes[1].set_ylabel(r"$\det\beta_2$")
    axes[1].set_yscale("log")
    for ax, name in zip(axes, ("(a)", "(b)")):
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(name)
    fig.suptitle(f"Fig. 3: singularity monitors, T = {period:g} s (no zero crossing: regular)")
    fig.tight_layout()
    return fig


def fig4_period_sweep(curves, sweep, T_star, T_crit, crit_condition):
    """beta1 and det(beta2) over one cycle of the reference for several periods (Fig. 4), and
    the margins of the four conditions over the period grid."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.4))
    for T, s, b1, d2 in curves:
        axes[0].plot(s, b1, label=f"T = {T:g} s")
        axes[1].plot(s, d2, label=f"T = {T:g} s")
    axes[0].axhline(0, color="k", lw=0.8)
    axes[1].axhline(0, color="k", lw=0.8)
    axes[0].set_ylabel(r"$\beta_1$ [1/kg]")
    axes[1].set_ylabel(r"$\det\beta_2$ (symlog)")
    axes[1].set_yscale("symlog", linthresh=1e8)
    axes[1].set_yticks([-1e14, -1e12, -1e10, 0, 1e10, 1e12, 1e14])
    for ax, name in zip(axes[:2], ("(a) $\\beta_1$", "(b) $\\det\\beta_2$")):
        ax.set_xlabel("t / T")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(name)
    Ts = np.array([r["T"] for r in sweep])
    m = {k: np.array([r["margins"][k] for r in sweep]) for k in ("min_N1", "max_p3", "min_R33", "max_pRe3")}
    ax = axes[2]
    ax.plot(Ts, m["min_N1"] / 9.81, label=r"min $N_1/g$ ($\ddot x_{Lz}+g$)")
    ax.plot(Ts, -m["max_p3"], label=r"$-\max p_3$")
    ax.plot(Ts, m["min_R33"], label=r"min $R(3,3)$")
    ax.plot(Ts, -m["max_pRe3"], label=r"$-\max\,(p, Re_3)$")
    ax.axhline(0, color="k", lw=0.8)
    ax.axvline(T_star, color="gray", ls=":", label=f"free-fall bound T* = {T_star:.3f} s")
    ax.axvline(T_crit, color="r", ls="--", label=f"critical T = {T_crit:.3f} s ({crit_condition})")
    ax.set_xlabel("period T [s]")
    ax.set_ylabel("margin over one cycle (> 0: regular)")
    ax.set_title("(c) margins of the four conditions")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("Fig. 4: singularity check on the reference for several periods")
    fig.tight_layout()
    return fig


def fig5_trajectories_3d(trajs):
    """Load reference (solid) and drone positions (dashed) for several periods (Fig. 5)."""
    plt = _plt()
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    for k, (T, x_L, x_B) in enumerate(trajs):
        color = f"C{k}"
        ax.plot(*x_L.T, color=color, label=f"load reference, T = {T:g} s")
        ax.plot(*x_B.T, "--", color=color, label=f"drone, T = {T:g} s")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Fig. 5: load reference (solid) and drone trajectory (dashed)")
    fig.tight_layout()
    return fig


def fig6_state_period(t, x, period):
    """The state over one period after convergence, with ‖q‖, ‖p‖ and the rotation about p
    (Fig. 6)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 3, figsize=(14, 9), sharex=True)
    groups = (("q", slice(0, 4), ["$q_0$", "$q_1$", "$q_2$", "$q_3$"], "[-]"),
              (r"$\Omega$", slice(4, 7), [r"$\Omega_1$", r"$\Omega_2$", r"$\Omega_3$"], "[rad/s]"),
              ("$x_L$", slice(7, 10), ["x", "y", "z"], "[m]"),
              ("$v_L$", slice(10, 13), ["x", "y", "z"], "[m/s]"),
              ("$p$", slice(13, 16), ["$p_1$", "$p_2$", "$p_3$"], "[-]"),
              (r"$\omega$", slice(16, 19), [r"$\omega_1$", r"$\omega_2$", r"$\omega_3$"], "[rad/s]"))
    for ax, (name, sl, labels, unit) in zip(axes.flat[:6], groups):
        for k, lab in zip(range(sl.start, sl.stop), labels):
            ax.plot(t, x[:, k], label=lab)
        ax.set_ylabel(f"{name} {unit}")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    nq = np.linalg.norm(x[:, 0:4], axis=1) - 1
    npn = np.linalg.norm(x[:, 13:16], axis=1) - 1
    pw = np.sum(x[:, 13:16] * x[:, 16:19], axis=1)
    dt = np.diff(t)
    angle = np.concatenate([[0.0], np.cumsum(0.5 * (pw[1:] + pw[:-1]) * dt)])
    axes[2, 0].plot(t, nq)
    axes[2, 0].set_ylabel(r"$\|q\| - 1$")
    axes[2, 1].plot(t, npn)
    axes[2, 1].set_ylabel(r"$\|p\| - 1$")
    axes[2, 2].plot(t, pw, label=r"$(p, \omega)$ [rad/s]")
    axes[2, 2].plot(t, angle, "--", label=r"rotation about $p$, $\int (p,\omega)\,dt$ [rad]")
    axes[2, 2].legend(fontsize=7)
    for ax in axes[2]:
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    fig.suptitle(f"Fig. 6: one period of the state after convergence (T = {period:g} s, simulation)")
    fig.tight_layout()
    return fig


def fig7_outputs(t, h, L, dev):
    """h_i with the linear responses L_i and their deviation (Fig. 7)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 4, figsize=(16, 6), sharex=True)
    units = ("[m]", "[m]", "[m]", "[rad]")
    for i in range(4):
        axes[0, i].plot(t, h[:, i], label=f"$h_{i + 1}$ (simulation)")
        axes[0, i].plot(t, L[:, i], "--", label=f"$L_{i + 1}$ (linear response)")
        axes[0, i].set_ylabel(f"$h_{i + 1}$ {units[i]}")
        axes[0, i].legend(fontsize=8)
        axes[0, i].set_title(f"({'abcd'[i]})")
        axes[1, i].plot(t, dev[:, i], color="C3")
        axes[1, i].set_ylabel(f"$h_{i + 1} - L_{i + 1}$ {units[i]}")
        axes[1, i].set_xlabel("t [s]")
        axes[1, i].ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
        for ax in axes[:, i]:
            ax.grid(alpha=0.3)
    fig.suptitle("Fig. 7: virtual outputs and their deviation from the linear response")
    fig.tight_layout()
    return fig
