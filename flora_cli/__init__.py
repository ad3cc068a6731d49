"""The ``flora`` command line: the composition root above every layer.

It is the one place that wires the layers together — flora's single-process trials, orchestration's Ray
executors, the Optuna sweeps and the MLflow reports — so that none of them imports another from above
(the layers contract in pyproject.toml: flora_cli > dashboards | sweeps > orchestration > flora).
Heavy imports happen inside the command handlers, so ``flora --help`` imports neither torch, ray, mlflow nor
optuna.
"""
