"""flora: preference-based reward adaptation with low-rank adapters (FLoRA) and its baselines.

The core package runs in one process. It never imports ray, mlflow or optuna; those live in
``orchestration/`` and ``sweeps/``, so the core runs and tests without them (tests/unit/test_imports.py).
"""

__version__ = "0.1.0"
