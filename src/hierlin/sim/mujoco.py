"""A MuJoCo plant (optional extra ``hierlin[mujoco]``): the quadrotor as a free rigid body, the
load as a point mass on a massless rigid cable.

The cable is a **ball joint at the drone's centre of mass** carrying the load body at distance
l: a rigid, massless link that only transmits force along itself is exactly Sreenath's taut
cable (eqs. 1-7), and putting the pivot at the centre of mass means the drone's rotation does
not move the load, as in the model. (A tendon or a distance equality would also keep the
length, but only as a soft constraint; the joint keeps it exactly, at the price of not
representing a slack cable — the simulator stops at zero tension, like the ODE plant.) The load
has a tiny isotropic inertia (1e-9 kg m^2): its spin about the cable carries no energy and is
discarded in the conversion. Thrust acts along the body z axis and the moments about the body
axes, through a site at the centre of mass. MuJoCo's RK4 integrator is used.

Conversions: :meth:`MujocoPlant.to_mujoco` (19-dim state -> qpos, qvel) and
:meth:`MujocoPlant.from_mujoco` (-> 19-dim state), inverse of each other.

With rotors (a :class:`~hierlin.vehicles.rotorcraft.RotorQuadLoad` plant): in place of the
[f, M] motors, four ``general`` actuators on sites at the rotor positions of its
:class:`~hierlin.vehicles.rotors.RotorLayout`, each pushing along the body z axis with the yaw
torque -spin_i kappa t_i about it (the site's ``gear = (0, 0, 1, 0, 0, -spin_i kappa)``; the
roll and pitch moments are the thrusts' own, r_i x t_i e3), with MuJoCo's first-order actuator
dynamics ``dyntype="filter"``, ``dynprm = tau`` (act' = (ctrl - act) / tau, the force = act:
the rotor thrust is the actuator's activation, integrated by MuJoCo's RK4 with the bodies).
The control is the plant's :meth:`~hierlin.vehicles.rotorcraft.RotorQuadLoad.commanded_thrusts`
of the held u (allocation and per-rotor saturation), and the state is the 19 entries and the
four activations.
"""

from __future__ import annotations

import numpy as np

from hierlin.errors import HierlinError, InvalidInputError
from hierlin.sim.conditions import SampleAndHold
from hierlin.sim.measured import measured_controller
from hierlin.sim.sampled import held_measure, held_watch, run_held, total_forces
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import (CABLE, F_DRONE, F_LOAD, OMEGA, OMEGA_B, QUAT, V_L, X_L, quat_to_rot, rot_to_quat,
                                    validate_state)
from hierlin.control.protocols import declared_c_form

__all__ = ["MujocoPlant", "mjcf"]

#: MuJoCo's qpos and qvel here: the drone's free joint first, qpos = [x_B (3), q (4), ...] and
#: qvel = [v_B (3, world), Omega_B (3, body), ...], then the second joint (the cable's ball joint:
#: its quaternion relative to the drone, qpos[7:11], and its angular velocity, qvel[6:9]; the
#: load's free joint in :mod:`hierlin.sim.mujoco_tendon`).
QPOS_X_B, QPOS_Q = slice(0, 3), slice(3, 7)
QVEL_V_B, QVEL_OMEGA_B = slice(0, 3), slice(3, 6)
QPOS_BALL = slice(QPOS_Q.stop, QPOS_Q.stop + 4)
QVEL_BALL = slice(QVEL_OMEGA_B.stop, QVEL_OMEGA_B.stop + 3)
#: The force in a body's row (force, torque) of MuJoCo's ``xfrc_applied``.
XFRC_FORCE = slice(0, 3)


