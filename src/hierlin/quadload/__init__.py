"""hierlin.quadload."""
