# flora on one machine, cluster-shaped (README "From laptop to cluster"):
#
#   umask 077; python3 -c 'import secrets; [print(f"{k}={secrets.token_hex(32)}") for k in ("RAY_AUTH_TOKEN",
#       "POSTGRES_PASSWORD", "OPTUNA_DB_PASSWORD", "MLFLOW_DB_PASSWORD", "OPTUNA_DASHBOARD_PASSWORD")]' > .env
#   docker compose up --build -d --scale ray-worker=2     # stores, dashboards, Ray head + 2 workers
#   docker compose logs -f submitter                      # the quickstart sweep, submitted once
#   docker compose run --rm submitter                     # submit again = resume (or run it again)
#   docker compose run --rm submitter --smoke             # arguments go to `flora sweep run` as they are
#   FLORA_SPEC=sweeps/pareto.yaml FLORA_SWEEP_ARGS=--smoke docker compose run --rm submitter
#
# Every secret is required (`${VAR:?message}`: compose refuses to start without it) and reaches the
# programs through their environment, never a command line: libpq reads PGPASSWORD when a Postgres URL
# names no password (https://www.postgresql.org/docs/current/libpq-envars.html), `mlflow server` reads
# MLFLOW_BACKEND_STORE_URI, the Ray CLI reads RAY_AUTH_TOKEN. (libpq's docs warn that some systems let
# other users read a process's environment; Linux shows it only to the same user and root, and each
# container here runs one program, whereas a command line is visible to every user.)
#
# Services, all but postgres and dashboard-proxy from the one image built from ./Dockerfile:
#   postgres          Postgres 16: database `optuna` (the study) owned by role `optuna`, database `mlflow`
#                     (runs) owned by role `mlflow` (docker/postgres-init/); neither role is a superuser
#   mlflow            MLflow server on Postgres; serves artifacts from the `mlartifacts` volume
#   ray-head          Ray head: GCS, dashboard and Jobs API (8265); the job drivers run here
#   ray-worker        Ray workers; scale with --scale ray-worker=N
#   ray-gpu-worker    a Ray worker with the host's GPUs, only with `--profile gpu`
#   optuna-dashboard  the study, live; reachable only through dashboard-proxy
#   dashboard-proxy   Caddy: Host and Origin allow-lists and Basic authentication in front of
#                     optuna-dashboard, which has neither (docker/dashboard-proxy/Caddyfile)
#   submitter         one-shot: `ray job submit ... -- flora sweep run sweeps/quickstart.yaml` (docker/submit.py;
#                     FLORA_SPEC picks another spec of the image, FLORA_SWEEP_ARGS and arguments add flags)
# UIs on this machine only: MLflow http://localhost:5000, Ray http://localhost:8265 (asks for the
# token), optuna-dashboard http://localhost:8080 (user OPTUNA_DASHBOARD_USER, default flora, password
# OPTUNA_DASHBOARD_PASSWORD). The same topology runs without containers in
# tests/integration/test_cluster_drill.py.
name: flora

x-flora: &flora
  image: ${FLORA_IMAGE:-flora:latest}

# The secrets, each required once here and referred to by its anchor; none has a default. The README's
# one-liner makes 64 hex digits each (hex needs no quoting in .env, a shell or a URL).
x-secrets:
  ray-auth-token: &ray-auth-token ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN to a random secret, e.g. 64 hex digits}
  postgres-password: &postgres-password ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (Postgres superuser)}
  optuna-db-password: &optuna-db-password ${OPTUNA_DB_PASSWORD:?set OPTUNA_DB_PASSWORD (Postgres role optuna)}
  mlflow-db-password: &mlflow-db-password ${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD (Postgres role mlflow)}
  dashboard-password: &dashboard-password ${OPTUNA_DASHBOARD_PASSWORD:?set OPTUNA_DASHBOARD_PASSWORD (optuna-dashboard login)}

