# Two commands do everything on a fresh machine:
#   make demo   install into .venv and run the main job on the small built-in default
#   make test   install into .venv and run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin

.PHONY: install demo test test-slow clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

install: $(BIN)/python
	$(BIN)/pip install --quiet ".[test]"

demo: install
	$(BIN)/lmpbundle demo --out runs/demo

test: install
	cd tests && ../$(BIN)/python -m pytest -q -p no:cacheprovider .

test-slow: install
	cd tests && ../$(BIN)/python -m pytest -q -m slow .

clean:
	rm -rf $(VENV) build runs/demo
