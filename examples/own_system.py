"""A user's own system, end to end: a planar quadrotor with a thrust extension, from its
equations to a compiled, simulated and C-exported controller (walk-through: docs/own-system.md).

Run headless (prints the numbers quoted in the doc; the C files go to DIR, default a temporary
folder that is removed afterwards)::

    python examples/own_system.py [--out DIR]

State x in R^8 (SI units), in this order::

    x[0] x      horizontal position          [m]
    x[1] z      height (z up)                [m]
    x[2] theta  pitch; theta > 0 tilts the thrust towards -x   [rad]
    x[3] vx     horizontal velocity          [m/s]
    x[4] vz     vertical velocity            [m/s]
    x[5] omega  pitch rate                   [rad/s]
    x[6] f      thrust                       [N]     (dynamic extension)
    x[7] fdot   thrust rate                  [N/s]   (dynamic extension)

Input u = (fddot [N/s^2], M [N m]). Dynamics: x'' = -f sin(theta) / m,
z'' = f cos(theta) / m - g, theta'' = M / J, f'' = fddot. Outputs h1 = x - x_d, h2 = z - z_d
(columns x_d, z_d of the reference): one layer, relative degree 4 each, dimension 8.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import symengine as se

import hierlin as hl
from hierlin.codegen.c_kernel import export_c99

STATE_NAMES = ("x", "z", "theta", "vx", "vz", "omega", "f", "fdot")
INPUT_NAMES = ("fddot", "M")


@dataclass(frozen=True)
class PlanarParams:
    """Physical parameters of the planar quadrotor.

    Parameters
    ----------
    m : float
        Mass in kg.
    J : float
        Pitch moment of inertia in kg m^2.
    g : float
        Gravitational acceleration in m/s^2.
    """

    m: float = 0.5
    J: float = 0.01
    g: float = 9.81


# --- the model: drift f0(x) and input fields g_i(x), written once with plain arithmetic
def planar_fields(s, m, J, g):
    """(f0, [g_fddot, g_M]) of the planar quadrotor for the states s (in STATE_NAMES order);
    m, J, g may be numbers or SymEngine symbols."""
    x, z, theta, vx, vz, omega, f, fdot = s
    drift = [vx, vz, omega, -f * se.sin(theta) / m, f * se.cos(theta) / m - g, 0, fdot, 0]
    g_fddot = [0, 0, 0, 0, 0, 0, 0, 1]
    g_M = [0, 0, 0, 0, 0, 1 / J, 0, 0]
    return drift, [g_fddot, g_M]


def planar_system(params: PlanarParams = PlanarParams()) -> hl.ControlAffineSystem:
    """The planar quadrotor as a ControlAffineSystem (no constraints: its state is all of R^8)."""
    return hl.ControlAffineSystem.from_fields(
        "planar quadrotor", STATE_NAMES, INPUT_NAMES,
        lambda s: planar_fields(s, params.m, params.J, params.g))


# --- the hierarchy: one layer, both position errors, both inputs
def position_layer(system: hl.ControlAffineSystem) -> hl.Layer:
    """h1 = x - x_d, h2 = z - z_d, linearized with (fddot, M)."""
    x, z = system.states[0], system.states[1]
    return hl.Layer((x - hl.signal("x_d"), z - hl.signal("z_d")), ("fddot", "M"),
                    name="position", output_names=("h1", "h2"))


# --- gains, reference, initial state
W0 = 3.0  # rad/s: 4th-order Butterworth poles of radius W0 for each chain
POLES = tuple(W0 * np.exp(1j * np.pi * (2 * k + 3) / 8) for k in (1, 2, 3, 4))
GAINS = (hl.Poles(POLES), hl.Poles(POLES))
REFERENCE = hl.Step(start=(0.0, 0.0, 0.0), end=(2.0, 0.0, 1.0), t0=0.5, duration=3.0)
X0 = (0.3, -0.2, 0.1, 0.5, -0.3, 0.2, 6.0, 1.0)  # off the reference: h(0) = (0.3, -0.2) m
T_END = 8.0  # s


def controller(lin: hl.Linearization, backend: str) -> hl.LinearizingController:
    """The linearizing controller of ``lin`` tracking REFERENCE with GAINS."""
    return hl.LinearizingController(lin, REFERENCE, GAINS, backend=backend)


# --- the exported C, compiled and called from a small main()
C_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror")
C_MAIN = r"""#include <stdio.h>
#include "planar.h"
int main(void)
{
    const double x[8] = {%(x)s};
    double u[2], diag[1];
    int rc = planar_control(%(t)s, x, u, diag);
    printf("%%d %%.17g %%.17g %%.17g\n", rc, u[0], u[1], diag[0]);
    return 0;
}
"""


def run_exported_c(folder: Path, t: float, x) -> tuple:
    """Compile planar.c (``-c`` with C_FLAGS), link it with a main() evaluating (t, x) and
    run it: (return code of planar_control, u (2,), diag (1,))."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler (gcc or cc) on PATH")
    folder = Path(folder)
    subprocess.run([cc, *C_FLAGS, "-c", "planar.c", "-o", "planar.o"], cwd=folder, check=True)
    (folder / "main.c").write_text(C_MAIN % {"t": repr(float(t)),
                                             "x": ", ".join(repr(float(v)) for v in x)})
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "main.c", "planar.o",
                    "-o", "planar_main", "-lm"], cwd=folder, check=True)
    out = subprocess.run([str(folder / "planar_main")], capture_output=True, text=True, check=True)
    rc, *vals = out.stdout.split()
    return int(rc), np.array([float(v) for v in vals[:2]]), np.array([float(vals[2])])


