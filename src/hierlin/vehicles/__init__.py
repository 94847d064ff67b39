"""hierlin.vehicles."""
