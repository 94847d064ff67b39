"""hierlin.studies."""
