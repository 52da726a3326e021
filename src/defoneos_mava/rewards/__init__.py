"""Rewards as data: the registry (``rewards/registry.yaml``), the safe expression compiler, and
the per-family programs the env core evaluates each tick."""
