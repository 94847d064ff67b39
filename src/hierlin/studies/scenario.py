"""Scenario files: a TOML file describes a whole run (vehicle, reference, controller, initial
state, plant and control rate, solver, duration, outputs); ``hierlin simulate FILE --out DIR``
runs it.

Parsing is strict: an unknown table or key, a value of the wrong type or a missing required
value is a :class:`ScenarioError` naming the file, the key and what was expected. Nothing in a
file is evaluated as an expression. So is everything else a file can get wrong: a folder or an
unreadable path, bytes that are not UTF-8, nesting too deep to parse, more than
:data:`MAX_FILE_BYTES`; lists of the wrong shape (``points = [1, 2, 3]``, ragged rows) or with
strings inside; a number that is NaN, infinite, an integer too large for a float, or not
positive where it must be (rates, tolerances, ``max_step``, ``t_end``, ``dt``); a run that would
record more than ``hierlin.sim.api.MAX_SAMPLES`` samples (``t_end = 1e15``).

Schema (every table but ``[reference]`` and ``[run]`` is optional; ``docs/scenarios.md`` has
the same list with units and an example of each)::

    [vehicle]      m_B, m_L, l, g (numbers), J_B (3 numbers or 3x3)
    [reference]    kind = "saddle" | "circle" | "figure8" | "hover" | "step" | "waypoints",
                   and the keyword arguments of that class (see hierlin.references.trajectories);
                   for "waypoints" either points (and times) or file = "path.csv" | "path.toml"
                   (a waypoint file, relative to the scenario's folder), with total_time, r
    [controller]   kind = "hierarchical" | "sampled-data" | "robust" | "geometric" | "hover-lqr-ff" |
                   "hover-lqr" | "supervised" and that kind's options (make_controller): gains = "lqr" or 4 rows,
                   singular_tol, condition_tol (the hierarchical kinds), substeps ("sampled-data",
                   "robust"), integral, integral_window (m), observer_bandwidth (rad/s),
                   observer_window (periods), correct, average, measurement_filter (rad/s),
                   correction_bandwidth (rad/s), integral_poles (4, 1/s) ("robust": it also
                   takes [plant] delay and [limits], the loop's),
                   primary = "robust" | "sampled-data" | "hierarchical", recovery = a kind,
                   max_tilt (deg), margin, exit_margin, capture_swing (rad), horizon (s),
                   n_samples, check_interval (s), dwell (s) ("supervised", which passes the
                   primary's options on to it),
                   k_x, k_v, k_q, k_w (numbers), k_R, k_W (a number or 3; "geometric"), Q, R (a
                   diagonal or a square matrix; the hover LQRs), backend = "auto" | "compiled" |
                   "python" (every kind)
    [initial]      state = "paper" (eq. 18, the default) | "reference" | "hover" | 19 numbers;
                   offset = 3 numbers (m, added to x_L)
    [plant]        kind = "ode" | "mujoco"; control_rate (Hz), delay (s), timestep (s, MuJoCo);
                   [plant.vehicle] for mismatch
    [limits]       f_max, f_min (N), M_max (N m, a number or 3): ActuatorLimits
    [noise]        position, velocity, attitude, rate, cable, cable_rate (standard deviations),
                   seed: MeasurementNoise
    [disturbance]  load, drone (3 numbers, N), gust_load, gust_drone (3 numbers, N), gust_start,
                   gust_duration (s), random_load, random_drone (N), random_hold (s), seed:
                   Disturbance
    [solver]       method, rtol, atol, max_step
    [run]          t_end (s, required), dt (s)
    [output]       csv = true | false

The names of the reference and controller kinds are those of :mod:`hierlin.studies.factories`.
Without ``plant.control_rate`` the run is in continuous time; a file that needs a rate without
one (controller kind "sampled-data", the MuJoCo plant, a delay, [limits], [noise],
[disturbance]: they act under sample-and-hold) is refused when it is parsed.

``hierlin certify FILE.toml``, ``hierlin tune FILE.toml`` and ``hierlin codegen FILE.toml``
take the same files: the reference, the vehicle, [initial] (the start certified) and [limits]
(certify, tune), the hierarchical gains (certify, codegen).
"""