def _actuators(rotors) -> tuple[str, str]:
    """(sites, actuators) of the MJCF: the [f, M] motors at the centre of mass, or the rotors
    of a RotorQuadLoad (see the module docstring)."""
    if rotors is None:
        sites = '<site name="rotor" pos="0 0 0"/>'
        acts = "\n".join(f'    <motor name="{n}" site="rotor" gear="{g}" ctrllimited="false"/>' for n, g in
                         (("f", "0 0 1 0 0 0"), ("M1", "0 0 0 1 0 0"), ("M2", "0 0 0 0 1 0"), ("M3", "0 0 0 0 0 1")))
        return sites, acts
    lay = rotors.layout
    sites = "\n      ".join(f'<site name="rotor{i}" pos="{r[0]!r} {r[1]!r} 0"/>'
                            for i, r in enumerate(lay.positions.tolist()))
    acts = "\n".join(f'    <general name="t{i + 1}" site="rotor{i}" gear="0 0 1 0 0 {-s * lay.kappa!r}" '
                     f'dyntype="filter" dynprm="{rotors.tau!r}" gaintype="fixed" gainprm="1" biastype="none" '
                     f'ctrllimited="false"/>' for i, s in enumerate(lay.spins))
    return sites, acts


def mjcf(params: QuadLoadParams, timestep: float = 1e-3, rotors=None) -> str:
    """The MJCF text of the vehicle (with the rotors and motors of a RotorQuadLoad ``rotors``)."""
    J = [[float(v) for v in row] for row in params.J_B]
    sites, acts = _actuators(rotors)
    return f"""
<mujoco model="hierlin-quad-load">
  <compiler angle="radian"/>
  <option timestep="{timestep!r}" integrator="RK4" gravity="0 0 {-params.g!r}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="drone" pos="0 0 {params.l!r}">
      <freejoint name="drone"/>
      <inertial pos="0 0 0" mass="{params.m_B!r}" fullinertia="{J[0][0]!r} {J[1][1]!r} {J[2][2]!r} {J[0][1]!r} {J[0][2]!r} {J[1][2]!r}"/>
      {sites}
      <geom type="box" size="0.15 0.15 0.02" contype="0" conaffinity="0" mass="0"/>
      <body name="load" pos="0 0 {-params.l!r}">
        <joint name="cable" type="ball" pos="0 0 {params.l!r}" damping="0"/>
        <inertial pos="0 0 0" mass="{params.m_L!r}" diaginertia="1e-9 1e-9 1e-9"/>
        <geom type="sphere" size="0.05" contype="0" conaffinity="0" mass="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
{acts}
  </actuator>
</mujoco>
"""


