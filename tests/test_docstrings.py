"""Every public callable has a docstring that names each of its parameters (python-control's
docstring test, in small)."""
import inspect

import pytest

import hierlin as hl

PUBLIC = [getattr(hl, n) for n in hl.__all__ if callable(getattr(hl, n)) and not n.startswith("_")
          and not isinstance(getattr(hl, n), type) or (isinstance(getattr(hl, n), type)
                                                       and not issubclass(getattr(hl, n), BaseException))]


def _params(obj):
    target = obj.__init__ if isinstance(obj, type) else obj
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return []
    return [p for p in sig.parameters if p not in ("self", "cls") and not p.startswith("_")
            and sig.parameters[p].kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)]


@pytest.mark.parametrize("obj", PUBLIC, ids=lambda o: getattr(o, "__name__", str(o)))
def test_public_callable_documents_its_parameters(obj):
    doc = inspect.getdoc(obj) or ""
    if isinstance(obj, type):
        doc += "\n" + (inspect.getdoc(obj.__init__) or "")
    assert doc.strip(), f"{obj.__name__} has no docstring"
    missing = [p for p in _params(obj) if p not in doc]
    assert not missing, f"{obj.__name__}: undocumented parameters {missing}"
