"""Scenario files: a TOML file describes a whole run (vehicle, reference, controller, initial
state, plant and control rate, solver, duration, outputs); ``hierlin simulate FILE --out DIR``
runs it.

Parsing is strict: an unknown table or key, a value of the wrong type or a missing required
value is a :class:`ScenarioError` naming the file, the key and what was expected. Nothing in a
file is evaluated as an expression.

Schema (every table but ``[reference]`` and ``[run]`` is optional)::

    [vehicle]      m_B, m_L, l, g (numbers), J_B (3 numbers or 3x3)
    [reference]    kind = "saddle" | "circle" | "figure8" | "hover" | "step" | "waypoints",
                   and the keyword arguments of that class (see hierlin.references.trajectories)
    [controller]   kind = "hierarchical" | "sampled-data" | "geometric" | "hover-lqr-ff" |
                   "hover-lqr", gains = "lqr" or 4 rows and backend = "auto" | ... (the
                   hierarchical kinds only)
    [initial]      state = "paper" | "reference" | "hover" | 19 numbers; offset = 3 numbers
    [plant]        kind = "ode" | "mujoco"; control_rate (Hz), delay (s), timestep (s, MuJoCo);
                   [plant.vehicle] for mismatch

The names of the reference and controller kinds are those of :mod:`hierlin.studies.factories`.
Without ``plant.control_rate`` the run is in continuous time; a file that needs a rate without
one (controller kind "sampled-data", the MuJoCo plant, a delay) is refused when it is parsed.
    [solver]       method, rtol, atol, max_step
    [run]          t_end (s, required), dt (s)
    [output]       csv = true | false
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierlin._util import atomic_write, save_npz_atomic, write_json_atomic
from hierlin.errors import HierlinError, InvalidInputError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.quadload.state import hover_state, paper_initial_state, validate_state
from hierlin.sim.api import simulate
from hierlin.studies.factories import (CONTROLLER_KINDS, REFERENCE_KINDS, controller_kind,
                                       make_controller, make_reference, reference_parameters)

__all__ = ["ScenarioError", "Scenario", "load_scenario", "run_scenario"]


class ScenarioError(InvalidInputError):
    """A scenario file that cannot be used; the message names the file and the key."""


_NUM = (int, float)
_SCHEMA = {
    "vehicle": {"m_B": _NUM, "m_L": _NUM, "l": _NUM, "g": _NUM, "J_B": list},
    "reference": {"kind": str, "period": _NUM, "radius": _NUM, "amplitude": _NUM, "offset": _NUM,
                  "center": list, "height": _NUM, "yaw": _NUM, "size": _NUM, "climb": _NUM,
                  "position": list, "start": list, "end": list, "t0": _NUM, "duration": _NUM,
                  "points": list, "times": list, "total_time": _NUM, "r": int},
    "controller": {"kind": str, "gains": (str, list), "backend": str},
    "initial": {"state": (str, list), "offset": list},
    "plant": {"kind": str, "control_rate": _NUM, "delay": _NUM, "vehicle": dict, "timestep": _NUM},
    "solver": {"method": str, "rtol": _NUM, "atol": _NUM, "max_step": _NUM},
    "run": {"t_end": _NUM, "dt": _NUM},
    "output": {"csv": bool},
}
_CHOICES = {("controller", "kind"): CONTROLLER_KINDS,
            ("controller", "backend"): ("auto", "compiled", "python"),
            ("plant", "kind"): ("ode", "mujoco"),
            ("solver", "method"): ("DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA"),
            ("reference", "kind"): REFERENCE_KINDS}


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: the validated tables (plain data) and where they came from."""

    path: str
    data: dict

    def build(self):
        """(plant model, controller, x0, simulate keyword arguments)."""
        d = self.data
        try:
            params = QuadLoadParams(**d.get("vehicle", {}))
            plant_params = QuadLoadParams(**{**d.get("vehicle", {}), **d.get("plant", {}).get("vehicle", {})})
        except InvalidInputError as exc:
            raise ScenarioError(f"{self.path}: [vehicle]: {exc}") from None
        ref_d = dict(d["reference"])
        kind = ref_d.pop("kind")
        try:
            ref = make_reference(kind, **ref_d)
        except InvalidInputError as exc:
            raise ScenarioError(f"{self.path}: [reference] ({kind}): {exc}") from None
        model = QuadLoad(params)
        c = dict(d.get("controller", {}))
        ckind = c.pop("kind", "hierarchical")
        if c.get("gains") == "lqr":
            del c["gains"]  # the class's default: LQR with Q = I, R = 1
        elif isinstance(c.get("gains"), str):
            raise ScenarioError(f"{self.path}: controller.gains must be \"lqr\" or 4 rows of numbers; got {c['gains']!r}")
        rate = d.get("plant", {}).get("control_rate")
        try:
            ctrl = make_controller(ckind, model, ref, rate=None if rate is None else float(rate), **c)
        except InvalidInputError as exc:
            raise ScenarioError(f"{self.path}: [controller]: {exc}") from None
        ini = d.get("initial", {})
        state = ini.get("state", "paper")
        if isinstance(state, list):
            try:
                x0 = validate_state(np.array(state, dtype=float), "initial.state")
            except (InvalidInputError, ValueError) as exc:
                raise ScenarioError(f"{self.path}: initial.state: {exc}") from None
        elif state == "paper":
            x0 = paper_initial_state()
        elif state == "hover":
            x0 = hover_state(ref(0.0)[0:3], yaw=float(ref(0.0)[3]))
        elif state == "reference":
            x0 = reference_state(ref, 0.0, params)
        else:
            raise ScenarioError(f"{self.path}: initial.state must be \"paper\", \"reference\", \"hover\" "
                                f"or 19 numbers; got {state!r}")
        x0 = np.array(x0, dtype=float)
        if "offset" in ini:
            off = ini["offset"]
            if len(off) != 3 or not all(isinstance(v, _NUM) and not isinstance(v, bool) for v in off):
                raise ScenarioError(f"{self.path}: initial.offset must be 3 numbers (m); got {off!r}")
            x0[7:10] += off
        kw = {"t_end": float(d["run"]["t_end"])}
        if "dt" in d["run"]:
            kw["dt"] = float(d["run"]["dt"])
        for key in ("method", "rtol", "atol", "max_step"):
            if key in d.get("solver", {}):
                kw[key] = d["solver"][key]
        for key in ("control_rate", "delay", "timestep"):
            if key in d.get("plant", {}):
                kw[key] = float(d["plant"][key])
        if d.get("plant", {}).get("kind", "ode") == "mujoco":
            kw["plant"] = "mujoco"
        return QuadLoad(plant_params), ctrl, x0, kw


