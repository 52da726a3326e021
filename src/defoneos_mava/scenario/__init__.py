"""Operator scenarios: the schema, loading with clear errors, and the build into an env."""
