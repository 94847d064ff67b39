"""The quad-load with its rotors and motors: :class:`RotorQuadLoad`, a Plant whose state is the
quad-load's 19 entries followed by the four rotor thrusts (N), x in R^23.

Its input is the **commanded** u = [f, M1, M2, M3] of any hierlin controller. Inside: the
allocation t_cmd = A^-1 u (:func:`~hierlin.vehicles.rotors.allocation`), the per-rotor
saturation (:func:`~hierlin.vehicles.rotors.saturate`: yaw yields first, then roll/pitch, then
thrust), first-order motors t_i' = (t_cmd,i - t_i) / tau, and the *applied* wrench A t (from the
rotor states) in the quad-load's dynamics (eqs. 1-7).

Controllers see the quad-load state only: the plant's :meth:`RotorQuadLoad.controller_state`
(``x[..., :19]``) is what the loops hand them (``docs/contracts.md``, "measured state"), so
every shipped controller flies it unchanged.
"""

from __future__ import annotations

import numpy as np

from hierlin.errors import InvalidInputError
from hierlin.quadload.model import STATE_NAMES, PlantCForm, QuadLoad
from hierlin.vehicles.rotors import RotorLayout, RotorLimits, allocation, saturate

__all__ = ["RotorQuadLoad", "ROTOR_STATE_NAMES"]

ROTOR_STATE_NAMES = ("t1", "t2", "t3", "t4")


