"""Sweep specs (YAML), their validation, and the Optuna ask-and-tell controller."""