from __future__ import annotations

import difflib

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hierlin._util import check_output_dir, save_npz_atomic, write_json_atomic
from hierlin.errors import InvalidInputError
from hierlin.quadload.model import QuadLoad
from hierlin.quadload.params import QuadLoadParams
from hierlin.references.trajectories import load_waypoints
from hierlin.sim.api import MAX_SAMPLES, fly
from hierlin.sim.conditions import ActuatorLimits, Disturbance, MeasurementNoise
from hierlin.sim.result import parquet_available, result_columns, result_metrics, write_result_tables
from hierlin.studies.factories import (CONTROLLER_KINDS, DEFAULT_START, REFERENCE_KINDS, SUPERVISED_PRIMARIES,
                                       controller_kind,
                                       describe_start, initial_state, make_controller, make_reference,
                                       reference_parameters)

__all__ = ["ScenarioError", "Scenario", "ScenarioRun", "is_scenario_file", "load_scenario", "scenario_from_data", "run_scenario",
           "scenario_run"]


class ScenarioError(InvalidInputError):
    """A scenario file that cannot be used; the message names the file and the key."""


_NUM = (int, float)

# What each key holds. A kind in _KINDS checks the value and says what was expected; "number"
# is a finite real (no boolean, an integer at most 2**53 in size, so that it is exactly a float).
_SCHEMA = {
    "vehicle": {"m_B": "number", "m_L": "number", "l": "number", "g": "number", "J_B": "J_B"},
    "reference": {"kind": str, "period": "number", "radius": "number", "amplitude": "number",
                  "offset": "number", "center": "numbers", "height": "number", "yaw": "number",
                  "size": "number", "climb": "number", "position": "numbers", "start": "numbers",
                  "end": "numbers", "t0": "number", "duration": "number", "points": "matrix",
                  "times": "numbers", "total_time": "number", "r": "integer", "file": str,
                  "allocation": str, "max_excursion": "number"},
    "controller": {"kind": str, "gains": "gains", "backend": str, "singular_tol": "positive",
                   "condition_tol": "positive", "substeps": "positive integer",
                   "k_x": "positive", "k_v": "positive", "k_q": "positive", "k_w": "positive",
                   "k_R": "positive or 3", "k_W": "positive or 3", "Q": "weights", "R": "weights",
                   "integral": bool, "integral_window": "positive", "observer_bandwidth": "positive",
                   "observer_window": "positive integer", "correct": bool, "average": bool,
                   "measurement_filter": "positive", "correction_bandwidth": "positive",
                   "integral_poles": "numbers",
                   "primary": str, "recovery": str, "max_tilt": "positive", "margin": "positive",
                   "exit_margin": "positive", "capture_swing": "positive", "horizon": "positive",
                   "n_samples": "positive integer", "check_interval": "positive", "dwell": "nonnegative"},
    "limits": {"f_max": "positive", "f_min": "nonnegative", "M_max": "positive or 3"},
    "noise": {"position": "nonnegative", "velocity": "nonnegative", "attitude": "nonnegative",
              "rate": "nonnegative", "cable": "nonnegative", "cable_rate": "nonnegative", "seed": "seed"},
    "disturbance": {"load": "3 numbers", "drone": "3 numbers", "gust_load": "3 numbers",
                    "gust_drone": "3 numbers", "gust_start": "nonnegative", "gust_duration": "positive",
                    "random_load": "nonnegative", "random_drone": "nonnegative", "random_hold": "positive",
                    "seed": "seed"},
    "initial": {"state": "state", "offset": "3 numbers"},
    "plant": {"kind": str, "control_rate": "positive", "delay": "nonnegative", "vehicle": dict,
              "timestep": "positive"},
    "solver": {"method": str, "rtol": "positive", "atol": "positive", "max_step": "positive"},
    "run": {"t_end": "positive", "dt": "positive"},
    "output": {"csv": bool},
}
_CHOICES = {("controller", "kind"): CONTROLLER_KINDS,
            ("controller", "primary"): tuple(SUPERVISED_PRIMARIES),
            ("controller", "recovery"): tuple(k for k in CONTROLLER_KINDS if k != "supervised"),
            ("controller", "backend"): ("auto", "compiled", "python"),
            ("plant", "kind"): ("ode", "mujoco"),
            ("solver", "method"): ("DOP853", "RK45", "RK23", "Radau", "BDF", "LSODA"),
            ("reference", "kind"): REFERENCE_KINDS}
