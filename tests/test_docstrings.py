"""Every public callable has a numpydoc docstring whose ``Parameters`` section has an entry
``name : type`` (or ``name``) for each of its parameters (python-control's docstring test, in
small). The sections are parsed, not searched: a parameter named only in the prose, or under
another heading, does not count, and an entry for a parameter that does not exist is stale."""
import inspect
import re

import pytest

import hierlin as hl

PUBLIC = [getattr(hl, n) for n in hl.__all__ if callable(getattr(hl, n)) and not n.startswith("_")
          and not isinstance(getattr(hl, n), type) or (isinstance(getattr(hl, n), type)
                                                       and not issubclass(getattr(hl, n), BaseException))]

#: Sections whose entries document parameters: a class's fields may be its Attributes.
FUNCTION_SECTIONS = ("Parameters", "Other Parameters")
CLASS_SECTIONS = FUNCTION_SECTIONS + ("Attributes",)


def _params(obj):
    target = obj.__init__ if isinstance(obj, type) else obj
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return []
    return [p for p in sig.parameters if p not in ("self", "cls") and not p.startswith("_")
            and sig.parameters[p].kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)]


def numpydoc_sections(doc: str) -> dict:
    """{heading: [lines]} of a cleaned docstring: a heading is a line followed by a line of
    dashes as long as it; a section runs to the next heading."""
    lines = doc.splitlines()
    heads = [i for i in range(len(lines) - 1)
             if lines[i].strip() and re.fullmatch(r"-{3,}", lines[i + 1].strip())
             and len(lines[i + 1].strip()) == len(lines[i].strip())]
    sections = {}
    for k, i in enumerate(heads):
        end = heads[k + 1] if k + 1 < len(heads) else len(lines)
        sections.setdefault(lines[i].strip(), []).extend(lines[i + 2:end])
    return sections


def documented_names(lines: list) -> list:
    """The names of a section's entries: its lines at the section's own indentation (the
    descriptions are indented further), ``a, b : float`` naming two, ``*args``/``**kwargs``."""
    entries = [ln for ln in lines if ln.strip()]
    if not entries:
        return []
    base = min(len(ln) - len(ln.lstrip()) for ln in entries)
    names = []
    for ln in entries:
        if len(ln) - len(ln.lstrip()) != base:
            continue
        head = ln.strip().split(" : ", 1)[0] if " : " in ln else ln.strip().rstrip(":")
        for name in head.split(","):
            name = name.strip().lstrip("*")
            assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name), f"not a numpydoc entry: {ln.strip()!r}"
            names.append(name)
    return names


def _documented(obj):
    """(names documented, names documented under Parameters only) for obj (and its __init__)."""
    docs = [inspect.getdoc(obj) or ""]
    if isinstance(obj, type) and obj.__init__ is not object.__init__:
        docs.append(inspect.getdoc(obj.__init__) or "")
    wanted = CLASS_SECTIONS if isinstance(obj, type) else FUNCTION_SECTIONS
    names, parameters = [], []
    for doc in docs:
        for heading, lines in numpydoc_sections(doc).items():
            if heading in wanted:
                names += documented_names(lines)
            if heading in FUNCTION_SECTIONS:
                parameters += documented_names(lines)
    return names, parameters


def test_the_parser_reads_numpydoc():
    doc = inspect.cleandoc('''Summary mentioning alpha.

    Parameters
    ----------
    x : float
        The x, not beta : int.
    m_L, l : float
        Two at once.
    *args
    flag

    Returns
    -------
    gamma : float
    ''')
    sections = numpydoc_sections(doc)
    assert sorted(sections) == ["Parameters", "Returns"]
    assert documented_names(sections["Parameters"]) == ["x", "m_L", "l", "args", "flag"]
    assert "alpha" not in documented_names(sections["Parameters"])  # prose does not count


def test_enough_public_api_is_checked():
    assert len(PUBLIC) >= 35 and sum(len(_params(o)) for o in PUBLIC) >= 150


@pytest.mark.parametrize("obj", PUBLIC, ids=lambda o: getattr(o, "__name__", str(o)))
def test_public_callable_documents_its_parameters(obj):
    doc = inspect.getdoc(obj) or ""
    assert doc.strip(), f"{obj.__name__} has no docstring"
    names, parameters = _documented(obj)
    missing = [p for p in _params(obj) if p not in names]
    assert not missing, f"{obj.__name__}: parameters without a numpydoc entry: {missing}"
    if not isinstance(obj, type):
        sig = inspect.signature(obj).parameters
        stale = [n for n in parameters if n not in sig]
        assert not stale, f"{obj.__name__}: documented parameters it does not take: {stale}"


#: What a measurement looks like in prose: a time per call, a speed-up, a share of Monte Carlo
#: flights, a "(measured: ...)" aside. Measurements belong in docs/ and benchmarks/ (with the
#: machine and the command that reproduces them), not in the code's docstrings and comments,
#: where they go stale unseen (issue 25).
MEASUREMENT = re.compile(r"\d\s?(µs|ns)\b|\d+\s?x faster|\d\s?% of [\d,]+ (Monte Carlo )?flights"
                         r"|\((measured|tracemalloc measured)[,:]|\bmeasured: \d")


def _code_text(path):
    """The docstrings and comments of a module, with their line numbers."""
    import ast
    import io
    import tokenize

    src = path.read_text(encoding="utf-8")
    out = []
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                first = node.body[0].lineno
                out += [(first + i, line) for i, line in enumerate(doc.splitlines())]
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            out.append((tok.start[0], tok.string))
    return out


def test_no_measurements_in_the_code():
    """No docstring or comment of the package states a measurement (MEASUREMENT): the numbers
    live in docs/ and benchmarks/, which say how they were measured."""
    from pathlib import Path

    root = Path(hl.__file__).parent
    found = [f"{p.relative_to(root)}:{n}: {line.strip()}" for p in sorted(root.rglob("*.py"))
             for n, line in _code_text(p) if MEASUREMENT.search(line)]
    assert not found, "\n".join(found)
    assert MEASUREMENT.search("the call takes 0.57 µs") and MEASUREMENT.search("(measured: 0.05 s for 3)")
    assert not MEASUREMENT.search("the measured state x (19,)")
