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
    [controller]   kind = "hierarchical" | "sampled-data" | "hover-lqr" | "hover-lqr-ff",
                   gains = "lqr" or 4 rows (hierarchical kinds), backend = "auto" | ...
    [initial]      state = "paper" | "reference" | "hover" | 19 numbers; offset = 3 numbers
    [plant]        kind = "ode" | "mujoco"; control_rate (Hz), delay (s), timestep (s, MuJoCo);
                   [plant.vehicle] for mismatch
    [solver]       method, rtol, atol, max_step
    [run]          t_end (s, required), dt (s)
    [output]       csv = true | false
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierlin.errors import InvalidInputError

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
_REFERENCE_KEYS = {
    "saddle": {"period", "radius", "amplitude", "offset"},
    "circle": {"period", "radius", "center", "height", "yaw"},
    "figure8": {"period", "size", "height", "climb", "yaw"},
    "hover": {"position", "yaw"},
    "step": {"start", "end", "t0", "duration", "yaw"},
    "waypoints": {"points", "times", "total_time", "r"},
}
_CHOICES = {("controller", "kind"): ("hierarchical", "sampled-data", "hover-lqr", "hover-lqr-ff"),
            ("controller", "backend"): ("auto", "compiled", "python"),
            ("plant", "kind"): ("ode", "mujoco"),
            ("solver", "method"): ("DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA"),
            ("reference", "kind"): tuple(_REFERENCE_KEYS)}


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: the validated tables (plain data) and where they came from."""

    path: str
    data: dict

    def build(self):
        """(plant model, controller, x0, simulate keyword arguments)."""
        import hierlin as hl
        from hierlin.control.baselines import HoverLQR, SampledDataController
        from hierlin.quadload.flatness import reference_state
        from hierlin.references.trajectories import Circle, FigureEight, Step, Waypoints

        d = self.data
        try:
            params = hl.QuadLoadParams(**d.get("vehicle", {}))
            plant_params = hl.QuadLoadParams(**{**d.get("vehicle", {}), **d.get("plant", {}).get("vehicle", {})})
        except InvalidInputError as exc:
            raise ScenarioError(f"{self.path}: [vehicle]: {exc}") from None
        ref_d = dict(d["reference"])
        kind = ref_d.pop("kind")
        cls = {"saddle": hl.Saddle, "circle": Circle, "figure8": FigureEight, "hover": hl.Hover,
               "step": Step, "waypoints": Waypoints}[kind]
        for key in ("center", "position", "start", "end", "points", "times"):
            if key in ref_d:
                ref_d[key] = tuple(map(tuple, ref_d[key])) if key == "points" else tuple(ref_d[key])
        try:
            ref = cls(**ref_d)
        except (InvalidInputError, TypeError) as exc:
            raise ScenarioError(f"{self.path}: [reference] ({kind}): {exc}") from None
        model = hl.QuadLoad(params)
        c = d.get("controller", {})
        ckind = c.get("kind", "hierarchical")
        gains = c.get("gains", "lqr")
        if isinstance(gains, str):
            if gains != "lqr":
                raise ScenarioError(f"{self.path}: controller.gains must be \"lqr\" or 4 rows of numbers; got {gains!r}")
            gains = None
        rate = d.get("plant", {}).get("control_rate")
        if ckind in ("hierarchical", "sampled-data"):
            try:
                ctrl = hl.HierarchicalController(model, ref, gains, backend=c.get("backend", "auto"))
            except InvalidInputError as exc:
                raise ScenarioError(f"{self.path}: [controller]: {exc}") from None
            if ckind == "sampled-data":
                if rate is None:
                    raise ScenarioError(f"{self.path}: controller.kind = \"sampled-data\" needs plant.control_rate")
                ctrl = SampledDataController(ctrl, rate)
        else:
            ctrl = HoverLQR(model, ref, feedforward=ckind == "hover-lqr-ff")
        ini = d.get("initial", {})
        state = ini.get("state", "paper")
        if isinstance(state, list):
            try:
                x0 = hl.validate_state(np.array(state, dtype=float), "initial.state")
            except (InvalidInputError, ValueError) as exc:
                raise ScenarioError(f"{self.path}: initial.state: {exc}") from None
        elif state == "paper":
            x0 = hl.paper_initial_state()
        elif state == "hover":
            x0 = hl.hover_state(ref(0.0)[0:3], yaw=float(ref(0.0)[3]))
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
        return hl.QuadLoad(plant_params), ctrl, x0, kw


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
    extra = set(data["reference"]) - {"kind"} - _REFERENCE_KEYS[kind]
    if extra:
        raise ScenarioError(f"{path}: [reference] kind = {kind!r} takes {sorted(_REFERENCE_KEYS[kind])}; "
                            f"got also {sorted(extra)}")
    for key, value in data.get("plant", {}).get("vehicle", {}).items():
        if key not in _SCHEMA["vehicle"]:
            raise ScenarioError(f"{path}: unknown key {key!r} in [plant.vehicle]")
        _check_type(path, "plant.vehicle", key, value, _SCHEMA["vehicle"][key])
    return Scenario(path=str(path), data=data)


def run_scenario(path, out, *, csv: bool | None = None, force: bool = False):
    """Run a scenario file and write ``result.npz``, ``result.json`` (and ``result.csv``) into
    ``out``. Returns the SimulationResult."""
    import hierlin as hl

    sc = load_scenario(path)
    model, ctrl, x0, kw = sc.build()
    out = Path(out)
    write_csv = sc.data.get("output", {}).get("csv", False) if csv is None else csv
    names = ["result.npz", "result.json"] + (["result.csv"] if write_csv else [])
    existing = [n for n in names if (out / n).exists()]
    if existing and not force:
        raise hl.HierlinError(f"{out} already holds {', '.join(existing)}; pass --force to overwrite")
    res = hl.simulate(model, ctrl, x0, **kw)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "result.tmp.npz"
    np.savez(tmp, t=res.t, x=res.x, u=res.u, h=res.h, tension=res.tension, dets=res.dets)
    os.replace(tmp, out / "result.npz")
    meta = {"scenario": sc.data, "scenario_file": sc.path, "status": res.status.value,
            "message": res.message, "t_final": res.t_final, "settings": res.settings,
            "max_abs_h_minus_L": None if res.max_deviation is None else res.max_deviation.tolist()}
    (out / "result.json.tmp").write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(out / "result.json.tmp", out / "result.json")
    if write_csv:
        header = ["t"] + [f"x{i}" for i in range(19)] + ["f", "M1", "M2", "M3", "h1", "h2", "h3", "h4", "tension"]
        table = np.column_stack([res.t, res.x, res.u, res.h, res.tension])
        np.savetxt(out / "result.csv.tmp", table, delimiter=",", header=",".join(header), comments="")
        os.replace(out / "result.csv.tmp", out / "result.csv")
    return res
