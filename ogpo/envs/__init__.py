"""Tasks: one module per suite, one registry (registry.py), and the in-process vector env."""