_HIERARCHICAL = ("hierarchical", "sampled-data")
#: A scenario file larger than this is refused before it is parsed (bytes).
MAX_FILE_BYTES = 1 << 20
_MAX_INT = 2 ** 53


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: the validated tables (plain data) and where they came from.

    Its parts, for every command that takes a scenario file (``simulate``, ``certify``,
    ``tune``, ``codegen``): :meth:`params`, :meth:`reference`, :meth:`controller`,
    :meth:`initial_state`, :meth:`limits`, :meth:`simulate_options`; :meth:`build` puts them
    together for a run.
    """

    path: str
    data: dict

    def _fail(self, where, exc):
        raise ScenarioError(f"{self.path}: {where}: {exc}") from None

    def params(self, *, plant: bool = False) -> QuadLoadParams:
        """The vehicle the controller is designed for ([vehicle]); with ``plant``, the one flown
        ([vehicle] updated by [plant.vehicle], the model mismatch)."""
        d = self.data
        v = {**d.get("vehicle", {}), **(d.get("plant", {}).get("vehicle", {}) if plant else {})}
        try:
            return QuadLoadParams(**v)
        except InvalidInputError as exc:
            self._fail("[plant.vehicle]" if plant else "[vehicle]", exc)

    def reference(self):
        """The reference of [reference] (a waypoint file of ``file`` read)."""
        ref_d = dict(self.data["reference"])
        kind = ref_d.pop("kind")
        try:
            if "file" in ref_d:
                return load_waypoints(ref_d["file"], total_time=ref_d.get("total_time"), r=ref_d.get("r"))
            return make_reference(kind, **ref_d)
        except InvalidInputError as exc:
            self._fail(f"[reference] ({kind})", exc)

    @property
    def controller_kind(self) -> str:
        """[controller] kind (default "hierarchical")."""
        return self.data.get("controller", {}).get("kind", "hierarchical")

    def controller_options(self) -> dict:
        """[controller]'s options for :func:`hierlin.studies.factories.make_controller` (no kind;
        gains = "lqr" is the default and dropped)."""
        c = {k: v for k, v in self.data.get("controller", {}).items() if k != "kind"}
        if c.get("gains") == "lqr":
            if self.controller_kind == "robust" or (self.controller_kind == "supervised"
                                                    and c.get("primary", "robust") == "robust"):
                c["gains"] = "paper"  # the robust law's default is its tuned poles: "lqr" asks for the paper's
            else:
                del c["gains"]  # the class's default: LQR with Q = I, R = 1
        return c

    def controller(self, model, reference, *, backend: str | None = None):
        """The controller of [controller] for ``model`` and ``reference`` (``backend``: in place
        of the file's, e.g. "python" where only the law's equations are needed, as the C99 export
        of the robust law needs its kernel and not its compiled step)."""
        plant = self.data.get("plant", {})
        rate = plant.get("control_rate")
        opts = self.controller_options()
        if backend is not None:
            opts["backend"] = backend
        robust_primary = self.controller_kind == "supervised" and opts.get("primary", "robust") == "robust"
        if robust_primary and plant.get("delay"):
            opts["delay"] = float(plant["delay"])   # the primary's, which predicts through it
        if robust_primary and "limits" in self.data:
            opts["limits"] = self.limits()          # the capture test's and the primary's
        if self.controller_kind == "robust":
            # the robust law predicts through the loop's delay and with its limits: the file's
            # [plant] delay and [limits] are the law's too (simulate warns where they differ)
            if plant.get("delay"):
                opts["delay"] = float(plant["delay"])
            if "limits" in self.data:
                opts["limits"] = self.limits()
        try:
            return make_controller(self.controller_kind, model, reference,
                                   rate=None if rate is None else float(rate), **opts)
        except InvalidInputError as exc:
            self._fail("[controller]", exc)

    @property
    def hierarchical_gains(self):
        """The hierarchical law's gains of [controller] (None: LQR, or a kind without them)."""
        return self.controller_options().get("gains") if self.controller_kind in _HIERARCHICAL else None

    def hierarchical_controller(self, *, backend: str | None = None, purpose: str = "this needs the hierarchical law"):
        """The paper's law with this file's vehicle, reference, gains and tolerances (for the
        C99 export); a ScenarioError naming ``purpose`` for another controller kind."""
        if self.controller_kind not in _HIERARCHICAL:
            raise ScenarioError(f"{self.path}: {purpose}; the file's controller.kind is {self.controller_kind!r} "
                                f"(use one of {list(_HIERARCHICAL)})")
        opts = {k: v for k, v in self.controller_options().items() if k in ("gains", "singular_tol", "condition_tol")}
        if backend is not None:
            opts["backend"] = backend
        try:
            return make_controller("hierarchical", QuadLoad(self.params()), self.reference(), **opts)
        except InvalidInputError as exc:
            self._fail("[controller]", exc)

    def initial_state(self, reference, params=None) -> np.ndarray:
        """The start of [initial] (default eq. 18, :data:`hierlin.studies.factories.DEFAULT_START`)."""
        ini = self.data.get("initial", {})
        try:
            return initial_state(ini.get("state", DEFAULT_START), reference, params or self.params(),
                                 offset=ini.get("offset"))
        except (InvalidInputError, ValueError) as exc:
            self._fail("initial.state", exc)

    def limits(self):
        """The :class:`~hierlin.sim.conditions.ActuatorLimits` of [limits], or None."""
        if "limits" not in self.data:
            return None
        try:
            return ActuatorLimits(**self.data["limits"])
        except InvalidInputError as exc:
            self._fail("[limits]", exc)

    def simulate_options(self) -> dict:
        """The keyword arguments of :func:`hierlin.simulate`: t_end, dt, the solver, the control
        rate and delay, the limits, noise and disturbance, the MuJoCo plant and timestep."""
        d = self.data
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
        if "limits" in d:
            kw["limits"] = self.limits()
        for table, cls in (("noise", MeasurementNoise), ("disturbance", Disturbance)):
            if table in d:
                try:
                    kw[table] = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d[table].items()})
                except InvalidInputError as exc:
                    self._fail(f"[{table}]", exc)
        return kw

    def build(self):
        """(plant model, controller, x0, simulate keyword arguments)."""
        params = self.params()
        ref = self.reference()
        ctrl = self.controller(QuadLoad(params), ref)
        x0 = self.initial_state(ref, params)
        return QuadLoad(self.params(plant=True)), ctrl, x0, self.simulate_options()