def final_error(res) -> float:
    """‖(h1, h2)‖ at the last sample, m."""
    return float(np.linalg.norm(res.h[-1]))


def main(argv=None) -> dict:
    """Build, fly and export the controller; print and return the numbers."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="folder for the exported C (default: a temporary folder)")
    args = ap.parse_args(argv)
    numbers = {}

    # 1. the system and its linearization
    system = planar_system()
    lin = hl.linearize(system, [position_layer(system)])
    layer = lin.layers[0]
    print(f"relative degrees {lin.relative_degrees}, dimension {lin.dimension} of "
          f"{len(system.states)} states")
    print(f"beta = {layer.beta}")
    print(f"det beta = {se.expand(se.DenseMatrix(layer.beta).det())}")
    numbers["dimension"] = lin.dimension

    # 2. controllers on both backends, flown by the SciPy loop
    x0 = np.array(X0)
    ctrls = {backend: controller(lin, backend) for backend in ("python", "compiled")}
    runs = {}
    for backend, ctrl in ctrls.items():
        t1 = time.perf_counter()
        res = hl.simulate(system, ctrl, x0, T_END)
        wall = time.perf_counter() - t1
        runs[backend] = res
        numbers[f"scipy_{backend}"] = (res.max_deviation.max(), final_error(res), wall)
        print(f"SciPy loop, {backend:8s} backend: {res.status.name}, max |h - L| = "
              f"{res.max_deviation.max():.2e} m, |h(t_end)| = {final_error(res):.2e} m, "
              f"{res.n_steps} steps, {wall:.2f} s")

    # 3. the compiled loop (the whole closed loop in C)
    t1 = time.perf_counter()
    fast = hl.simulate(system, ctrls["compiled"], x0, T_END, integrator="compiled")
    wall = time.perf_counter() - t1
    gap = float(np.max(np.abs(fast.x_final - runs["compiled"].x_final)))
    numbers["compiled_loop"] = (fast.max_deviation.max(), gap, wall)
    print(f"compiled loop: {fast.status.name}, max |h - L| = {fast.max_deviation.max():.2e} m, "
          f"max |x_final - x_final(SciPy)| = {gap:.2e}, {fast.n_steps} steps, {wall:.2f} s")

    # 4. sample-and-hold at 200 Hz
    t1 = time.perf_counter()
    held = hl.fly(system, ctrls["compiled"], x0, T_END, control_rate=200)
    wall = time.perf_counter() - t1
    numbers["sampled_200hz"] = (held.max_deviation.max(), final_error(held), wall)
    print(f"sample-and-hold 200 Hz: {held.status.name} at t = {held.t_final:g} s, max |h - L| = "
          f"{held.max_deviation.max():.2e} m, |h(t_end)| = {final_error(held):.2e} m, {wall:.2f} s")

    # 5. a singular start: zero thrust makes det beta = f / (m^2 J) vanish
    x_s = x0.copy()
    x_s[6] = 0.0
    for loop, options in (("SciPy loop", {}), ("sample-and-hold", {"control_rate": 200})):
        sing = hl.fly(system, ctrls["compiled"], x_s, T_END, **options)
        numbers[f"singular {loop}"] = (sing.status.name, sing.t_final)
        print(f"f = 0 at t = 0, {loop}: {sing.status.name} at t = {sing.t_final:g} s")

    # 6. C99 export, compiled and compared with the controller
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.out) if args.out else Path(tmp)
        export_c99(ctrls["compiled"], folder, name="planar")
        t_c, x_c = 1.7, runs["compiled"].x[170]  # mid-move, on the flown trajectory
        rc, u_c, diag = run_exported_c(folder, t_c, x_c)
    u_py = ctrls["python"](t_c, x_c)
    rel = float(np.max(np.abs(u_c - u_py)) / np.max(np.abs(u_py)))
    numbers["c99"] = (rc, rel)
    print(f"C99 export: rc = {rc}, u = {u_c.tolist()}, det beta = {diag[0]:.6g}, "
          f"max |u_C - u| / max |u| = {rel:.1e}")
    return numbers


if __name__ == "__main__":
    main()
