"""The table from names to reference classes: one name per shipped reference, its parameters the
keyword arguments of its class. Owned here, with the references, so that every layer above
(the plots' reader of a run folder, the studies' factories, the command line) builds a reference
by name the same way; :mod:`hierlin.studies.factories` re-exports it.

Reference kinds (:data:`REFERENCE_KINDS`): ``"saddle"``, ``"hover"`` (:mod:`hierlin.references.base`),
``"circle"``, ``"figure8"``, ``"step"``, ``"waypoints"`` (:mod:`hierlin.references.trajectories`).
"""

from __future__ import annotations

import inspect

from hierlin.errors import InvalidInputError
from hierlin.references.base import Hover, Saddle
from hierlin.references.trajectories import Circle, FigureEight, Step, Waypoints

__all__ = ["REFERENCE_KINDS", "make_reference", "reference_parameters"]

_REFERENCES = {"saddle": Saddle, "circle": Circle, "figure8": FigureEight, "hover": Hover,
               "step": Step, "waypoints": Waypoints}

#: The reference names.
REFERENCE_KINDS = tuple(_REFERENCES)


def reference_parameters(kind) -> tuple:
    """The parameter names of a reference kind (the keyword arguments of its class).

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCE_KINDS`.

    Returns
    -------
    tuple of str
    """
    return tuple(name for name, _ in _reference_signature(kind))


def _reference_signature(kind):
    if not isinstance(kind, str) or kind not in _REFERENCES:
        raise InvalidInputError(f"reference kind must be one of {list(REFERENCE_KINDS)}; got kind = {kind!r}")
    return [(name, p) for name, p in inspect.signature(_REFERENCES[kind]).parameters.items()
            if not name.startswith("_")]


def _as_tuples(value):
    """Lists (from TOML or JSON) as tuples, nested lists as tuples of tuples."""
    if isinstance(value, (list, tuple)):
        return tuple(_as_tuples(v) for v in value)
    return value


def make_reference(kind, **params):
    """Build the reference called ``kind``.

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCE_KINDS`.
    **params
        Keyword arguments of its class (:func:`reference_parameters`); lists are passed as
        tuples (``center=[0, 1]``, ``points=[[0, 0, 0], [1, 0, 0]]``).

    Returns
    -------
    Reference

    Raises
    ------
    InvalidInputError
        An unknown kind, a parameter the kind does not take, a missing required one, or a
        value its class refuses.

    Examples
    --------
    >>> from hierlin.references.kinds import make_reference
    >>> make_reference("circle", period=8.0, radius=1.5).radius
    1.5
    """
    sig = _reference_signature(kind)
    names = [name for name, _ in sig]
    unknown = sorted(set(params) - set(names))
    if unknown:
        raise InvalidInputError(f"reference kind {kind!r} takes {names}; got also {unknown}")
    missing = [name for name, p in sig if p.default is inspect.Parameter.empty and name not in params]
    if missing:
        raise InvalidInputError(f"reference kind {kind!r} needs {missing}")
    try:
        return _REFERENCES[kind](**{k: _as_tuples(v) for k, v in params.items()})
    except InvalidInputError:
        raise
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"reference kind {kind!r}: {exc}") from None
