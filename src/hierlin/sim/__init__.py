"""hierlin.sim."""
