# Two commands do everything on a fresh machine:
#   make demo   install into .venv and run the main job on the small built-in default
#   make test   install into .venv, lint (ruff, mypy) and run the test suite
# and, once installed:
#   make test-fast   the numpy-only unit tests (seconds)
#   make test-slow   the long physics checks (minutes; CI runs them after make test)
#   make lint        ruff check and mypy
#   make format      ruff format and import sorting over the tree
#   make bench       the benchmarks: python benchmarks/bench.py $(BENCH) (docs/benchmarks.md)
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
# --durations: the slowest tests are listed after every run (the default run is kept near 15 min)
PYTEST  = cd tests && ../$(BIN)/python -m pytest -q -p no:cacheprovider --durations=20
# pip installs a copy of the package (and builds the plugin), so the install is redone when
# one of its sources changes, and only then
SOURCES := pyproject.toml CMakeLists.txt $(wildcard plugin/*) \
           $(shell find lmpbundle templates -type f -not -path '*/__pycache__/*' -not -name '*.pyc')
STAMP   = $(VENV)/.installed

BENCH  ?= --size small

.PHONY: install lint format demo test test-fast test-slow bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): $(SOURCES) | $(BIN)/python
	$(BIN)/pip install --quiet ".[test]"
	touch $@

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff check --select I --fix .
	$(BIN)/ruff format .

demo: $(STAMP)
	$(BIN)/lmpbundle demo --out runs/demo

test: lint
	$(PYTEST) .

test-fast: $(STAMP)
	$(PYTEST) -m fast .

test-slow: $(STAMP)
	$(PYTEST) -m slow .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py $(BENCH)

clean:
	rm -rf $(VENV) build runs/demo