class RotorQuadLoad:
    """QuadLoad + rotor allocation, per-rotor limits and motor lag (see the module docstring).

    Parameters
    ----------
    model : QuadLoad, optional
        The rigid quad-load (default Table 2).
    layout : RotorLayout, optional
        Default ``RotorLayout()`` (X, arm 0.1 m, k_m / k_f = 0.016 m).
    limits : RotorLimits or None
        Per-rotor thrust limits (default ``RotorLimits()``: [0, 1.5 x hover]); None: no limits.
    tau : float
        Motor time constant in s (default 0.02). The sample-and-hold loop refuses a
        ``max_substep`` above :attr:`max_substep` = 2.5 tau.

    Examples
    --------
    >>> import hierlin as hl
    >>> plant = hl.RotorQuadLoad()
    >>> x0 = plant.extend_state(hl.paper_initial_state())
    >>> x0.shape
    (23,)
    """

    input_dim = 4
    state_dim = 23
    state_names = STATE_NAMES + ROTOR_STATE_NAMES
    input_names = QuadLoad.input_names

    def __init__(self, model: QuadLoad | None = None, layout: RotorLayout | None = None,
                 limits: RotorLimits | None = RotorLimits(), tau: float = 0.02):
        model = QuadLoad() if model is None else model
        if type(model) is not QuadLoad:
            raise InvalidInputError(f"model must be a QuadLoad; got {type(model).__name__}")
        layout = RotorLayout() if layout is None else layout
        if not isinstance(layout, RotorLayout):
            raise InvalidInputError(f"layout must be a RotorLayout; got {layout!r}")
        if limits is not None and not isinstance(limits, RotorLimits):
            raise InvalidInputError(f"limits must be a RotorLimits or None; got {limits!r}")
        if isinstance(tau, bool) or not isinstance(tau, (int, float, np.floating, np.integer)) \
                or not np.isfinite(tau) or tau <= 0:
            raise InvalidInputError(f"tau must be a positive motor time constant in s; got tau = {tau!r} "
                                    "(for a motor without lag pass a tau well below the control period, "
                                    "with max_substep below it)")
        self.model, self.layout, self.limits, self.tau = model, layout, limits, float(tau)
        self.params = model.params
        self._A, self._Ai = allocation(layout)
        self._cache = (None, None)

    @property
    def max_substep(self) -> float:
        """The largest RK4 substep (s) the sample-and-hold loop may take on this plant: 2.5 tau
        (RK4 is stable on the motors' pole -1/tau up to 2.785 tau); a longer ``max_substep`` is
        refused."""
        return 2.5 * self.tau

    @property
    def allocation(self) -> tuple:
        """(A, A^-1): u = A t from the rotor thrusts t and back
        (:func:`hierlin.vehicles.rotors.allocation` of :attr:`layout`; read-only arrays)."""
        A, Ai = self._A.view(), self._Ai.view()
        A.setflags(write=False)
        Ai.setflags(write=False)
        return A, Ai

    def __repr__(self):
        return f"RotorQuadLoad({self.layout!r}, {self.limits!r}, tau={self.tau:g})"

    # ------------------------------------------------------------------ rotors
    def commanded_thrusts(self, u) -> np.ndarray:
        """The rotor thrust commands for a commanded [f, M] (4,): allocation, then saturation."""
        key = tuple(np.asarray(u, dtype=float).tolist())
        if self._cache[0] == key:
            return self._cache[1]
        uu = np.array(key)
        if self.limits is not None:
            uu = saturate(uu, self.layout, self.limits)
        t = self._Ai @ uu
        if self.limits is not None:  # rounding of the interval ends: exactly within the limits
            t = np.clip(t, self.limits.t_min, self.limits.t_max)
        self._cache = (key, t)
        return t

    def applied_input(self, x) -> np.ndarray:
        """The wrench [f, M] the rotors apply, A t, at states (23,) or (N, 23)."""
        return np.asarray(x, dtype=float)[..., 19:23] @ self._A.T

    def extend_state(self, x, u=None) -> np.ndarray:
        """A 23-state from a quad-load state (19,): the rotors at steady state for ``u`` (default:
        the hover thrust (m_B + m_L) g, no moments), saturated as the plant would."""
        x = self.model.validate_state(x, "x")
        if x.ndim != 1:
            raise InvalidInputError(f"x must be one quad-load state (19,); got shape {x.shape}")
        P = self.params
        u = np.array([P.m_total * P.g, 0.0, 0.0, 0.0]) if u is None else np.asarray(u, dtype=float)
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise InvalidInputError(f"u must be 4 finite numbers [f, M1, M2, M3]; got {u!r}")
        return np.concatenate([x, self.commanded_thrusts(u)])

    def controller_state(self, x) -> np.ndarray:
        """What a controller measures: the quad-load state x[..., :19] (a new array)."""
        return np.array(np.asarray(x, dtype=float)[..., :19])

    # ------------------------------------------------------------------ the Plant contract
    def validate_state(self, x, name: str = "x") -> np.ndarray:
        """A float64 copy of a state (23,) or batch (N, 23): the quad-load part checked as
        :meth:`QuadLoad.validate_state`, finite rotor thrusts."""
        a = np.asarray(x, dtype=float) if not isinstance(x, str) else None
        if a is None or a.ndim not in (1, 2) or a.shape[-1] != 23:
            hint = " (a quad-load state: pass plant.extend_state(x))" if a is not None and a.shape[-1:] == (19,) else ""
            raise InvalidInputError(f"{name} must have shape (23,) or (N, 23): the 19 quad-load entries and the four "
                                    f"rotor thrusts; got shape {None if a is None else a.shape}{hint}")
        q = self.model.validate_state(a[..., :19], name)
        t = a[..., 19:23]
        if not np.all(np.isfinite(t)):
            raise InvalidInputError(f"{name}[19:23] (rotor thrusts, N) must be finite; got {t!r}")
        return np.concatenate([q, t], axis=-1)

    def dynamics_unchecked(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """xdot for x (23,) and a commanded u (4,) (a batch (N, 23), (N, 4) row by row)."""
        if x.ndim == 2:
            return np.array([self.dynamics_unchecked(xi, ui) for xi, ui in zip(x, u)])
        t = x[19:23]
        applied = self._A @ t
        xd = self.model.dynamics_unchecked(x[:19], applied)
        return np.concatenate([xd, (self.commanded_thrusts(u) - t) / self.tau])

    def c_form(self) -> PlantCForm | None:
        """Its C form (:class:`~hierlin.quadload.model.PlantCForm`): the quad-load's
        parameters driven through these rotors; None for a subclass."""
        return PlantCForm(self.params, rotors=self) if type(self) is RotorQuadLoad else None

    def project(self, x) -> np.ndarray:
        """The quad-load part put back on its manifold; the thrusts unchanged (a new array)."""
        x = np.array(x, dtype=float)
        x[..., :19] = self.model.project(x[..., :19])
        return x

    def constraints(self) -> tuple:
        """‖q‖ = 1, ‖p‖ = 1, (p, omega) = 0 (the quad-load's; the thrusts have none)."""
        return self.model.constraints()

    def monitor_specs(self) -> tuple:
        """The cable tension (the quad-load's monitor), with the applied thrust."""
        return self.model.monitor_specs()

    def monitor_values(self, t, x: np.ndarray, u: np.ndarray, forces=None) -> np.ndarray:
        """[tension] with the *applied* wrench (the rotor states), not the command ``u``."""
        x = np.asarray(x, dtype=float)
        return self.model.monitor_values(t, np.ascontiguousarray(x[..., :19]), self.applied_input(x), forces=forces)

    def force_terms(self, x: np.ndarray, F_L, F_B) -> np.ndarray:
        """The quad-load's :meth:`~QuadLoad.force_terms`, zero on the thrusts."""
        return np.concatenate([self.model.force_terms(np.asarray(x)[:19], F_L, F_B), np.zeros(4)])

    def tracking_outputs(self, t, x: np.ndarray, reference) -> np.ndarray:
        """The quad-load's outputs (h1..h4) from x[..., :19]."""
        return self.model.tracking_outputs(t, np.asarray(x, dtype=float)[..., :19], reference)
