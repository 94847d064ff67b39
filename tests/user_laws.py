"""A user's laws, written outside the package against docs/contracts.md and importable by
path (``"user_laws:IntegralHover"``): the tests fly them in every loop without registering
anything (tests/test_sampling_contract.py)."""
from __future__ import annotations

import numpy as np

import hierlin as hl
from hierlin.control.protocols import Sampling


class IntegralHover:
    """The hover LQR (with the reference's feed-forward) plus an integral of the load's altitude
    error on the thrust, updated once a period at ``rate`` Hz: a user's stateful law."""

    def __init__(self, model, reference, rate=50.0, ki=0.5):
        self._lqr = hl.HoverLQR(model, reference, feedforward=True)
        self.reference = reference
        self.sampling = Sampling(rate=rate, stateful=True, rebuild="IntegralHover(model, reference, rate=")
        self.ki = ki
        self.reset()

    def reset(self):
        self.integral, self.instants = 0.0, []

    def control_unchecked(self, t, x):
        self.instants.append(float(t))
        z_d = float(np.asarray(self.reference.derivatives(float(t), 0)).reshape(-1)[2])
        self.integral += (z_d - float(x[9])) / self.sampling.rate
        u = np.array(self._lqr.control_unchecked(t, x), dtype=float)
        u[0] += self.ki * self.integral
        return u

    def __call__(self, t, x):
        return self.control_unchecked(t, x)


def integral_hover(model, reference, rate=50.0, **options):
    """A factory taking any keyword options (passed on to :class:`IntegralHover`)."""
    return IntegralHover(model, reference, rate=rate, **options)


def rate_only_positionally(model, reference, rate, /):
    """A factory that cannot be called as factory(model, reference, rate=...): refused by path."""
    return IntegralHover(model, reference, rate=rate)


class Undeclared:
    """A law that says nothing of its state (no ``sampling``, no ``stateful``)."""

    def __init__(self, model, reference):
        self._lqr = hl.HoverLQR(model, reference, feedforward=True)
        self.reference = reference

    def control_unchecked(self, t, x):
        return self._lqr.control_unchecked(t, x)

    __call__ = control_unchecked


def with_required_gain(model, reference, rate=50.0, *, ki):
    """A factory whose option is required: built where it is given."""
    return IntegralHover(model, reference, rate=rate, ki=ki)


def any_keywords(model, reference, **options):
    """A factory taking every keyword (rate included) on to :class:`IntegralHover`."""
    return IntegralHover(model, reference, **options)