def _check_type(path, table, key, value, expected):
    ok = isinstance(value, expected) and not (isinstance(value, bool) and expected in (_NUM, int))
    if expected is _NUM:
        ok = isinstance(value, _NUM) and not isinstance(value, bool)
    if not ok:
        names = " or ".join(t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,)))
        raise ScenarioError(f"{path}: [{table}] {key} must be {names}; got {type(value).__name__} {value!r}")


def load_scenario(path) -> Scenario:
    """Parse and validate a scenario file (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise ScenarioError(f"scenario file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    for table, content in data.items():
        if table not in _SCHEMA:
            raise ScenarioError(f"{path}: unknown table [{table}]; expected one of {sorted(_SCHEMA)}")
        if not isinstance(content, dict):
            raise ScenarioError(f"{path}: {table} must be a table ([{table}])")
        for key, value in content.items():
            if key not in _SCHEMA[table]:
                raise ScenarioError(f"{path}: unknown key {key!r} in [{table}]; expected one of "
                                    f"{sorted(_SCHEMA[table])}")
            _check_type(path, table, key, value, _SCHEMA[table][key])
            choices = _CHOICES.get((table, key))
            if choices and value not in choices:
                raise ScenarioError(f"{path}: [{table}] {key} must be one of {list(choices)}; got {value!r}")
    for table, key in (("reference", "kind"), ("run", "t_end")):
        if key not in data.get(table, {}):
            raise ScenarioError(f"{path}: missing {table}.{key} (required)")
    kind = data["reference"]["kind"]
    extra = set(data["reference"]) - {"kind"} - set(reference_parameters(kind))
    if extra:
        raise ScenarioError(f"{path}: [reference] kind = {kind!r} takes {sorted(reference_parameters(kind))}; "
                            f"got also {sorted(extra)}")
    _check_controller_and_rate(path, data)
    for key, value in data.get("plant", {}).get("vehicle", {}).items():
        if key not in _SCHEMA["vehicle"]:
            raise ScenarioError(f"{path}: unknown key {key!r} in [plant.vehicle]")
        _check_type(path, "plant.vehicle", key, value, _SCHEMA["vehicle"][key])
    return Scenario(path=str(path), data=data)


def _check_controller_and_rate(path, data):
    """The controller's options and the runs that need a control rate, before anything is built:
    a controller kind built for a rate (``"sampled-data"``), the MuJoCo plant and a delay need
    ``plant.control_rate``."""
    c = data.get("controller", {})
    spec = controller_kind(c.get("kind", "hierarchical"))
    extra = sorted(k for k in ("gains", "backend") if k in c and k not in spec.options)
    if extra:
        raise ScenarioError(f"{path}: [controller] kind = {spec.name!r} takes no {' or '.join(extra)}")
    plant = data.get("plant", {})
    if "control_rate" in plant:
        return
    why = []
    if spec.needs_rate:
        why.append(f"controller.kind = {spec.name!r} is built for a control rate")
    if plant.get("kind") == "mujoco":
        why.append('plant.kind = "mujoco" runs under sample-and-hold')
    if plant.get("delay"):
        why.append("plant.delay is counted in control periods")
    if why:
        raise ScenarioError(f"{path}: missing plant.control_rate (Hz): {'; '.join(why)}")


def run_scenario(path, out, *, csv: bool | None = None, force: bool = False):
    """Run a scenario file and write ``result.npz``, ``result.json`` (and ``result.csv``) into
    ``out``. Returns the SimulationResult."""
    sc = load_scenario(path)
    model, ctrl, x0, kw = sc.build()
    out = Path(out)
    write_csv = sc.data.get("output", {}).get("csv", False) if csv is None else csv
    names = ["result.npz", "result.json"] + (["result.csv"] if write_csv else [])
    existing = [n for n in names if (out / n).exists()]
    if existing and not force:
        raise HierlinError(f"{out} already holds {', '.join(existing)}; pass --force to overwrite")
    res = simulate(model, ctrl, x0, **kw)
    out.mkdir(parents=True, exist_ok=True)
    save_npz_atomic(out / "result.npz", t=res.t, x=res.x, u=res.u, h=res.h, tension=res.tension, dets=res.dets)
    meta = {"scenario": sc.data, "scenario_file": sc.path, "status": res.status.value,
            "message": res.message, "t_final": res.t_final, "settings": res.settings,
            "max_abs_h_minus_L": None if res.max_deviation is None else res.max_deviation.tolist()}
    write_json_atomic(out / "result.json", meta, default=str)
    if write_csv:
        header = ["t"] + [f"x{i}" for i in range(19)] + ["f", "M1", "M2", "M3", "h1", "h2", "h3", "h4", "tension"]
        table = np.column_stack([res.t, res.x, res.u, res.h, res.tension])
        atomic_write(out / "result.csv", lambda f: np.savetxt(f, table, delimiter=",", header=",".join(header),
                                                              comments=""), text=True)
    return res
