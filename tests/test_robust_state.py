"""The robust law's state has one schema (hierlin.codegen.robust_state): the export's struct,
the extension's flat dump/load and the Python view are generated from it, and agree."""
import re

import numpy as np
import pytest

import hierlin as hl
from hierlin.codegen import robust_state as rs
from hierlin.codegen.build import compiler
from hierlin.codegen.robust_c import robust_c_sources

MODEL, SADDLE = hl.QuadLoad(), hl.Saddle(7.0)


def test_the_export_struct_is_the_schema_in_order():
    """Every field, in the schema's order, with its type and its rings' lengths, and nothing else."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, backend="python", observer_bandwidth=120.0,
                               observer_window=2, delay=0.02)
    header, _ = robust_c_sources(law, name="demo")
    body = header[header.index("struct demo_robust_state {"):]
    body = body[:body.index("};")]
    members = re.findall(r"^\s+(double|int|long) (\w+)((?:\[\d+\])*);", body, flags=re.M)
    W, H = 2, 2 + 2 + 2
    want = [({"real": "double"}.get(f.kind, f.kind), f.name, "".join(f"[{d}]" for d in f.dims(W, H)))
            for f in rs.FIELDS]
    assert members == want
    assert "float z[4];" in rs.c_struct("demo", W, H, real="float")   # the float type is the generator's


def test_flat_form_round_trips_by_name():
    W, H = 3, 7
    rng = np.random.default_rng(3)
    a = rng.normal(size=rs.flat_size(W, H))
    for f, k in zip(rs.FIELDS, np.cumsum([0] + [g.size(W, H) for g in rs.FIELDS])):
        if f.kind != "real":
            a[k:k + f.size(W, H)] = np.round(a[k:k + f.size(W, H)] * 10)   # ints as doubles
    v = rs.unflatten(a, W, H)
    assert v["meas_y"].shape == (W, 19) and v["input_u"].shape == (H, 4) and isinstance(v["n"], int)
    np.testing.assert_array_equal(rs.flatten(v, W, H), a)
    assert rs.flat_size(W, H) == eval(rs.c_flat_size("3", "7"))   # the C expression is the same size
    with pytest.raises(ValueError, match="not fields"):
        rs.flatten({"zz": 1.0}, W, H)
    with pytest.raises(ValueError, match="entries"):
        rs.unflatten(a[:-1], W, H)


@pytest.mark.skipif(compiler() is None, reason="needs a C compiler")
def test_the_extensions_dump_is_the_schemas_and_write_read_is_the_identity():
    """After a few steps the C state read through the schema, written back and read again is
    the same plain data, and the law flies on from it as from the state it had."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=120.0, delay=0.02, backend="compiled")
    x = hl.paper_initial_state()
    for k in range(5):
        law.control_unchecked(k / 100.0, x)
    assert law.backend == "compiled"
    st = law.snapshot()   # the C struct, dumped and read through the schema
    assert st["n"] == 5 and st["t_prev"] == 0.04 and len(st["meas"]) == 1 and len(st["inputs"]) == 5
    np.testing.assert_array_equal([t for t, *_ in st["inputs"]], [0.0, 0.01, 0.02, 0.03, 0.04])
    u_next = law.control_unchecked(0.05, x)
    law.restore(st)       # written back through the schema (the rings from their first slot)
    again = law.snapshot()
    for key in ("z", "on", "dhat", "c", "dc", "h_prev", "x_used"):
        np.testing.assert_array_equal(again[key], st[key])
    assert {k: again[k] for k in ("t_prev", "t0", "n", "n_updates", "gaps")} == \
        {k: st[k] for k in ("t_prev", "t0", "n", "n_updates", "gaps")}
    for (ta, ya, ca), (tb, yb, cb) in zip(again["meas"], st["meas"]):
        assert ta == tb and np.array_equal(ya, yb) and np.array_equal(ca, cb)
    np.testing.assert_array_equal(law.control_unchecked(0.05, x), u_next)


@pytest.mark.parametrize("backend", ["python", "compiled"] if compiler() is not None else ["python"])
def test_restore_refuses_a_snapshot_of_another_shape_naming_the_field(backend):
    """A snapshot of a law with a longer window, a field of the wrong size, a non-finite or
    non-integer entry, a missing key or ``law.state`` is refused on either backend, naming what
    is wrong, and the law is left as it was."""
    law = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=40.0, backend=backend)
    wide = hl.robust_controller(MODEL, SADDLE, 100.0, observer_bandwidth=40.0, observer_window=3, backend=backend)
    x = hl.paper_initial_state()
    for k in range(20):
        law.control_unchecked(k / 100.0, x)
        wide.control_unchecked(k / 100.0, x)
    before = law.snapshot()
    good = law.snapshot()
    bad = {"a wider law's": (wide.snapshot(), "at most 1 entries"),
           "z of 3": ({**good, "z": good["z"][:3]}, r"snapshot\['z'\] must be 4"),
           "x_used of 13": ({**good, "x_used": good["x_used"][:13]}, r"snapshot\['x_used'\] must be 19"),
           "n of 2.5": ({**good, "n": 2.5}, r"snapshot\['n'\] must be a whole number"),
           "on of 2": ({**good, "on": np.array([2, 0, 0, 0])}, "4 booleans"),
           "a NaN": ({**good, "c": np.full(16, np.nan)}, r"snapshot\['c'\] must be 16 finite"),
           "meas y of 10": ({**good, "meas": [(good["meas"][0][0], np.zeros(10), np.zeros(16))]}, r"meas\[0\]\[1\]"),
           "law.state": (law.state, "a summary, not a snapshot")}
    for what, (snap, match) in bad.items():
        with pytest.raises(hl.InvalidInputError, match=match):
            law.restore(snap)
    after = law.snapshot()
    assert all(np.array_equal(after[k], before[k]) for k in ("z", "c", "dc", "x_used"))
    assert after["n"] == before["n"] == 20
