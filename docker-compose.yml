# flora on one machine, cluster-shaped (issue #8; README "From laptop to cluster"):
#
#   export RAY_AUTH_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(32))')
#   docker compose up --build -d --scale ray-worker=2     # stores, dashboards, Ray head + 2 workers
#   docker compose logs -f submitter                      # the quickstart sweep, submitted once
#   docker compose run --rm submitter                     # submit again = resume (or run it again)
#   FLORA_SPEC=sweeps/pareto.yaml FLORA_SWEEP_ARGS=--smoke docker compose run --rm submitter
#
# Services, all but postgres from the one image built from ./Dockerfile:
#   postgres          Postgres 16 with the databases `optuna` (the study) and `mlflow` (runs)
#   mlflow            MLflow server on Postgres; serves artifacts from the `mlartifacts` volume
#   ray-head          Ray head: GCS, dashboard and Jobs API (8265); the job drivers run here
#   ray-worker        Ray workers; scale with --scale ray-worker=N
#   optuna-dashboard  the study, live
#   submitter         one-shot: `ray job submit ... -- flora sweep run sweeps/quickstart.yaml`
#                     (FLORA_SPEC picks another spec of the image, FLORA_SWEEP_ARGS adds flags)
# UIs on this machine only: MLflow http://localhost:5000, Ray http://localhost:8265 (asks for the
# token), optuna-dashboard http://localhost:8080. The same topology runs without containers in
# tests/integration/test_cluster_drill.py.
name: flora

x-flora: &flora
  image: ${FLORA_IMAGE:-flora:latest}

# Every Ray node: the same cluster token (Ray 2.61 enables token authentication by default), the
# shared bank/psi0 cache, and room for the sweep controller's clean stop on `ray job stop`.
x-ray-env: &ray-env
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN to a random secret, e.g. 64 hex digits}
  FLORA_CACHE: /cache
  OMP_NUM_THREADS: "1"
  RAY_JOB_STOP_WAIT_TIME_S: "30"
  RAY_USAGE_STATS_ENABLED: "0"

configs:
  postgres-init:
    content: |
      CREATE DATABASE optuna;
      CREATE DATABASE mlflow;

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: flora
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-flora}
    configs:
      - source: postgres-init
        target: /docker-entrypoint-initdb.d/10-flora-databases.sql
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      # healthy once the init script has made both databases (it runs before the server listens on TCP)
      test: ["CMD-SHELL", "export PGPASSWORD=\"$$POSTGRES_PASSWORD\"; psql -h 127.0.0.1 -U flora -d mlflow -c 'select 1' && psql -h 127.0.0.1 -U flora -d optuna -c 'select 1'"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  mlflow:
    <<: *flora
    command: >-
      mlflow server
      --backend-store-uri postgresql+psycopg2://flora:${POSTGRES_PASSWORD:-flora}@postgres:5432/mlflow
      --serve-artifacts --artifacts-destination /mlartifacts
      --allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000
      --host 0.0.0.0 --port 5000 --workers 2
    volumes:
      - mlartifacts:/mlartifacts
    ports:
      - "127.0.0.1:5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://localhost:5000/health', timeout=5)"]
      interval: 5s
      timeout: 10s
      retries: 60
    restart: unless-stopped

  ray-head:
    <<: *flora
    build:
      context: .
      dockerfile: Dockerfile
    # 0 CPUs by default: the head runs the job drivers, the trials run on the workers
    command: >-
      ray start --head --port=6379 --dashboard-host=0.0.0.0
      --num-cpus=${RAY_HEAD_CPUS:-0} --block
    shm_size: 2gb
    environment: *ray-env
    volumes:
      - flora-cache:/cache
    ports:
      - "127.0.0.1:8265:8265"
    healthcheck:
      # the Jobs API answers (with the token): what the submitter needs
      test: ["CMD", "python", "-c", "import os, urllib.request as u; u.urlopen(u.Request('http://127.0.0.1:8265/api/jobs/', headers={'Authorization': 'Bearer ' + os.environ['RAY_AUTH_TOKEN']}), timeout=5)"]
      interval: 5s
      timeout: 10s
      retries: 60
    restart: unless-stopped

  ray-worker:
    <<: *flora
    # set the CPUs Ray may use per worker: without a container CPU limit Ray would count all the host's
    command: ray start --address=ray-head:6379 --num-cpus=${RAY_WORKER_CPUS:-2} --block
    shm_size: 2gb
    environment: *ray-env
    volumes:
      - flora-cache:/cache
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  optuna-dashboard:
    <<: *flora
    command: >-
      optuna-dashboard postgresql+psycopg2://flora:${POSTGRES_PASSWORD:-flora}@postgres:5432/optuna
      --host 0.0.0.0 --port 8080
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped

  submitter:
    <<: *flora
    # The stores' URLs reach the job's driver (which runs on the head) through the job's runtime env.
    # `ray job submit` follows the job's log until it ends. Rerunning it resumes the sweep: finished
    # trials stay, interrupted ones are retried (sweeps/resume.py).
    command:
      - sh
      - -c
      - >-
        exec ray job submit --address http://ray-head:8265
        --runtime-env-json "{\"env_vars\": {\"FLORA_OPTUNA_STORAGE\": \"$$FLORA_OPTUNA_STORAGE\",
        \"MLFLOW_TRACKING_URI\": \"$$MLFLOW_TRACKING_URI\"}}"
        -- flora sweep run $$FLORA_SPEC $$FLORA_SWEEP_ARGS
    environment:
      RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN to a random secret, e.g. 64 hex digits}
      FLORA_OPTUNA_STORAGE: postgresql+psycopg2://flora:${POSTGRES_PASSWORD:-flora}@postgres:5432/optuna
      MLFLOW_TRACKING_URI: http://mlflow:5000
      FLORA_SPEC: ${FLORA_SPEC:-sweeps/quickstart.yaml}
      FLORA_SWEEP_ARGS: ${FLORA_SWEEP_ARGS:-}
    depends_on:
      postgres:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_healthy
    restart: "no"

volumes:
  pgdata:
  mlartifacts:
  flora-cache:
