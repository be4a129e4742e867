# Two commands do all set-up: `make demo` and `make test` (the venv gets the dev tools and the
# optional scale-out engines, dask and ray, so their tests run instead of skipping).
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint venv clean bench mutants

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[dev,dask,ray]"
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(BIN)/satp demo --out runs/demo

lint: venv
	$(BIN)/ruff check .

# Two pytest-xdist workers, one file each at a time (--dist loadfile keeps a module's fixtures in one
# worker; tests/conftest.py gives each worker one torch thread, builds the session's smoke run once and hands
# out the longest files first, keeping that order against pytest-xdist's reordering by number of tests).
# TEST_WORKERS=0 runs in this process; TEST_WORKERS=auto one worker per core.
TEST_WORKERS ?= 2

# Byte-compiled first (1 s; incremental): with PYTHONDONTWRITEBYTECODE set, as in this project's containers, no
# process writes a .pyc, so in a fresh clone both workers and each of the suite's ~200 subprocesses compiled
# satp from source: 12 -> 8 CPU-s a worker's collection, up to 0.2 CPU-s a subprocess (2026-12-24, docs/history.md).
test: lint
	$(BIN)/python -m compileall -q satp tests
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: venv
	for f in benchmarks/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf runs .pytest_cache

mutants: venv
	$(BIN)/python tools/mutants.py
