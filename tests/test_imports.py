"""The package's import graph goes one way: its rooms (subpackages and top-level modules) are
layers, each importing only from the rooms below it (:data:`LAYERS`, so no two rooms import each
other); no cycles (deferred imports included), no module takes another module's private names,
and the package's own modules are imported at the top of a module (only heavy optional
dependencies are imported late). The laws and the loops (control/, sim/) name the parts of the
state they slice (``x[X_L]``, not ``x[7:10]``)."""

import ast
import io
import tokenize
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "hierlin"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules():
    return {_module_name(p): p for p in PKG.rglob("*.py")}


MODULES = _modules()


def _resolve(mod: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".")
    if not MODULES[mod].name == "__init__.py":
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(mod: str):
    """(target module, imported names, line, at top level?) of every hierlin import."""
    tree = ast.parse(MODULES[mod].read_text())
    top = set(map(id, tree.body))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _resolve(mod, node)
            if target.split(".")[0] != "hierlin":
                continue
            names = [a.name for a in node.names]
            # "from hierlin.pkg import mod" imports a module
            subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
            for t in subs or [target]:
                out.append((t, [] if subs else names, node.lineno, id(node) in top))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "hierlin":
                    out.append((a.name, [], node.lineno, id(node) in top))
    return out


def _graph():
    g = {}
    for mod in MODULES:
        g[mod] = {t for t, _, _, _ in _imports(mod) if t in MODULES and t != mod}
    return g


#: The rooms from the bottom up: a module imports from its own room or from one below it. Data
#: and the model at the bottom (the input box ``quadload.actuation``, the flight envelope
#: ``quadload.envelope``), numerics and code generation above them, then the laws, the vehicles
#: (which carry their laws), the loops, the plots, the studies, the environments, the command
#: line. The package root re-exports from every room.
LAYERS = ("_version", "_moved", "errors", "status", "_util", "constraints", "engine", "references", "quadload", "codegen",
          "control", "vehicles", "sim", "plots", "studies", "envs", "cli", "__main__")


def _room(mod: str) -> str:
    parts = mod.split(".")
    return "hierlin" if len(parts) == 1 else parts[1]


def test_rooms_are_layers():
    rank = {r: i for i, r in enumerate(LAYERS)}
    unranked = sorted({_room(m) for m in MODULES} - set(rank) - {"hierlin"})
    assert not unranked, f"rooms without a place in LAYERS: {unranked}"
    up = []
    for mod in MODULES:
        room = _room(mod)
        if room == "hierlin":
            continue
        for target, _, line, _ in _imports(mod):
            there = _room(target)
            if there != room and (there == "hierlin" or rank[there] > rank[room]):
                up.append(f"{MODULES[mod].relative_to(PKG)}:{line} ({room}) imports {target} ({there}), a room above")
    assert not up, "\n".join(up)


#: Reads of another object's private attribute that are allowed, each with its reason: argparse's
#: documented way to adapt its help is a HelpFormatter subclass overriding its private hooks.
PRIVATE_READS_ALLOWED = {("cli.py", "_SubParsersAction"), ("cli.py", "_get_help_string")}


def _private_reads(tree, rel):
    """``obj._name`` where obj is neither self nor cls (another object's private attribute)."""
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Attribute) and n.attr.startswith("_") and not n.attr.startswith("__") \
                and not (isinstance(n.value, ast.Name) and n.value.id in ("self", "cls")):
            if (rel, n.attr) not in PRIVATE_READS_ALLOWED:
                out.append(f"{rel}:{n.lineno} reads .{n.attr}")
    return out


def test_no_module_reads_another_objects_private_attributes():
    """What another object needs is its public API (a plan, a property, a method): no
    ``other._name`` anywhere in the package (super()'s hooks of argparse excepted)."""
    bad = []
    for path in MODULES.values():
        rel = str(path.relative_to(PKG))
        bad += _private_reads(ast.parse(path.read_text()), rel)
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    g = _graph()
    # the package __init__ re-exports; its submodules must never import it back
    for mod, targets in g.items():
        if mod != "hierlin":
            assert "hierlin" not in targets, f"{mod} imports the package root (a cycle through __init__)"
    color, stack, cycles = {}, [], []

    def visit(m):
        color[m] = 1
        stack.append(m)
        for t in g[m]:
            if t == "hierlin":
                continue
            if color.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in color:
                visit(t)
        stack.pop()
        color[m] = 2

    for m in g:
        if m not in color:
            visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_private_names_across_modules():
    bad = []
    for mod in MODULES:
        for target, names, line, _ in _imports(mod):
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{MODULES[mod].relative_to(PKG)}:{line} takes {target}.{n}")
    assert not bad, "\n".join(bad)


def test_own_modules_are_imported_at_the_top():
    late = []
    for mod in MODULES:
        for target, _, line, at_top in _imports(mod):
            if not at_top:
                late.append(f"{MODULES[mod].relative_to(PKG)}:{line} imports {target} inside a function")
    assert not late, "\n".join(late)


