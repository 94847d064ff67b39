"""A MuJoCo cable that can go slack (optional extra ``hierlin[mujoco]``): the independent model
:func:`hierlin.sim.slack.simulate_slack` is checked against.

:mod:`hierlin.sim.mujoco` models the cable as a ball joint, exact while taut but never slack.
Here the drone and the load are two **free bodies** joined by a **spatial tendon** between sites
at their centres of mass, with a length limit ``range = [0, l]``: MuJoCo's limit constraint is
unilateral, so it pulls only when the distance reaches l (a slack cable pushes nothing) and is
*soft*: it acts like a critically damped spring-damper of time constant ``timeconst``
(``solreflimit = "timeconst 1"``), with the impedance ``solimplimit``. A snap is therefore
spread over a few ``timeconst`` instead of being an impulse, the cable stretches by about
``w * timeconst`` during it (w the separation speed) and sags by about ``a * timeconst^2``
under an acceleration a while taut; the momentum it exchanges is the rigid impulse's, since the
constraint force acts equally and oppositely along the cable. This is the tolerance the
comparison allows (docs/slack.md).

States are the free states of :class:`~hierlin.quadload.slack.SlackCableQuadLoad`,
``y = [q, Omega_B, x_B, v_B, x_L, v_L]``.
"""

from __future__ import annotations

import numpy as np

from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.slack import FREE_OMEGA_B, FREE_QUAT, FREE_V_B, FREE_V_L, FREE_X_B, FREE_X_L
from hierlin.sim.mujoco import QPOS_Q, QPOS_X_B, QVEL_OMEGA_B, QVEL_V_B

__all__ = ["tendon_mjcf", "MujocoTendonPlant"]

#: The load's free joint, after the drone's (:data:`hierlin.sim.mujoco.QPOS_X_B` ...): its
#: position in qpos and its velocity in qvel (its orientation and spin are not used).
QPOS_X_L = slice(QPOS_Q.stop, QPOS_Q.stop + 3)
QVEL_V_L = slice(QVEL_OMEGA_B.stop, QVEL_OMEGA_B.stop + 3)


def tendon_mjcf(params: QuadLoadParams, timestep: float = 1e-4, timeconst: float = 2e-3,
                solimp: tuple = (0.95, 0.99, 0.001)) -> str:
    """The MJCF text: drone and load as free bodies, the cable a length-limited spatial tendon.

    Parameters
    ----------
    params : QuadLoadParams
    timestep : float
        MuJoCo's step in s (RK4).
    timeconst : float
        The limit constraint's time constant in s (solreflimit, damping ratio 1); MuJoCo
        needs at least 2 timesteps.
    solimp : tuple of 3 floats
        The limit's impedance (d0, d_width, width).
    """
    J = [[float(v) for v in row] for row in params.J_B]
    si = " ".join(repr(float(v)) for v in solimp)
    return f"""
<mujoco model="hierlin-quad-load-tendon">
  <compiler angle="radian"/>
  <option timestep="{timestep!r}" integrator="RK4" gravity="0 0 {-params.g!r}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="drone" pos="0 0 {params.l!r}">
      <freejoint name="drone"/>
      <inertial pos="0 0 0" mass="{params.m_B!r}" fullinertia="{J[0][0]!r} {J[1][1]!r} {J[2][2]!r} {J[0][1]!r} {J[0][2]!r} {J[1][2]!r}"/>
      <site name="rotor" pos="0 0 0"/>
    </body>
    <body name="load" pos="0 0 0">
      <freejoint name="load"/>
      <inertial pos="0 0 0" mass="{params.m_L!r}" diaginertia="1e-9 1e-9 1e-9"/>
      <site name="hook" pos="0 0 0"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="cable" limited="true" range="0 {params.l!r}" solreflimit="{timeconst!r} 1" solimplimit="{si}">
      <site site="rotor"/>
      <site site="hook"/>
    </spatial>
  </tendon>
  <actuator>
    <motor name="f" site="rotor" gear="0 0 1 0 0 0" ctrllimited="false"/>
    <motor name="M1" site="rotor" gear="0 0 0 1 0 0" ctrllimited="false"/>
    <motor name="M2" site="rotor" gear="0 0 0 0 1 0" ctrllimited="false"/>
    <motor name="M3" site="rotor" gear="0 0 0 0 0 1" ctrllimited="false"/>
  </actuator>
</mujoco>
"""


class MujocoTendonPlant:
    """The vehicle with a tendon cable in MuJoCo (see the module docstring).

    Parameters
    ----------
    params : QuadLoadParams, optional
    timestep : float
        MuJoCo's step in s (RK4; default 0.1 ms).
    timeconst : float
        The cable's soft-constraint time constant in s (default 2 ms).
    """

    def __init__(self, params: QuadLoadParams | None = None, timestep: float = 1e-4, timeconst: float = 2e-3):
        try:
            import mujoco
        except ImportError as exc:  # pragma: no cover - the extra is installed in CI
            raise HierlinError("the MuJoCo tendon cable needs the optional extra: pip install 'hierlin[mujoco]'") \
                from exc
        for name, v in (("timestep", timestep), ("timeconst", timeconst)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be a positive number of s; got {name}={v!r}")
        if timeconst < 2 * timestep:
            raise InvalidInputError(f"timeconst must be at least 2 timesteps (MuJoCo clamps it there); got "
                                    f"timeconst={timeconst!r} with timestep={timestep!r}")
        self.mujoco = mujoco
        self.params = params or QuadLoadParams()
        self.timestep, self.timeconst = float(timestep), float(timeconst)
        self.model = mujoco.MjModel.from_xml_string(tendon_mjcf(self.params, timestep, timeconst))
        self.data = mujoco.MjData(self.model)

    def reset(self, y) -> None:
        """Put the bodies in the free state y = [q, Omega_B, x_B, v_B, x_L, v_L]."""
        y = np.asarray(y, dtype=float)
        if y.shape != (19,) or not np.all(np.isfinite(y)):
            raise InvalidInputError(f"y must be a finite free state of shape (19,); got shape {y.shape}")
        self.mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = np.concatenate([y[FREE_X_B], y[FREE_QUAT], y[FREE_X_L], [1.0, 0, 0, 0]])
        self.data.qvel[:] = np.concatenate([y[FREE_V_B], y[FREE_OMEGA_B], y[FREE_V_L], [0.0, 0, 0]])
        self.mujoco.mj_forward(self.model, self.data)

    def state(self) -> np.ndarray:
        """The free state now."""
        qp, qv = self.data.qpos, self.data.qvel
        q = qp[QPOS_Q] / np.linalg.norm(qp[QPOS_Q])
        return np.concatenate([q, qv[QVEL_OMEGA_B], qp[QPOS_X_B], qv[QVEL_V_B], qp[QPOS_X_L], qv[QVEL_V_L]])

    def step(self, u, n: int) -> None:
        """Hold u = [f, M1, M2, M3] for n steps."""
        self.data.ctrl[:] = u
        for _ in range(int(n)):
            self.mujoco.mj_step(self.model, self.data)
