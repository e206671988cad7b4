# The two set-up commands of the README are `make reproduce` (main job) and `make test` (tests).
# Both build .venv at the repo root when it is absent; every pip call passes constraints.txt.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip

.PHONY: reproduce test lint type bench format clean

$(BIN)/dcmotor: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip -c constraints.txt
	$(PIP) install --quiet -c constraints.txt -e '.[dev]'
	touch $(BIN)/dcmotor

reproduce: $(BIN)/dcmotor
	$(BIN)/dcmotor reproduce --out results
	$(BIN)/dcmotor reproduce --preset realistic --out results/realistic

test: $(BIN)/dcmotor
	$(BIN)/python -m pytest -n 2 -q

lint: $(BIN)/dcmotor
	$(BIN)/ruff check dcmotor_env agents experiments tests
	$(BIN)/ruff format --check dcmotor_env agents experiments tests

format: $(BIN)/dcmotor
	$(BIN)/ruff format dcmotor_env agents experiments tests
	$(BIN)/ruff check --fix dcmotor_env agents experiments tests

type: $(BIN)/dcmotor
	$(BIN)/mypy dcmotor_env agents experiments

bench: $(BIN)/dcmotor
	$(BIN)/python -m experiments.perf
	$(BIN)/python -m experiments.perf_ga
	$(BIN)/python -m experiments.perf_lstm
	$(BIN)/python -m experiments.perf_sb3
	$(BIN)/python -m experiments.accuracy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
