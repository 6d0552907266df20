# Quick start: `make demo` (set up, run the bundled example) and `make test` (set up, run all tests).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= demo-out

.PHONY: demo test lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The package with its runtime dependencies (wheels from the registry).
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# ... plus the test extras (and matplotlib, so that the figure scripts' test runs too).
$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,figures]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/deftransfer demo -o $(OUT)

test: $(VENV)/.installed-test
	$(BIN)/python -m pytest

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests scripts
	$(BIN)/ruff format --check src tests scripts

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .hypothesis
