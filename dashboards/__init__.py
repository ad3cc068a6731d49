"""Reports and figures built from MLflow and Optuna stores."""
