# Every target creates .venv on first use; `make install` alone only sets up.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# requirements.lock pins every package of `.[dev]` (all extras and the test tools), transitive ones included.
LOCK    := requirements.lock
PIP     := pip==26.3.1
# pip-compile, in a venv of its own (none of it in the project's venv)
LOCKENV := $(VENV)/lock-tools
LOCKPIN := pip-tools==7.7.0

.PHONY: install lock demo test test-unit bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q '$(PIP)'

# Reinstall only when the package metadata or the lock changes. pyproject's own requirements, every version taken
# from the lock (-c): a requirement the lock contradicts fails the resolution, and the check after it fails when
# pyproject names a package the lock does not pin (run `make lock`).
$(STAMP): pyproject.toml $(LOCK) | $(BIN)/python
	$(BIN)/pip install -q -c $(LOCK) -e '.[dev]'
	$(BIN)/python tests/unit/test_lockfile.py
	$(BIN)/pip check
	touch $(STAMP)

install: $(STAMP)

$(LOCKENV)/bin/pip-compile:
	$(PY) -m venv $(LOCKENV)
	$(LOCKENV)/bin/pip install -q '$(PIP)' '$(LOCKPIN)'

# Regenerate requirements.lock from pyproject.toml after changing a dependency or an extra. Pins already in the
# lock are kept where pyproject still allows them; `make lock LOCK_ARGS=--upgrade` takes the newest releases,
# `make lock LOCK_ARGS='--upgrade-package mlflow'` one package. Run it where plain pip finds the CPU build of
# torch (this machine's pip configuration does): elsewhere pip resolves PyPI's CUDA build, and the lock's test
# (tests/unit/test_lockfile.py: no nvidia-* packages) fails. The +cpu local label is cut, so that the same
# `torch==2.13.0` takes the CPU file here and PyPI's build in the Dockerfile.
lock: | $(LOCKENV)/bin/pip-compile
	CUSTOM_COMPILE_COMMAND='make lock' $(LOCKENV)/bin/pip-compile -q --extra dev --strip-extras \
	    --unsafe-package flora-rl --no-emit-index-url --no-emit-find-links $(LOCK_ARGS) -o $(LOCK) pyproject.toml
	sed -i -E 's/^([A-Za-z0-9._-]+==[^ ;+]+)\+[A-Za-z0-9.]+/\1/' $(LOCK)
	$(LOCKENV)/bin/python tests/unit/test_lockfile.py

# The main job on embedded defaults (local Ray, sqlite Optuna, sqlite MLflow).
demo: install
	$(BIN)/flora demo

# The layers contract and the type check first: seconds, and a broken layering fails before the 15-minute suite.
test: install
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -rs --durations=25 tests

# The fast tier: the core's unit tests without the end-to-end MuJoCo trials (`make test` runs those too).
test-unit: install
	$(BIN)/python -m pytest -q -rs -m "not e2e" tests/unit

bench: install
	$(BIN)/python bench/envs.py

clean:
	rm -rf $(VENV) .flora mlflow.db mlflow.db.flora-schema.lock mlruns mlartifacts
