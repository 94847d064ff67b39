"""hierlin.references.base."""