# Every Ray node: the same cluster token (Ray 2.61 enables token authentication by default), the
# shared bank/psi0 cache, and room for the sweep controller's clean stop on `ray job stop`.
x-ray-env: &ray-env
  RAY_AUTH_TOKEN: *ray-auth-token
  FLORA_CACHE: /cache
  OMP_NUM_THREADS: "1"
  RAY_JOB_STOP_WAIT_TIME_S: "30"
  RAY_USAGE_STATS_ENABLED: "0"

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: postgres
      POSTGRES_PASSWORD: *postgres-password
      # read by docker/postgres-init/10-flora-roles.sh on the first start
      OPTUNA_DB_PASSWORD: *optuna-db-password
      MLFLOW_DB_PASSWORD: *mlflow-db-password
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./docker/postgres-init:/docker-entrypoint-initdb.d:ro
    healthcheck:
      # healthy once each role logs in to its database over TCP: the init script has run (it runs before
      # the server listens on TCP). `NAME=value psql` puts the password in psql's environment, not its argv.
      test: ["CMD-SHELL", "PGPASSWORD=\"$$OPTUNA_DB_PASSWORD\" psql -h 127.0.0.1 -U optuna -d optuna -Atc 'select 1' && PGPASSWORD=\"$$MLFLOW_DB_PASSWORD\" psql -h 127.0.0.1 -U mlflow -d mlflow -Atc 'select 1'"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  mlflow:
    <<: *flora
    # --allowed-hosts: MLflow compares the Host header with each entry exactly (with its port) unless the
    # entry has a `*`: the in-network name for the Ray nodes, and both loopback names for the published
    # port and the healthcheck (https://mlflow.org/docs/latest/self-hosting/security/network).
    command:
      - mlflow
      - server
      - --serve-artifacts
      - --artifacts-destination
      - /mlartifacts
      - --allowed-hosts
      - mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --workers
      - "2"
    environment:
      MLFLOW_BACKEND_STORE_URI: postgresql+psycopg2://mlflow@postgres:5432/mlflow
      PGPASSWORD: *mlflow-db-password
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
    environment:
      <<: *ray-env
      # The job's driver runs here and opens the Optuna study: the submitted runtime env sets its
      # PGPASSWORD to ${OPTUNA_DB_PASSWORD}, which Ray expands from this environment (docker/submit.py).
      # The workers do not get it.
      OPTUNA_DB_PASSWORD: *optuna-db-password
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

  ray-gpu-worker:
    <<: *flora
    # A Ray worker with the host's NVIDIA GPUs (NVIDIA Container Toolkit), started only with the profile:
    #   docker compose --profile gpu up --build -d
    # Trials reach it by reserving GPUs (resources.learner_gpus / coordinator_gpus, fractions share a card);
    # resources.device auto then computes on the GPU the role was given. The image's torch must be a CUDA build
    # (the PyPI wheel for Linux x86_64 is).
    profiles: [gpu]
    command: >-
      ray start --address=ray-head:6379 --num-cpus=${RAY_GPU_WORKER_CPUS:-4}
      --num-gpus=${RAY_GPU_WORKER_GPUS:-1} --block
    shm_size: 2gb
    environment: *ray-env
    volumes:
      - flora-cache:/cache
    deploy:
      resources:
        reservations:
          devices:
            - {driver: nvidia, count: all, capabilities: [gpu]}
    depends_on:
      ray-head:
        condition: service_healthy
    restart: unless-stopped

  optuna-dashboard:
    <<: *flora
    # No `ports:`: optuna-dashboard has no authentication and no Host check, so only dashboard-proxy
    # publishes it. The URL names no password; libpq takes it from PGPASSWORD.
    command: ["optuna-dashboard", "postgresql+psycopg2://optuna@postgres:5432/optuna", "--host", "0.0.0.0",
              "--port", "8080"]
    environment:
      PGPASSWORD: *optuna-db-password
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped

  dashboard-proxy:
    # Caddy's official image (Caddy 2.8 or newer for `basic_auth`). Why Caddy, and what it checks:
    # docker/dashboard-proxy/Caddyfile. entrypoint.sh hashes the password and starts Caddy.
    image: caddy:2
    entrypoint: ["/bin/sh", "/etc/flora-proxy/entrypoint.sh"]
    environment:
      OPTUNA_DASHBOARD_USER: ${OPTUNA_DASHBOARD_USER:-flora}
      OPTUNA_DASHBOARD_PASSWORD: *dashboard-password
      CADDYFILE: /etc/flora-proxy/Caddyfile
    volumes:
      - ./docker/dashboard-proxy:/etc/flora-proxy:ro
    # the allow-lists of the Caddyfile name this address and port: change them together
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      - optuna-dashboard
    restart: unless-stopped

  submitter:
    <<: *flora
    # `ray job submit` follows the job's log until it ends. Rerunning it resumes the sweep: finished
    # trials stay, interrupted ones are retried (sweeps/resume.py). Exec form, no shell: docker/submit.py
    # builds the runtime env with json.dumps and passes FLORA_SPEC, FLORA_SWEEP_ARGS (split with
    # shlex, never expanded) and the arguments of `docker compose run --rm submitter ARG...` as argv.
    # The store URLs name no password; the job's PGPASSWORD is resolved on the head (ray-head above).
    entrypoint: ["/usr/bin/tini", "--", "python", "/app/docker/submit.py"]
    command: []
    environment:
      RAY_AUTH_TOKEN: *ray-auth-token
      FLORA_OPTUNA_STORAGE: postgresql+psycopg2://optuna@postgres:5432/optuna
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
