"""hierlin.engine."""