def test_the_checker_sees_a_cycle_and_a_private_import(tmp_path, monkeypatch):
    """The checks above can fail: a planted cycle and a planted private import are found."""
    pkg = tmp_path / "hierlin"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from hierlin.b import _hidden\n")
    (pkg / "b.py").write_text("def f():\n    from hierlin import a\n")
    mods = {"hierlin": pkg / "__init__.py", "hierlin.a": pkg / "a.py", "hierlin.b": pkg / "b.py"}
    monkeypatch.setattr(__import__(__name__), "MODULES", mods)
    monkeypatch.setattr(__import__(__name__), "PKG", pkg)
    with pytest.raises(AssertionError, match="cycle"):
        test_no_import_cycles()
    with pytest.raises(AssertionError, match="_hidden"):
        test_no_private_names_across_modules()
    with pytest.raises(AssertionError, match="inside a function"):
        test_own_modules_are_imported_at_the_top()


def test_the_checker_sees_a_private_read():
    tree = ast.parse("def f(law, self):\n    return law._P1 + self._mine + np.pi\n")
    assert _private_reads(tree, "codegen/x.py") == ["codegen/x.py:2 reads ._P1"]


def test_the_checker_sees_an_import_from_a_room_above(tmp_path, monkeypatch):
    """A planted import of sim from control (a room above it) is found; one of control from sim
    is not."""
    pkg = tmp_path / "hierlin"
    for room in ("control", "sim"):
        (pkg / room).mkdir(parents=True)
        (pkg / room / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "control" / "law.py").write_text("from hierlin.sim.loop import run\n")
    (pkg / "sim" / "loop.py").write_text("from hierlin.control.law import f\n")
    mods = {"hierlin": pkg / "__init__.py", "hierlin.control": pkg / "control" / "__init__.py",
            "hierlin.sim": pkg / "sim" / "__init__.py", "hierlin.control.law": pkg / "control" / "law.py",
            "hierlin.sim.loop": pkg / "sim" / "loop.py"}
    monkeypatch.setattr(__import__(__name__), "MODULES", mods)
    monkeypatch.setattr(__import__(__name__), "PKG", pkg)
    with pytest.raises(AssertionError) as info:
        test_rooms_are_layers()
    assert "control/law.py:1 (control) imports hierlin.sim.loop (sim), a room above" in str(info.value)
    assert "loop.py" not in str(info.value)


#: The most bare integer slices (x[13:16], X[:, 7:9] ...) control/ and sim/ may keep, each with a
#: comment on its line saying why it is not a named one (the state's QUAT ... OMEGA, CABLE_XY,
#: MOMENTS, F_LOAD in hierlin.quadload.state, the free state's in hierlin.quadload.slack, the
#: flat outputs' FLAT_POSITION, MuJoCo's QPOS_... in hierlin.sim.mujoco). Counted as
#: shared/tools/structure.py counts them: a subscript with a slice of integer constants whose
#: upper bound is at most 19 and whose width is 1 to 4.
BARE_SLICES_ALLOWED = 20


def _is_bare_slice(node) -> bool:
    return isinstance(node, ast.Slice) and isinstance(node.lower, ast.Constant) \
        and isinstance(node.upper, ast.Constant) and isinstance(node.lower.value, int) \
        and isinstance(node.upper.value, int) and node.upper.value <= 19 \
        and node.upper.value - node.lower.value in (1, 2, 3, 4)


def _bare_slices(source: str, rel: str) -> list:
    """(``rel:line``, has a comment on the slice's line?) of each subscript with a bare slice."""
    comments = {tok.start[0] for tok in tokenize.generate_tokens(io.StringIO(source).readline)
                if tok.type == tokenize.COMMENT}
    out = []
    for n in ast.walk(ast.parse(source)):
        if isinstance(n, ast.Subscript):
            items = n.slice.elts if isinstance(n.slice, ast.Tuple) else [n.slice]
            bare = next((it for it in items if _is_bare_slice(it)), None)
            if bare is not None:
                out.append((bare.lineno, bare.lineno in comments))
    return [(f"{rel}:{line}", commented) for line, commented in sorted(out)]


def test_state_slices_are_named():
    """control/ and sim/ slice the state with its named slices; at most
    :data:`BARE_SLICES_ALLOWED` bare ones remain, each with a comment saying why."""
    found = []
    for path in MODULES.values():
        rel = path.relative_to(PKG)
        if rel.parts[0] in ("control", "sim"):
            found += _bare_slices(path.read_text(), str(rel))
    uncommented = [where for where, commented in found if not commented]
    assert not uncommented, ("bare slices without a comment saying why (name them: hierlin.quadload.state's "
                             "QUAT, X_L, CABLE ...): " + ", ".join(uncommented))
    assert len(found) <= BARE_SLICES_ALLOWED, (f"{len(found)} bare slices in control/ and sim/, more than "
                                               f"{BARE_SLICES_ALLOWED}: " + ", ".join(w for w, _ in found))


