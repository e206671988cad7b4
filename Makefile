# The two set-up commands of the README are `make reproduce` (main job) and `make test` (tests);
# `make install` only builds the environment. Each builds .venv at the repo root when it is absent;
# every pip call passes constraints.txt (it pins the CPU build of torch).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip
SRC := dcmotor_env agents experiments benchmarks studies tests

.PHONY: install reproduce test lint type bench format clean

$(BIN)/dcmotor: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip -c constraints.txt
	$(PIP) install --quiet -c constraints.txt -e '.[all,dev]'
	touch $(BIN)/dcmotor

install: $(BIN)/dcmotor

reproduce: $(BIN)/dcmotor
	$(BIN)/dcmotor reproduce --out results
	$(BIN)/dcmotor reproduce --preset realistic --out results/realistic

test: $(BIN)/dcmotor
	$(BIN)/python -m pytest -n 2 -q --dist worksteal

lint: $(BIN)/dcmotor
	$(BIN)/ruff check $(SRC)
	$(BIN)/ruff format --check $(SRC)

format: $(BIN)/dcmotor
	$(BIN)/ruff format $(SRC)
	$(BIN)/ruff check --fix $(SRC)

type: $(BIN)/dcmotor
	$(BIN)/mypy dcmotor_env agents experiments benchmarks studies

# benchmarks and studies are not installed: they run from the repo root
bench: $(BIN)/dcmotor
	$(BIN)/python -m benchmarks.perf
	$(BIN)/python -m benchmarks.perf_ga
	$(BIN)/python -m benchmarks.perf_lstm
	$(BIN)/python -m benchmarks.perf_sb3
	$(BIN)/python -m benchmarks.accuracy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
