"""The import paths of the modules that moved into subpackages (hierlin 0.x: ``hierlin.state`` is
now ``hierlin.quadload.state`` ...), kept one minor release as deprecated aliases: importing an
old path gives a module that forwards every name to the new home, with one
``DeprecationWarning`` naming it (CHANGELOG.md lists them). Paths whose old name is now a
function or a module of the package (``hierlin.simulate``, ``hierlin.certify``,
``hierlin.plots``, ``hierlin.references``, ``hierlin.codegen``) are not aliased: importing them
would replace that name."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings

#: Old path -> new home.
MOVED = {
    "hierlin.compiled": "hierlin.codegen.build",
    "hierlin.ccodegen": "hierlin.codegen.c_kernel",
    "hierlin.taylor": "hierlin.codegen.taylor",
    "hierlin.baselines": "hierlin.control.baselines",
    "hierlin.controller": "hierlin.control.linearizing",
    "hierlin.gains": "hierlin.engine.gains",
    "hierlin.linearization": "hierlin.engine.linearization",
    "hierlin.symbolic": "hierlin.engine.symbolic",
    "hierlin.analytic": "hierlin.quadload.analytic",
    "hierlin.flatness": "hierlin.quadload.flatness",
    "hierlin.model": "hierlin.quadload.model",
    "hierlin.params": "hierlin.quadload.params",
    "hierlin.singularity": "hierlin.quadload.singularity",
    "hierlin.state": "hierlin.quadload.state",
    "hierlin.trajectories": "hierlin.references.trajectories",
    "hierlin.conditions": "hierlin.sim.conditions",
    "hierlin.mujoco_plant": "hierlin.sim.mujoco",
    "hierlin.animate": "hierlin.studies.animate",
    "hierlin.compare": "hierlin.studies.compare",
    "hierlin.montecarlo": "hierlin.studies.montecarlo",
    "hierlin.reproduce": "hierlin.studies.reproduce",
    "hierlin.scenario": "hierlin.studies.scenario",
    "hierlin.quadrotor": "hierlin.vehicles.quadrotor",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds an old path and loads a forwarding module for it."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec):
        new = MOVED[spec.name]
        warnings.warn(f"{spec.name} moved to {new}: import it from there ({spec.name} is a deprecated alias, "
                      "kept one minor release)", DeprecationWarning, stacklevel=2)  # the importing line: warnings skips importlib's frames
        target = importlib.import_module(new)
        module = types.ModuleType(spec.name, f"Deprecated alias of {new}.")
        module.__getattr__ = lambda name: getattr(target, name)
        module.__dir__ = lambda: dir(target)
        module.__all__ = list(getattr(target, "__all__", ()))
        return module

    def exec_module(self, module):
        """Nothing to run: the names are the new module's."""


def install() -> None:
    """Put the alias finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