def test_the_checker_sees_a_bare_slice():
    """A planted x[13:16] is found (and seen uncommented); a named slice, x[:19] and x[0:19] are
    not bare slices; a commented one is found as commented."""
    source = ("def f(x, X, u):\n    p = x[13:16]\n    w = x[OMEGA] + x[:19] + x[0:19]\n"
              "    m = u[1:4]  # why\n    return X[:, 7:9]\n")
    assert _bare_slices(source, "sim/x.py") == [("sim/x.py:2", False), ("sim/x.py:4", True),
                                                ("sim/x.py:5", False)]


def _concrete_classes() -> set:
    """The classes defined in the rooms of the laws and the vehicles (control/, quadload/,
    vehicles/): the loops must not switch on any of them."""
    out = set()
    for path in MODULES.values():
        if path.relative_to(PKG).parts[0] in ("control", "quadload", "vehicles"):
            out |= {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)}
    return out


def _names(node) -> set:
    if isinstance(node, ast.Tuple):
        return set().union(*(_names(e) for e in node.elts)) if node.elts else set()
    if isinstance(node, ast.BinOp):  # A | B
        return _names(node.left) | _names(node.right)
    if isinstance(node, ast.Name):
        return {node.id}
    if isinstance(node, ast.Attribute):
        return {node.attr}
    return set()


def _class_switches(source: str, rel: str, concrete: set) -> list:
    """isinstance / issubclass / ``type(x) is C`` naming a class of ``concrete``, and any
    comparison of a class name (``__name__``, ``__qualname__``) or read of ``__class__``."""
    out = []
    for n in ast.walk(ast.parse(source)):
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in ("isinstance", "issubclass") \
                and len(n.args) == 2 and _names(n.args[1]) & concrete:
            out.append(f"{rel}:{n.lineno} {n.func.id}(..., {'/'.join(sorted(_names(n.args[1]) & concrete))})")
        elif isinstance(n, ast.Compare) and isinstance(n.left, ast.Call) and isinstance(n.left.func, ast.Name) \
                and n.left.func.id == "type" and any(_names(c) & concrete for c in n.comparators):
            out.append(f"{rel}:{n.lineno} type(...) is a concrete class")
        elif isinstance(n, ast.Compare) and any(isinstance(x, ast.Attribute) and x.attr in ("__name__", "__qualname__")
                                                 for x in ast.walk(n)):
            out.append(f"{rel}:{n.lineno} compares a class name")
        elif isinstance(n, ast.Attribute) and n.attr == "__class__":
            out.append(f"{rel}:{n.lineno} reads __class__")
    return out


def test_the_loops_switch_on_no_law_or_vehicle_class():
    """sim/ reads a law and a plant through their declarations (Sampling, FlightKernel,
    PlantCForm, ``hybrid``: hierlin.control.protocols, docs/contracts.md), never through
    their classes: no isinstance, issubclass or ``type(x) is`` naming a class of control/,
    quadload/ or vehicles/, no class-name comparison, no ``__class__``."""
    concrete = _concrete_classes()
    bad = []
    for path in MODULES.values():
        rel = path.relative_to(PKG)
        if rel.parts[0] == "sim":
            bad += _class_switches(path.read_text(), str(rel), concrete)
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_class_switch():
    source = ("def f(c, p):\n    if isinstance(c, (Foo, Bar)):\n        return 1\n    if type(p) is Baz:\n"
              "        return 2\n    if isinstance(c, A | Foo):\n        return 3\n"
              "    if type(c).__name__ == 'X':\n        return 4\n    return isinstance(c, int)\n")
    found = _class_switches(source, "sim/x.py", {"Foo", "Baz"})
    assert [f.split()[0] for f in found] == ["sim/x.py:2", "sim/x.py:4", "sim/x.py:6", "sim/x.py:8"]


def test_old_import_paths_are_deprecated_aliases():
    """The modules that moved into subpackages import from their old paths for one minor
    release, with a DeprecationWarning naming the new home, and give the same objects."""
    import importlib
    import sys
    import warnings

    from hierlin._moved import MOVED

    for old, new in MOVED.items():
        sys.modules.pop(old, None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            alias = importlib.import_module(old)
        assert [str(w.message).split(":")[0] for w in caught if w.category is DeprecationWarning] == \
            [f"{old} moved to {new}"], old
        target = importlib.import_module(new)
        for name in getattr(target, "__all__", ())[:3]:
            assert getattr(alias, name) is getattr(target, name)
    import hierlin as hl
    from hierlin.state import StateView  # noqa: F401  (the old spelling works)
    assert callable(hl.simulate) and callable(hl.certify)  # not shadowed by a module
