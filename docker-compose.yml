# Placeholder until the cluster issue (#8) lands. It will hold, all from one flora image:
#   postgres        - databases `optuna` and `mlflow`
#   mlflow          - `mlflow server` with the Postgres backend, artifact serving, --allowed-hosts incl. `mlflow`
#   ray-head        - `ray start --head --block`
#   ray-worker      - `ray start --address=ray-head:6379 --block` (scale with --scale ray-worker=N)
#   optuna-dashboard
#   submitter       - `ray job submit -- flora sweep run sweeps/<spec>.yaml` (resubmitting = resuming)
# Nothing here runs yet; the same topology is exercised without containers by the cluster drill test.
services: {}