def is_scenario_file(path) -> bool:
    """Whether ``path`` is a TOML file with a [reference] table (a scenario; a waypoint TOML
    file has ``points`` at its top level instead)."""
    path = Path(path)
    if path.suffix.lower() != ".toml" or not path.is_file():
        return False
    try:
        return isinstance(_read_toml(path).get("reference"), dict)
    except ScenarioError:
        return False


def _is_number(v) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, bool)


def _number_problem(v) -> str | None:
    """Why ``v`` is not a usable number (None when it is)."""
    if not _is_number(v):
        return f"got {type(v).__name__} {_short(v)}"
    if isinstance(v, int) and abs(v) > _MAX_INT:
        return (f"got an integer of {len(str(abs(v)))} digits, more than a float holds exactly (at most "
                f"2**53 = {_MAX_INT:.3g}); write a float such as {float(v):.3g} if that is meant")
    if not np.isfinite(v):
        return f"got {v!r}; NaN and infinities are not accepted"
    return None


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _numbers_problem(v, length=None) -> str | None:
    if not isinstance(v, list):
        return f"got {type(v).__name__} {_short(v)}"
    if length is not None and len(v) != length:
        return f"got {len(v)} entries ({_short(v)})"
    for j, e in enumerate(v):
        why = _number_problem(e)
        if why is not None:
            return f"entry {j}: {why}"
    return None


