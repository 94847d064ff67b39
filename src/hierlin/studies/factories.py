"""The one table from names to controllers (and, re-exported, the references' of
:mod:`hierlin.references.kinds`).

The command line (:mod:`hierlin.cli`), scenario files (:mod:`hierlin.studies.scenario`), the
comparison (:mod:`hierlin.studies.compare`) and the Monte Carlo study
(:mod:`hierlin.studies.montecarlo`) build their controllers and references here and nowhere
else, so a name means the same thing everywhere and a new kind is added in one place.

Controller kinds (:data:`CONTROLLER_KINDS`)
    ``"hierarchical"``   the paper's law, :class:`~hierlin.control.hierarchical.HierarchicalController`
    ``"sampled-data"``   the same law made aware of sample-and-hold at ``rate`` Hz,
                         :class:`~hierlin.control.baselines.SampledDataController` (needs ``rate``)
    ``"robust"``         the law with integral action and disturbance estimation at ``rate`` Hz,
                         :func:`~hierlin.control.robust.robust_controller` (needs ``rate``)
    ``"supervised"``     a hierarchical law (``primary``, default ``"robust"``) that takes over from
                         a recovery law (``recovery``, default ``"hover-lqr-ff"``) once its
                         closed-form transient is within the limits,
                         :func:`~hierlin.control.supervised.supervised_controller` (needs ``rate``);
                         its other options are the supervisor's and the primary's
    ``"geometric"``      Sreenath-Lee-Kumar, :class:`~hierlin.control.baselines.GeometricController`
    ``"hover-lqr-ff"``   LQR at hover with the flatness feed-forward,
                         :class:`~hierlin.control.baselines.HoverLQR` ``(feedforward=True)``
    ``"hover-lqr"``      LQR at hover, :class:`~hierlin.control.baselines.HoverLQR`

Reference kinds (:data:`REFERENCE_KINDS`): ``"saddle"``, ``"hover"`` (:mod:`hierlin.references.base`),
``"circle"``, ``"figure8"``, ``"step"``, ``"waypoints"`` (:mod:`hierlin.references.trajectories`);
their parameters are the keyword arguments of the classes (:func:`reference_parameters`).

Starts (:data:`START_KINDS`, :func:`initial_state`): ``"paper"`` (eq. 18: drone level at rest,
load hanging at the origin), ``"reference"`` (on the reference at t = 0: the closed loop has no
transient), ``"hover"`` (at rest, the load hanging at the reference's first point).
:data:`DEFAULT_START` = ``"paper"`` is the start of every command and scenario file that is not
told another (``hierlin simulate``, ``certify``, ``tune``, ``[initial] state``), so that they
all answer the same question.

Every function checks its arguments before it builds anything and refuses a bad one with an
:class:`~hierlin.errors.InvalidInputError` that names the argument, the value given and the
valid choices.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import math
import numbers
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hierlin.control.baselines import GeometricController, HoverLQR, SampledDataController
from hierlin.control.hierarchical import HierarchicalController
from hierlin.control.robust import RobustController, robust_controller
from hierlin.control.supervised import SupervisedController, supervised_controller
from hierlin.errors import InvalidInputError
from hierlin.quadload.flatness import reference_state
from hierlin.quadload.state import hover_state, paper_initial_state, validate_state
from hierlin.references.kinds import REFERENCE_KINDS, make_reference, reference_parameters

__all__ = ["ControllerKind", "CONTROLLER_KINDS", "REFERENCE_KINDS", "START_KINDS", "DEFAULT_START",
           "controller_kind", "make_controller", "make_reference", "reference_parameters", "initial_state",
           "describe_start"]


def _keywords(fn, *fixed) -> tuple:
    """The keyword options of ``fn``: its parameters but the positional ones given by the
    factory (``fixed``) and private ones."""
    return tuple(name for name in inspect.signature(fn).parameters
                 if name not in fixed and not name.startswith("_"))


@dataclass(frozen=True)
class ControllerKind:
    """What a controller name stands for.

    Parameters
    ----------
    name : str
        The name used by the command line, scenario files, the comparison and Monte Carlo.
    cls : type
        The class :func:`make_controller` returns (``object`` for a user's factory: whatever it
        returns).
    needs_rate : bool
        The law is built for a control rate: :func:`make_controller` needs ``rate`` (Hz), and a
        run should hold its input at that rate (``fly(..., control_rate=rate)`` (``simulate(..., sampling=SampleAndHold(rate))``)). The
        other kinds run in continuous time or at any rate.
    options : tuple of str
        Keyword options :func:`make_controller` passes on to the class.
    build : callable
        ``build(model, reference, rate, options) -> controller``.
    any_options : bool
        It takes keyword options beyond ``options`` (a user's factory with ``**options``).
    """

    name: str
    cls: type
    needs_rate: bool
    options: tuple
    build: Callable
    any_options: bool = False


def _build_sampled_data(model, reference, rate, options):
    sd = {k: options.pop(k) for k in _keywords(SampledDataController, "controller", "rate") if k in options}
    return SampledDataController(HierarchicalController(model, reference, **options), rate, **sd)


_HC_OPTIONS = _keywords(HierarchicalController, "model", "reference")
_SD_OPTIONS = _HC_OPTIONS + _keywords(SampledDataController, "controller", "rate")
_ROBUST_OPTIONS = _keywords(robust_controller, "model", "reference", "rate")
#: The kinds a supervised law can hand over to (their chains have a closed form), with their options.
SUPERVISED_PRIMARIES = {"hierarchical": _HC_OPTIONS, "sampled-data": _SD_OPTIONS, "robust": _ROBUST_OPTIONS}
_SUPERVISOR_OPTIONS = _keywords(supervised_controller, "primary", "recovery")


def _build_supervised(model, reference, rate, options):
    primary = options.pop("primary", "robust")
    recovery = options.pop("recovery", "hover-lqr-ff")
    if not isinstance(primary, str) or primary not in SUPERVISED_PRIMARIES:
        raise InvalidInputError(f"primary must be one of {list(SUPERVISED_PRIMARIES)} (a hierarchical law, whose "
                                f"closed form is the capture test); got primary = {primary!r}")
    recoveries = [k for k in _CONTROLLERS if k != "supervised"]
    if not isinstance(recovery, str) or recovery not in recoveries:
        raise InvalidInputError(f"recovery must be one of {recoveries}; got recovery = {recovery!r}")
    sup = {k: options.pop(k) for k in _SUPERVISOR_OPTIONS if k in options}
    if "limits" in sup and "limits" in SUPERVISED_PRIMARIES[primary]:
        options["limits"] = sup["limits"]  # the vehicle's: the capture test's and the primary's prediction
    wrong = sorted(set(options) - set(SUPERVISED_PRIMARIES[primary]))
    if wrong:
        raise InvalidInputError(f"controller kind 'supervised' with primary = {primary!r} passes the options "
                                f"{list(SUPERVISED_PRIMARIES[primary])} to the primary and takes "
                                f"{list(_SUPERVISOR_OPTIONS)} itself; got also {wrong}")
    return supervised_controller(make_controller(primary, model, reference, rate=rate, **options),
                                 make_controller(recovery, model, reference, rate=rate), **sup)


_CONTROLLERS = {k.name: k for k in (
    ControllerKind("hierarchical", HierarchicalController, needs_rate=False,
                   options=_HC_OPTIONS,
                   build=lambda model, ref, rate, opts: HierarchicalController(model, ref, **opts)),
    ControllerKind("sampled-data", SampledDataController, needs_rate=True,
                   options=_SD_OPTIONS,
                   build=_build_sampled_data),
    ControllerKind("robust", RobustController, needs_rate=True,
                   options=_ROBUST_OPTIONS,
                   build=lambda model, ref, rate, opts: robust_controller(model, ref, rate, **opts)),
    ControllerKind("geometric", GeometricController, needs_rate=False,
                   options=_keywords(GeometricController, "model", "reference"),
                   build=lambda model, ref, rate, opts: GeometricController(model, ref, **opts)),
    ControllerKind("hover-lqr-ff", HoverLQR, needs_rate=False,
                   options=_keywords(HoverLQR, "model", "reference", "feedforward"),
                   build=lambda model, ref, rate, opts: HoverLQR(model, ref, feedforward=True, **opts)),
    ControllerKind("hover-lqr", HoverLQR, needs_rate=False,
                   options=_keywords(HoverLQR, "model", "reference", "feedforward"),
                   build=lambda model, ref, rate, opts: HoverLQR(model, ref, feedforward=False, **opts)),
    ControllerKind("supervised", SupervisedController, needs_rate=True,
                   options=tuple(dict.fromkeys(("primary", "recovery") + _SUPERVISOR_OPTIONS + _HC_OPTIONS
                                               + _SD_OPTIONS + _ROBUST_OPTIONS)),
                   build=_build_supervised),
)}

#: The controller names, in the order the comparison tables list them.
CONTROLLER_KINDS = tuple(_CONTROLLERS)

def controller_kind(kind) -> ControllerKind:
    """The table entry of a controller name, or of a user's law by its import path.

    Parameters
    ----------
    kind : str
        One of :data:`CONTROLLER_KINDS`, or ``"package.module:factory"``: a callable of the
        user's (a class or a function) called ``factory(model, reference, rate=rate,
        **options)`` (``rate`` only where it takes one; required where it has no default) that
        returns a law written to docs/contracts.md. Nothing is registered: the path is plain
        data, so a Monte Carlo's workers (local or Dask) import it themselves.

    Returns
    -------
    ControllerKind

    Raises
    ------
    InvalidInputError
        For any other value (the message lists the valid names), or an import path that does
        not name a callable.
    """
    if isinstance(kind, str) and ":" in kind:
        return _user_kind(kind)
    if not isinstance(kind, str) or kind not in _CONTROLLERS:
        raise InvalidInputError(f"controller kind must be one of {list(CONTROLLER_KINDS)} or a user's factory "
                                f"'package.module:callable'; got kind = {kind!r}")
    return _CONTROLLERS[kind]


@functools.lru_cache(maxsize=32)
def _user_kind(path: str) -> ControllerKind:
    """The kind of a user's factory ``"package.module:callable"`` (imported once per process),
    checked before anything is built: it can be called as ``factory(model, reference[,
    rate=...], **options)``."""
    module_name, _, attr = path.partition(":")
    shape = ("'package.module:callable', the callable building the law as callable(model, reference, rate=..., "
             "**options)")
    try:
        obj = importlib.import_module(module_name)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - any failure to import is the user's path's
        raise InvalidInputError(f"controller kind {path!r}: cannot import module {module_name!r} "
                                f"({type(exc).__name__}: {exc}); give {shape}, its module importable (installed "
                                f"or on PYTHONPATH)") from None
    for part in attr.split("."):
        obj = getattr(obj, part, None) if part else None
    if not callable(obj):
        raise InvalidInputError(f"controller kind {path!r}: {module_name!r} has no callable {attr!r}; give {shape}")
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        raise InvalidInputError(f"controller kind {path!r}: the signature of {attr!r} cannot be read, so its "
                                f"options cannot be checked; wrap it in a function(model, reference, rate=None, "
                                f"**options)") from None
    params = sig.parameters
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    any_options = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    takes_rate = ("rate" in params and params["rate"].kind in named) or ("rate" not in params and any_options)
    try:   # its options are checked with their values, when the law is built
        sig.bind_partial(object(), object(), **({"rate": 1.0} if takes_rate else {}))
    except TypeError as exc:
        raise InvalidInputError(f"controller kind {path!r}: {attr}{sig} cannot be called as "
                                f"{attr}(model, reference{', rate=...' if takes_rate else ''}) ({exc}); give "
                                f"{shape}") from None
    needs_rate = "rate" in params and takes_rate and params["rate"].default is inspect.Parameter.empty
    given = set(list(params)[:2])  # model, reference (positional: bind_partial checked it)

    def build(model, reference, rate, options):
        kwargs = {**({"rate": rate} if takes_rate and rate is not None else {}), **options}
        try:
            sig.bind(model, reference, **kwargs)
        except TypeError as exc:
            raise InvalidInputError(f"controller kind {path!r}: {attr}{sig} cannot be called with the options "
                                    f"{sorted(options)} ({exc}); pass the options it takes") from None
        return obj(model, reference, **kwargs)

    return ControllerKind(path, object, needs_rate=needs_rate,
                          options=tuple(n for n, p in params.items() if n not in given and n != "rate"
                                        and not n.startswith("_") and p.kind in named),
                          build=build, any_options=any_options)


def _check_rate(rate):
    if rate is None:
        return None
    if isinstance(rate, bool) or not isinstance(rate, numbers.Real) or not (math.isfinite(rate) and rate > 0):
        raise InvalidInputError(f"rate must be a positive number of Hz; got rate = {rate!r}")
    return float(rate)


def make_controller(kind, model, reference, *, rate=None, **options):
    """Build the controller called ``kind`` for ``model`` tracking ``reference``.

    Parameters
    ----------
    kind : str
        One of :data:`CONTROLLER_KINDS` (see the module docstring).
    model : QuadLoad
        The model the controller is designed for.
    reference : Reference
        What it tracks.
    rate : float, optional
        Control rate in Hz. Required by the kinds with ``needs_rate`` (``"sampled-data"``:
        pass the ``control_rate`` you simulate with); the other kinds do not use it.
    **options
        Keyword options of the class (:attr:`ControllerKind.options`), e.g. ``gains`` and
        ``backend`` of the hierarchical kinds, ``Q``, ``R`` of the hover LQRs, ``k_x`` ... of the
        geometric controller.

    Returns
    -------
    object
        An instance of :attr:`ControllerKind.cls` (what the factory returns, for a user's
        import path).

    Raises
    ------
    InvalidInputError
        An unknown kind, a missing or non-positive rate, or an option the kind does not take
        (checked before anything is built).

    Examples
    --------
    >>> import hierlin as hl
    >>> from hierlin.studies.factories import make_controller
    >>> ctrl = make_controller("sampled-data", hl.QuadLoad(), hl.Saddle(7.0), rate=200.0)
    >>> type(ctrl).__name__, ctrl.rate
    ('SampledDataController', 200.0)
    """
    spec = controller_kind(kind)
    rate = _check_rate(rate)
    if spec.needs_rate and rate is None:
        without = [k for k, s in _CONTROLLERS.items() if not s.needs_rate]
        raise InvalidInputError(f"controller kind {kind!r} needs rate (the control rate in Hz); got rate = None. "
                                f"Kinds that need no rate: {without}")
    unknown = [] if spec.any_options else sorted(set(options) - set(spec.options))
    if unknown:
        raise InvalidInputError(f"controller kind {kind!r} takes the options {list(spec.options)}; "
                                f"got also {unknown}")
    return spec.build(model, reference, rate, dict(options))


#: The named starts of :func:`initial_state`.
START_KINDS = ("paper", "reference", "hover")
#: The start of every command that is not told another: eq. (18), the paper's (CONVENTIONS.md).
DEFAULT_START = "paper"


def initial_state(start, reference, params=None, *, offset=None) -> np.ndarray:
    """The initial state called ``start`` for a flight of ``reference``.

    Parameters
    ----------
    start : str or array_like
        One of :data:`START_KINDS` (see the module docstring) or a state (19,).
    reference : Reference
        The reference flown (for ``"reference"`` and ``"hover"``).
    params : QuadLoadParams, optional
        The vehicle (for ``"reference"``: the flatness map needs it).
    offset : array_like, (3,), optional
        Added to the load position x_L, in m.

    Returns
    -------
    numpy.ndarray, shape (19,)
        A new array.

    Raises
    ------
    InvalidInputError
        Another name, a state that is not 19 finite numbers of a valid state, or a bad offset.
    """
    if isinstance(start, str):
        if start == "paper":
            x0 = paper_initial_state()
        elif start == "reference":
            x0 = reference_state(reference, 0.0, params)
        elif start == "hover":
            r0 = np.asarray(reference(0.0), dtype=float)
            x0 = hover_state(r0[0:3], yaw=float(r0[3]))
        else:
            raise InvalidInputError(f"start must be one of {list(START_KINDS)} or 19 numbers; got start = {start!r}")
    else:
        x0 = validate_state(np.array(start, dtype=float), "start")
    x0 = np.array(x0, dtype=float)
    if offset is not None:
        off = np.asarray(offset, dtype=float)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise InvalidInputError(f"offset must be 3 finite numbers (m, added to x_L); got offset = {offset!r}")
        x0[7:10] += off
    return x0


def describe_start(x0, reference=None, params=None) -> str:
    """Words for an initial state, as the certificates and ``hierlin simulate`` print it:
    ``"eq. 18"``, ``"on the reference"``, either ``"+ offset [dx, dy, dz] m"``, or ``"the
    given state"``.

    Parameters
    ----------
    x0 : array_like, (19,)
    reference : Reference, optional
        To recognise a start on it.
    params : QuadLoadParams, optional

    Returns
    -------
    str
    """
    x0 = np.asarray(x0, dtype=float)
    candidates = [("eq. 18", initial_state("paper", reference))]
    if reference is not None:
        try:
            candidates.append(("on the reference", initial_state("reference", reference, params)))
        except Exception:  # noqa: BLE001 - a reference singular at t = 0 has no start on it
            pass
    for words, base in candidates:
        d = x0 - base
        d_L = d[7:10].copy()
        d[7:10] = 0.0
        if np.max(np.abs(d)) <= 1e-12:
            if np.max(np.abs(d_L)) <= 1e-12:
                return words
            return f"{words} + offset {np.round(d_L, 6).tolist()} m"
    return "the given state"