def _rot_from_to(a, b):
    """A rotation matrix taking unit vector a to unit vector b (the shortest one)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: rotate by pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


class MujocoPlant:
    """The vehicle in MuJoCo.

    Parameters
    ----------
    params : QuadLoadParams, optional
    timestep : float
        MuJoCo's step in s (RK4; default 1 ms).
    rotors : RotorQuadLoad, optional
        Fly its rotors and motors (module docstring): the state then has its 23 entries, the
        input is the commanded u that the plant allocates and saturates.
    """

    def __init__(self, params: QuadLoadParams | None = None, timestep: float = 1e-3, rotors=None):
        try:
            import mujoco
        except ImportError as exc:  # pragma: no cover - the extra is installed in CI
            raise HierlinError("the MuJoCo plant needs the optional extra: pip install 'hierlin[mujoco]'") from exc
        self.mujoco = mujoco
        self.params = params or QuadLoadParams()
        if not (np.isfinite(timestep) and timestep > 0):
            raise InvalidInputError(f"timestep must be a positive number of s; got {timestep!r}")
        if rotors is not None and getattr(declared_c_form(rotors), "rotors", None) is not rotors:
            raise InvalidInputError(f"rotors must be a RotorQuadLoad (a plant whose c_form() has these rotors) or "
                                    f"None; got {rotors!r}")
        if rotors is not None and timestep > rotors.max_substep:
            raise InvalidInputError(f"timestep = {timestep:g} s is longer than the motors' stable RK4 step "
                                    f"{rotors.max_substep:g} s (2.5 tau): pass timestep={rotors.max_substep:g} or less")
        self.rotors = rotors
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.params, timestep, rotors))
        self.data = mujoco.MjData(self.model)
        self._F_prev = None
        self._drone_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "drone")
        self._load_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "load")

    # ------------------------------------------------------------------ conversions
    def to_mujoco(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of a 19-dim state: drone free joint [x_B, q], [v_B (world), Omega_B
        (body)], and the cable ball joint (quaternion relative to the drone, angular velocity
        relative to the drone in the load frame, chosen without spin about the cable)."""
        x = validate_state(x)
        P = self.params
        q, W, xL, vL, p, w = x[QUAT], x[OMEGA_B], x[X_L], x[V_L], x[CABLE], x[OMEGA]
        R = np.array(quat_to_rot(*q))
        R_load = _rot_from_to(np.array([0, 0, -1.0]), p)       # world frame of the load body
        R_ball = R.T @ R_load
        q_ball = rot_to_quat(R_ball)
        pdot = np.cross(w, p)
        w_rel_local = R_load.T @ (w - R @ W)
        qpos = np.concatenate([xL - P.l * p, q, q_ball])
        qvel = np.concatenate([vL - P.l * pdot, W, w_rel_local])
        return qpos, qvel

    def from_mujoco(self, qpos, qvel) -> np.ndarray:
        """The 19-dim state of (qpos, qvel); the load's spin about the cable is discarded."""
        P = self.params
        xB = qpos[QPOS_X_B]
        q, q_ball = qpos[QPOS_Q] / np.linalg.norm(qpos[QPOS_Q]), qpos[QPOS_BALL] / np.linalg.norm(qpos[QPOS_BALL])
        vB, W, w_rel_local = qvel[QVEL_V_B], qvel[QVEL_OMEGA_B], qvel[QVEL_BALL]
        R = np.array(quat_to_rot(*q))
        R_load = R @ np.array(quat_to_rot(*q_ball))
        p = R_load @ np.array([0, 0, -1.0])
        w_abs = R @ W + R_load @ w_rel_local
        w = w_abs - (w_abs @ p) * p
        pdot = np.cross(w, p)
        x = np.concatenate([q, W, xB + P.l * p, vB + P.l * pdot, p, w])
        return x

    # ------------------------------------------------------------------ running
    def reset(self, x) -> None:
        """Set the state: 19 entries, and the four rotor thrusts (the activations) with rotors."""
        x = np.asarray(x, dtype=float)
        if self.rotors is not None:
            x = self.rotors.validate_state(x)
        qpos, qvel = self.to_mujoco(x[:19])
        self.mujoco.mj_resetData(self.model, self.data)
        self._F_prev = None
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        if self.rotors is not None:
            self.data.act[:] = x[19:23]
        self.mujoco.mj_forward(self.model, self.data)

    def state(self) -> np.ndarray:
        """The state (19 entries, then the four rotor thrusts with rotors)."""
        x = self.from_mujoco(self.data.qpos.copy(), self.data.qvel.copy())
        return x if self.rotors is None else np.concatenate([x, self.data.act])

    def step(self, u, n: int, forces=None, t: float = 0.0) -> bool:
        """Hold u for n MuJoCo steps; False when MuJoCo diverged (non-finite state or a
        simulation warning), which MuJoCo would otherwise hide by resetting its data. With rotors
        u is the commanded [f, M]: the actuators get the plant's rotor commands. ``forces(t, x)
        -> (F_L, F_B)`` (world frame, N; a disturbance, drag and wind): applied at the bodies'
        centres of mass, evaluated at the start of each MuJoCo step from ``t`` and held over it
        at its midpoint value extrapolated from the step before (MuJoCo's RK4 takes
        xfrc_applied as constant within a step)."""
        self.data.ctrl[:] = u if self.rotors is None else self.rotors.commanded_thrusts(u)
        warn_before = int(self.data.warning[self.mujoco.mjtWarning.mjWARN_BADQACC].number)
        h = self.model.opt.timestep
        for j in range(n):
            if forces is not None:
                F = np.concatenate(forces(t + j * h, self.state()[:19]))
                # held over the step at its midpoint value, extrapolated from the last step's
                # (second order: a value held from the step's start lags a drag by h/2, a bias
                # of 5 cm over 5 s of the saddle at 1 ms)
                F_mid = F if self._F_prev is None else 1.5 * F - 0.5 * self._F_prev
                self._F_prev = F
                self.data.xfrc_applied[self._load_id, XFRC_FORCE] = F_mid[F_LOAD]
                self.data.xfrc_applied[self._drone_id, XFRC_FORCE] = F_mid[F_DRONE]
            self.mujoco.mj_step(self.model, self.data)
        bad = int(self.data.warning[self.mujoco.mjtWarning.mjWARN_BADQACC].number) > warn_before
        return not bad and bool(np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel)))


