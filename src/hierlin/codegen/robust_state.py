"""The robust law's state, written once: a versioned schema of named fields (C type, shape,
meaning) from which the other forms are generated —

* the C struct of the law's export (``struct {name}_robust_state`` in ``{name}.h``:
  :func:`c_struct`, with the float type a parameter of the generator),
* the flat float64 form the extension dumps and loads (``robust_glue.c``'s ``rg_flat``:
  :func:`c_flat_body`, :func:`flat_size`), and
* the Python view of that flat form, by name (:func:`unflatten`, :func:`flatten`), which
  :class:`~hierlin.codegen.robust_kernel.CompiledRobustStep` turns into the law's state as
  plain data.

The rings' lengths are symbols: ``W`` (the estimate's measurements, ``observer_window``) and
``H`` (the held inputs, ``observer_window + delay_periods + 2``), fixed per law. A field's
position in the struct is its position here; the flat form lists the fields in the same order,
each row-major, ints as doubles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["STATE_VERSION", "Field", "FIELDS", "SNAPSHOT_VECTORS", "ring_lengths", "field", "c_struct", "c_flat_body",
           "flat_size", "unflatten", "flatten"]

#: Bump when a field is added, removed, reordered or retyped (the extension's cache key has it).
STATE_VERSION = 1


@dataclass(frozen=True)
class Field:
    """One member of the state: its C name, its type (``"real"``: the generator's float type;
    ``"int"``, ``"long"``), its shape (numbers, or ``"W"``/``"H"`` for the rings' lengths) and
    what it holds."""

    name: str
    kind: str
    shape: tuple
    about: str

    def dims(self, W: int, H: int) -> tuple:
        """The shape with the rings' lengths filled in."""
        return tuple({"W": W, "H": H}.get(d, d) for d in self.shape)

    def size(self, W: int, H: int) -> int:
        return int(np.prod(self.dims(W, H), dtype=int))


FIELDS = (
    Field("z", "real", (4,), "the integrals of h1..h4 (m s, rad s)"),
    Field("integrating", "int", (4,), "which chains integrate (window and hysteresis)"),
    Field("d_hat", "real", (4,), "the estimates of the chains' inputs"),
    Field("c_hat", "real", (16,), "the corrections of the chain entries (the kernel's xi layout)"),
    Field("dc", "real", (16,), "the filtered rates of change of the corrections"),
    Field("h_prev", "real", (4,), "h at the last instant"),
    Field("x_filtered", "real", (19,), "the measurement the law used at the last instant (filtered)"),
    Field("dets", "real", (2,), "beta1 and det beta2 of the law at the last instant's state"),
    Field("t_prev", "real", (), "the last instant (s)"),
    Field("t0", "real", (), "the first instant of the present run of periods (s)"),
    Field("n_updates", "long", (), "the estimate's updates so far"),
    Field("n", "long", (), "the instants of the present run of periods"),
    Field("gaps", "long", (), "the runs of periods restarted by an instant out of step"),
    Field("started", "int", (), "1 after the first instant"),
    Field("n_meas", "int", (), "the measurements held: a ring of W"),
    Field("meas_first", "int", (), "the ring's oldest slot"),
    Field("meas_t", "real", ("W",), "the instants the measurements were taken (s)"),
    Field("meas_y", "real", ("W", 19), "the measurements (filtered)"),
    Field("meas_c", "real", ("W", 16), "the corrections when each was taken"),
    Field("n_inputs", "int", (), "the held inputs: a ring of H"),
    Field("inputs_first", "int", (), "the ring's oldest slot"),
    Field("input_t", "real", ("H",), "the instants the inputs were held from (s)"),
    Field("input_u", "real", ("H", 4), "the inputs the predictions hold (with what they add)"),
    Field("input_dhat", "real", ("H", 4), "the estimates each input held (input_u: their cancellation taken out)"),
)

_C_TYPES = {"int": "int", "long": "long"}

#: The law's snapshot (``RobustController.snapshot()``, ``CompiledRobustStep.read()``) names the
#: schema's vector fields so (snapshot key -> field); its other keys are the scalar fields'
#: names (``t_prev``, ``t0``, ``n_updates``, ``n``, ``gaps``) and the two rings, ``meas`` and
#: ``inputs``, as lists oldest first.
SNAPSHOT_VECTORS = {"z": "z", "on": "integrating", "dhat": "d_hat", "c": "c_hat", "dc": "dc",
                    "h_prev": "h_prev", "x_used": "x_filtered"}


def ring_lengths(observer_window: int, delay_periods: int) -> tuple:
    """(W, H): the measurements the estimate keeps and the held inputs the predictions need
    (the window, the delay's periods and two more)."""
    return int(observer_window), int(observer_window) + int(delay_periods) + 2


def field(name: str) -> Field:
    """The schema's field ``name``."""
    for f in FIELDS:
        if f.name == name:
            return f
    raise KeyError(name)


def c_struct(name: str, W: int, H: int, real: str = "double") -> str:
    """The C declaration ``struct {name}_robust_state {...};`` (one member per field, in order,
    each with its comment), the rings ``W`` and ``H`` long, ``real`` the float type."""
    lines = [f"struct {name}_robust_state {{"]
    for f in FIELDS:
        ctype = real if f.kind == "real" else _C_TYPES[f.kind]
        dims = "".join(f"[{d}]" for d in f.dims(W, H))
        lines.append(f"    {ctype} {f.name}{dims};  /* {f.about} */")
    lines.append("};")
    return "\n".join(lines)


def c_flat_body(ring_w: str = "RB_W", ring_h: str = "RB_HIST") -> str:
    """The statements of ``rg_flat(s, a, to)`` (robust_glue.c): every field in order, row-major,
    through its macro (``RG_D`` a real, ``RG_I`` an int, ``RG_L`` a long), the rings' lengths the
    C macros ``ring_w`` and ``ring_h``."""
    macro = {"real": "RG_D", "int": "RG_I", "long": "RG_L"}
    sym = {"W": ring_w, "H": ring_h}
    out = []
    for f in FIELDS:
        m = macro[f.kind]
        if not f.shape:
            out.append(f"    {m}(s->{f.name});")
            continue
        dims = [sym.get(d, str(d)) for d in f.shape]
        if len(dims) == 1:
            out.append(f"    for (i = 0; i < {dims[0]}; i++) {m}(s->{f.name}[i]);")
        else:
            inner = dims[1]
            out.append(f"    for (i = 0; i < {dims[0]} * {inner}; i++) {m}(s->{f.name}[i / {inner}][i % {inner}]);")
    return "\n".join(out)


def flat_size(W: int, H: int) -> int:
    """Entries of the flat form."""
    return sum(f.size(W, H) for f in FIELDS)


def c_flat_size(ring_w: str = "RB_W", ring_h: str = "RB_HIST") -> str:
    """:func:`flat_size` as a C expression of the rings' macros."""
    fixed = sum(f.size(0, 0) for f in FIELDS if "W" not in f.shape and "H" not in f.shape)
    per_w = sum(f.size(1, 1) for f in FIELDS if "W" in f.shape)
    per_h = sum(f.size(1, 1) for f in FIELDS if "H" in f.shape)
    return f"({fixed} + {per_w} * {ring_w} + {per_h} * {ring_h})"


def unflatten(a: np.ndarray, W: int, H: int) -> dict:
    """{field name: its value} of a flat form: arrays (copies, of their shapes; ints as ints)
    and, for a scalar field, a float or an int."""
    if a.shape != (flat_size(W, H),):
        raise ValueError(f"a flat robust state of window {W} and history {H} has {flat_size(W, H)} entries; "
                         f"got shape {a.shape}")
    out, k = {}, 0
    for f in FIELDS:
        n = f.size(W, H)
        v = a[k:k + n].reshape(f.dims(W, H))
        k += n
        if f.kind != "real":
            v = v.astype(np.int64)
        out[f.name] = (float(v) if f.kind == "real" else int(v)) if not f.shape else v.copy()
    return out


def flatten(values: dict, W: int, H: int) -> np.ndarray:
    """The flat form of {field name: value}; a field not given is zero."""
    unknown = set(values) - {f.name for f in FIELDS}
    if unknown:
        raise ValueError(f"not fields of the robust state: {sorted(unknown)}")
    a, k = np.zeros(flat_size(W, H)), 0
    for f in FIELDS:
        n = f.size(W, H)
        if f.name in values:
            a[k:k + n] = np.broadcast_to(np.asarray(values[f.name], dtype=float), f.dims(W, H)).ravel()
        k += n
    return a
