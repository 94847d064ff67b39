"""The flight envelope of a trajectory, owned by :mod:`hierlin.quadload.envelope` (the laws read it
too, so it sits below them); this path re-exports it."""

from hierlin.quadload.envelope import limit_violations, trajectory_metrics

__all__ = ["limit_violations", "trajectory_metrics"]