def _key_hint(key, table) -> str:
    """", did you mean ..." for a misspelt key, or where a key of another table belongs."""
    close = difflib.get_close_matches(key, list(_SCHEMA[table]), n=1, cutoff=0.8)
    if close:
        return f" (did you mean {close[0]!r}?)"
    homes = sorted(t for t, keys in _SCHEMA.items() if t != table and isinstance(keys, dict) and key in keys)
    if homes:
        return f" ({key!r} belongs in {' or '.join(f'[{t}]' for t in homes)})"
    return ""


def _check_value(path, where, value, expected):
    """Refuse ``value`` (at ``where``, e.g. ``[reference] points``) unless it is what
    ``expected`` (a type or a kind of _SCHEMA) describes."""
    def fail(what, why):
        raise ScenarioError(f"{path}: {where} must be {what}; {why}")

    if isinstance(expected, type):
        ok = isinstance(value, expected) and not (expected is not bool and isinstance(value, bool))
        if not ok:
            fail({str: "a string in quotes", bool: "true or false", dict: "a table"}[expected],
                 f"got {type(value).__name__} {_short(value)}")
        return
    if expected in ("number", "positive", "nonnegative"):
        why = _number_problem(value)
        if why is None and expected == "positive" and not value > 0:
            why = f"got {value!r}"
        if why is None and expected == "nonnegative" and not value >= 0:
            why = f"got {value!r}"
        if why is not None:
            fail({"number": "int or float", "positive": "a positive int or float",
                  "nonnegative": "a nonnegative int or float"}[expected], why)
    elif expected == "integer":
        if isinstance(value, bool) or not isinstance(value, int) or abs(value) > _MAX_INT:
            fail("an integer", f"got {type(value).__name__} {_short(value)}")
    elif expected == "positive integer":
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= 10**6:
            fail("a positive integer (at most 10**6)", f"got {type(value).__name__} {_short(value)}")
    elif expected == "seed":
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
            fail("a nonnegative integer below 2**63 (a seed)", f"got {type(value).__name__} {_short(value)}")
    elif expected == "positive or 3":
        values = value if isinstance(value, list) else [value]
        why = _numbers_problem(values, 3 if isinstance(value, list) else 1)
        if why is None and not all(v > 0 for v in values):
            why = f"got {_short(value)}"
        if why is not None:
            fail("a positive number or a list of 3 positive numbers (one per body axis)", why)
    elif expected == "weights":  # a diagonal (list of numbers) or a matrix (list of rows)
        rows = value if isinstance(value, list) and value and all(isinstance(r, list) for r in value) else None
        why = (next((f"row {j}, {w}" for j, r in enumerate(rows) if (w := _numbers_problem(r, len(rows)))), None)
               if rows is not None else _numbers_problem(value))
        if why is not None:
            fail("a list of numbers (the diagonal) or a square list of rows", why)
    elif expected == "numbers":
        why = _numbers_problem(value)
        if why is not None:
            fail("a list of numbers, e.g. [0.0, 1.0, 2.0]", why)
    elif expected == "3 numbers":
        why = _numbers_problem(value, 3)
        if why is not None:
            fail("a list of 3 numbers, e.g. [0.0, 0.0, 0.1]", why)
    elif expected == "matrix":  # waypoint rows of 3 or 4 numbers
        if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
            fail("a list of rows [x, y, z] or [x, y, z, yaw], e.g. [[0, 0, 0], [1, 0, 0]]",
                 f"got {_short(value)}")
        widths = sorted({len(r) for r in value})
        if len(widths) > 1:
            fail("rows of one length (3 or 4 numbers each)", f"got rows of lengths {widths} (ragged)")
        if widths[0] not in (3, 4):
            fail("rows of 3 numbers [x, y, z] or 4 [x, y, z, yaw]", f"got rows of {widths[0]}")
        for j, row in enumerate(value):
            why = _numbers_problem(row)
            if why is not None:
                fail("rows of numbers", f"row {j}, {why}")
    elif expected == "J_B":
        if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
            if len(value) != 3 or any(_numbers_problem(r, 3) for r in value):
                fail("3 numbers (the diagonal) or 3 rows of 3 numbers, in kg m^2", f"got {_short(value)}")
        elif _numbers_problem(value, 3) is not None:
            fail("3 numbers (the diagonal) or 3 rows of 3 numbers, in kg m^2", _numbers_problem(value, 3))
    elif expected == "gains":
        if isinstance(value, str):
            if value != "lqr":
                fail('"lqr" or 4 rows of numbers', f"got {value!r}")
            return
        if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
            fail('"lqr" or a list of rows of numbers (one row per output)', f"got {_short(value)}")
        for j, row in enumerate(value):
            why = _numbers_problem(row)
            if why is not None:
                fail("rows of numbers", f"row {j}, {why}")
    elif expected == "state":
        if isinstance(value, str):
            if value not in ("paper", "reference", "hover"):
                fail('"paper", "reference", "hover" or 19 numbers', f"got {value!r}")
            return
        why = _numbers_problem(value, 19)
        if why is not None:
            fail('"paper", "reference", "hover" or a list of 19 numbers [q, Omega_B, x_L, v_L, p, omega]', why)
    else:  # pragma: no cover - a schema entry without a checker
        raise AssertionError(expected)


