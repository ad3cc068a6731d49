# Every target creates .venv on first use; `make install` alone only sets up.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: install demo test test-unit bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Reinstall only when the package metadata changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# The main job on embedded defaults (local Ray, sqlite Optuna, sqlite MLflow).
demo: install
	$(BIN)/flora demo

# The layers contract and the type check first: seconds, and a broken layering fails before the 15-minute suite.
test: install
	$(BIN)/lint-imports
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -rs tests

# The fast tier: the core's unit tests without the end-to-end MuJoCo trials (`make test` runs those too).
test-unit: install
	$(BIN)/python -m pytest -q -rs -m "not e2e" tests/unit

bench: install
	$(BIN)/python bench/envs.py

clean:
	rm -rf $(VENV) .flora mlflow.db mlflow.db.flora-schema.lock mlruns mlartifacts
