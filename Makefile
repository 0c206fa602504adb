# headprep: all set-up from a fresh clone. `make demo` and `make test` call `make setup` first.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup demo test lint format clean

setup: $(STAMP)

$(STAMP): requirements.txt pyproject.toml scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: setup
	$(BIN)/headprep demo --out demo-out --scans 6

test: setup
	$(BIN)/ruff check headprep tests benchmarks scripts
	$(BIN)/ruff format --check headprep tests benchmarks scripts
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check headprep tests benchmarks scripts
	$(BIN)/ruff format --check headprep tests benchmarks scripts

format: setup
	$(BIN)/ruff format headprep tests benchmarks scripts
	$(BIN)/ruff check --fix headprep tests benchmarks scripts

clean:
	rm -rf $(VENV) headprep-cache demo-out .pytest_cache .ruff_cache
