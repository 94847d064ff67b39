"""hierlin.codegen.python."""
