"""hierlin.control."""