def run_mujoco(plant, controller, x0, t_end, *, control_rate, timestep, norm_tol, singular_margin,
               progress=False, sampling=None):
    """Sample-and-hold flight in MuJoCo; statuses from the shared
    :class:`~hierlin.sim.events.Watch` at every control instant (the ODE ``plant`` declares
    the monitors and constraints; MuJoCo integrates). ``sampling``: the
    :class:`~hierlin.sim.conditions.SampleAndHold` conditions — the delay and the seeded noise
    measured as the Python hold measures them, the limits, the disturbance, drag and wind as
    forces at the bodies (:meth:`MujocoPlant.step`).

    Returns
    -------
    (T, X, U_applied, status, message, t_stop, n_steps, n_rhs, mujoco_version)
    """
    if control_rate is None or not (np.isfinite(control_rate) and control_rate > 0):
        raise InvalidInputError(f"plant='mujoco' needs control_rate in Hz; got {control_rate!r}")
    form = declared_c_form(plant)
    if form is None:
        raise InvalidInputError(f"plant='mujoco' flies the quad-load's physics (a plant that declares it: c_form(), "
                                f"as QuadLoad and RotorQuadLoad do); got a {type(plant).__name__}")
    mj = MujocoPlant(form.params, timestep, rotors=form.rotors)
    dt = 1.0 / control_rate
    n = max(1, int(round(dt / timestep)))
    if abs(n * timestep - dt) > 1e-9 * dt:
        raise InvalidInputError(f"the control period {dt:g} s must be a multiple of timestep {timestep:g} s")
    n_end = t_end / timestep
    if abs(n_end - round(n_end)) > 1e-9 * max(1.0, n_end):
        raise InvalidInputError(f"plant='mujoco' steps by timestep = {timestep:g} s: t_end = {t_end:g} s must be a "
                                "multiple of it (MuJoCo cannot take a shorter last step)")
    mj.reset(x0)
    sampling = SampleAndHold(control_rate) if sampling is None else sampling
    controller = measured_controller(plant, controller)
    measure = held_measure(plant, sampling)
    watch = held_watch(plant, controller, sampling, singular_margin=singular_margin, norm_tol=norm_tol)
    dist, aero = sampling.disturbance, sampling.aero
    forces = None
    if dist is not None or aero is not None:
        forces = lambda t, x: total_forces(dist, aero, plant, t, x)  # noqa: E731

    def advance(t, x, u, t_next):
        # MuJoCo steps of one size; the last period, cut at t_end, has fewer of them
        n_k = n if t_next - t >= dt - 1e-12 else max(1, int(round((t_next - t) / timestep)))
        t_next = t + n_k * timestep  # t_end is a multiple of the timestep: this is t_next
        ok = mj.step(u, n_k, forces, t)
        return mj.state(), min(t_next, t_end), ok, n_k

    T, X, U, status, message, t_stop, n_steps, n_rhs = run_held(
        plant, controller, mj.state(), t_end, dt, advance, watch, measure=measure, limits=sampling.limits,
        progress=progress, diverged="MuJoCo diverged", completed=" in MuJoCo")
    return T, X, U, status, message, t_stop, n_steps, n_rhs, mj.mujoco.__version__
