# The flora image: one image for every flora service of docker-compose.yml - the Ray head, the Ray
# workers, the sweep submitter, the MLflow server and optuna-dashboard (Postgres and the dashboard's
# proxy run their official images). Ray needs the same Ray and Python versions on every node and its
# Jobs API needs ray[default]; the MLflow server needs the Postgres driver that the official MLflow
# image lacks. All of it comes from pyproject.toml.
#
#   docker build -t flora .            (docker compose builds it as part of `docker compose up --build`)
FROM python:3.11-slim

# OMP_NUM_THREADS: one intra-op thread per process, as Ray runs several role actors per trial on a node.
# MUJOCO_GL: the offline trials never render (egl or osmesa only for videos).
# FLORA_CACHE: the bank/psi0 cache; mount storage that every Ray node shares there (compose: a volume).
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    MUJOCO_GL=disable \
    FLORA_CACHE=/cache

# tini reaps the processes `ray start --block` leaves behind and forwards SIGTERM (docker stop).
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# Dependencies first, in their own layer: it is rebuilt only when pyproject.toml or the lock changes.
# `.[all]` with every version from requirements.lock (the lock `make install` and CI use; `make lock` writes it):
# the image runs the releases the tests ran. The lock's torch==2.13.0 is PyPI's Linux build here, a CUDA one (the
# GPU worker of docker-compose.yml needs it), so pip adds its nvidia-*/triton packages, which that torch pins exactly.
COPY pyproject.toml README.md requirements.lock ./
RUN for p in flora orchestration sweeps dashboards labelling flora_cli; do mkdir -p "$p" && touch "$p/__init__.py"; done \
    && pip install "pip==26.3.1" \
    && pip install -c requirements.lock ".[all]" \
    && pip uninstall -y flora-rl \
    && rm -rf flora orchestration sweeps dashboards labelling flora_cli build

COPY flora ./flora
COPY orchestration ./orchestration
COPY sweeps ./sweeps
COPY dashboards ./dashboards
COPY labelling ./labelling
COPY flora_cli ./flora_cli
# the compose submitter's entrypoint (docker-compose.yml): `ray job submit` without a shell
COPY docker/submit.py ./docker/submit.py
# The image must hold what docker-compose.yml runs: ray[default] 2.61 (Jobs API, dashboard), the
# Postgres driver, the MLflow server, optuna-dashboard and the flora CLI; the build fails otherwise.
RUN pip install --no-deps . && rm -rf build \
    && python -c "import ray, ray.dashboard, aiohttp, psycopg2, mlflow, optuna, optuna_dashboard; \
assert ray.__version__.startswith('2.61'), ray.__version__" \
    && flora --help > /dev/null

# A non-root user; the cache and artifact folders belong to it, so named volumes mounted there do too.
RUN useradd --create-home --uid 1000 flora \
    && mkdir -p /cache /mlartifacts \
    && chown -R flora:flora /cache /mlartifacts /app
USER flora

ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["flora", "--help"]