def _read_toml(path: Path) -> dict:
    """The parsed file, every way it can fail turned into a ScenarioError that says what to do."""
    if not path.exists():
        raise ScenarioError(f"scenario file {path} does not exist")
    if path.is_dir():
        raise ScenarioError(f"{path} is a folder; pass the scenario's .toml file itself")
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(f"{path} is larger than {MAX_FILE_BYTES // 1024} KiB; a scenario file describes one "
                            f"run in a few lines (put long waypoint lists in a waypoint file)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ScenarioError(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}, line "
                            f"{line}); TOML files are UTF-8: save it in that encoding") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: arrays or tables nested too deeply to parse; a scenario needs at most "
                            f"3 levels (e.g. points = [[0, 0, 0], [1, 0, 0]])") from None


def load_scenario(path) -> Scenario:
    """Parse and validate a scenario file (see the module docstring).

    Parameters
    ----------
    path : str or path
        The ``.toml`` file.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        Anything wrong with the file (its message names the file, the key and the fix).
    """
    path = Path(path)
    return scenario_from_data(_read_toml(path), path)


def scenario_from_data(data, source) -> Scenario:
    """Validate the tables of a scenario given as data (e.g. as stored in ``result.json``).

    Parameters
    ----------
    data : dict
        The tables, as :func:`tomllib.loads` returns them.
    source : str or path
        Where they came from (named in messages).

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        As :func:`load_scenario`.
    """
    path = source
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: a scenario is a set of tables; got {type(data).__name__}")
    for table, content in data.items():
        if table not in _SCHEMA:
            raise ScenarioError(f"{path}: unknown table [{table}]; expected one of {sorted(_SCHEMA)}")
        if not isinstance(content, dict):
            raise ScenarioError(f"{path}: {table} must be a table ([{table}])")
        for key, value in content.items():
            if key not in _SCHEMA[table]:
                raise ScenarioError(f"{path}: unknown key {key!r} in [{table}]{_key_hint(key, table)}; "
                                    f"expected one of {sorted(_SCHEMA[table])}")
            _check_value(path, f"[{table}] {key}", value, _SCHEMA[table][key])
            choices = _CHOICES.get((table, key))
            if choices and value not in choices:
                raise ScenarioError(f"{path}: [{table}] {key} must be one of {list(choices)}; got {value!r}")
    for table, key in (("reference", "kind"), ("run", "t_end")):
        if key not in data.get(table, {}):
            raise ScenarioError(f"{path}: missing {table}.{key} (required)")
    kind = data["reference"]["kind"]
    data = _with_waypoint_file(path, data)
    extra = set(data["reference"]) - {"kind", "file"} - set(reference_parameters(kind))
    if extra:
        raise ScenarioError(f"{path}: [reference] kind = {kind!r} takes {sorted(reference_parameters(kind))}; "
                            f"got also {sorted(extra)}")
    _check_controller_and_rate(path, data)
    for key, value in data.get("plant", {}).get("vehicle", {}).items():
        if key not in _SCHEMA["vehicle"]:
            raise ScenarioError(f"{path}: unknown key {key!r} in [plant.vehicle]")
        _check_value(path, f"[plant.vehicle] {key}", value, _SCHEMA["vehicle"][key])
    _check_size(path, data)
    return Scenario(path=str(path), data=data)


def _with_waypoint_file(path, data):
    """``[reference] file``: a waypoint file (CSV or TOML, ``hierlin.references.trajectories.
    load_waypoints``) for kind = "waypoints", relative to the scenario file's folder; read here,
    so that its errors come at parse time naming both files; stored resolved (absolute) in the
    returned copy of ``data``, so that ``result.json``'s scenario rebuilds the same run."""
    ref = data["reference"]
    if "file" not in ref:
        return data
    if ref["kind"] != "waypoints":
        raise ScenarioError(f"{path}: [reference] file is a waypoint file, for kind = \"waypoints\" only; got "
                            f"kind = {ref['kind']!r}")
    both = sorted(k for k in ("points", "times") if k in ref)
    if both:
        raise ScenarioError(f"{path}: [reference] file gives the waypoints; drop {' and '.join(both)} (or the file)")
    f = Path(ref["file"]).expanduser()
    if not f.is_absolute():
        f = Path(path).parent / f
    try:
        w = load_waypoints(f, total_time=ref.get("total_time"), r=ref.get("r"))
    except InvalidInputError as exc:
        raise ScenarioError(f"{path}: [reference] file = {ref['file']!r}: {exc}") from None
    except (ValueError, TypeError, IndexError, KeyError, OSError) as exc:
        raise ScenarioError(f"{path}: [reference] file = {ref['file']!r}: cannot read it: "
                            f"{type(exc).__name__}: {exc}") from None
    del w  # read to check it; built again by Scenario.reference()
    return {**data, "reference": {**ref, "file": str(f.resolve())}}


def _check_size(path, data):
    """The run's recorded samples must fit in memory (at most ``hierlin.sim.api.MAX_SAMPLES``)."""
    run, plant = data["run"], data.get("plant", {})
    t_end = float(run["t_end"])
    if "control_rate" in plant:
        n, how = t_end * float(plant["control_rate"]), "run.t_end * plant.control_rate"
        fix = "shorten run.t_end or lower plant.control_rate"
    else:
        dt = float(run.get("dt", 0.01))
        n, how = t_end / dt, "run.t_end / run.dt" + ("" if "dt" in run else " (dt = 0.01 s by default)")
        fix = "shorten run.t_end or raise run.dt"
    if n + 1 > MAX_SAMPLES:
        size = (n + 1) * 8 * 19
        raise ScenarioError(f"{path}: {how} = {n:.3g} samples to record (the state alone {_bytes(size)}); at most "
                            f"{MAX_SAMPLES:,}: {fix}")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if n < 1024:
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} ZiB"


def _check_controller_and_rate(path, data):
    """The controller's options and the runs that need a control rate, before anything is built:
    a controller kind built for a rate (``"sampled-data"``), the MuJoCo plant and a delay need
    ``plant.control_rate``."""
    c = data.get("controller", {})
    spec = controller_kind(c.get("kind", "hierarchical"))
    extra = sorted(k for k in c if k != "kind" and k not in spec.options)
    if extra:
        raise ScenarioError(f"{path}: [controller] kind = {spec.name!r} takes no {' or '.join(extra)}; its keys "
                            f"are {['kind', *spec.options]}")
    plant = data.get("plant", {})
    if "control_rate" in plant:
        return
    why = [f"[{t}] acts under sample-and-hold" for t in ("limits", "noise", "disturbance") if t in data]
    if spec.needs_rate:
        why.append(f"controller.kind = {spec.name!r} is built for a control rate")
    if plant.get("kind") == "mujoco":
        why.append('plant.kind = "mujoco" runs under sample-and-hold')
    if plant.get("delay"):
        why.append("plant.delay is counted in control periods")
    if why:
        raise ScenarioError(f"{path}: missing plant.control_rate (Hz): {'; '.join(why)}")


@dataclass(frozen=True)
class ScenarioRun:
    """What :func:`scenario_run` did: the result, its key numbers
    (:func:`hierlin.sim.result.result_metrics`), the files it wrote, in order, and its start in
    words (:func:`hierlin.studies.factories.describe_start`)."""

    result: object
    metrics: dict
    files: tuple
    start: str = ""


def _output_names(write_csv: bool) -> list:
    names = ["result.npz", "result.json"]
    if write_csv:
        names += ["result.csv"] + (["result.parquet"] if parquet_available() else [])
    return names


def scenario_run(path, out, *, csv: bool | None = None, force: bool = False) -> ScenarioRun:
    """Run a scenario file and write into ``out``: ``result.npz`` (t, x, u, h, tension, dets),
    ``result.json`` (the scenario, the status, the key metrics, every setting) and, with
    ``csv``, ``result.csv`` (named columns, ``docs/results.md``) and ``result.parquet`` where
    pyarrow is installed.

    Parameters
    ----------
    path : str or path
        The scenario file.
    out : str or path
        The output folder, checked before anything is built or run
        (:func:`hierlin._util.check_output_dir`).
    csv : bool, optional
        Write the tables (default: the file's ``[output] csv``).
    force : bool
        Overwrite result files that exist.

    Returns
    -------
    ScenarioRun
    """
    sc = load_scenario(path)
    write_csv = sc.data.get("output", {}).get("csv", False) if csv is None else csv
    out = check_output_dir(out, names=_output_names(write_csv), force=force)
    model, ctrl, x0, kw = sc.build()
    try:
        res = fly(model, ctrl, x0, **kw)
    except InvalidInputError as exc:
        raise ScenarioError(f"{sc.path}: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    ref = getattr(ctrl, "reference", None)
    metrics = result_metrics(res, ref)
    files = [save_npz_atomic(out / "result.npz", t=res.t, x=res.x, u=res.u, h=res.h, tension=res.tension,
                             dets=res.dets)]
    meta = {"scenario": sc.data, "scenario_file": sc.path, "status": res.status.value,
            "message": res.message, "t_final": res.t_final, "metrics": metrics, "settings": res.settings,
            "max_abs_h_minus_L": None if res.max_deviation is None else res.max_deviation.tolist(),
            "columns": list(result_columns(res, ref)) if write_csv else None}
    files.append(write_json_atomic(out / "result.json", meta, default=str))
    if write_csv:
        files += write_result_tables(res, out, ref)
    return ScenarioRun(result=res, metrics=metrics, files=tuple(files), start=describe_start(x0, ref, sc.params()))


def run_scenario(path, out, *, csv: bool | None = None, force: bool = False):
    """Run a scenario file and write its files (:func:`scenario_run`); returns the
    :class:`~hierlin.sim.result.SimulationResult`.

    Parameters
    ----------
    path : str or path
        The scenario file.
    out : str or path
        The output folder.
    csv : bool, optional
        Write ``result.csv`` (and ``result.parquet``; default: the file's ``[output] csv``).
    force : bool
        Overwrite result files that exist.

    Returns
    -------
    SimulationResult
    """
    return scenario_run(path, out, csv=csv, force=force).result
