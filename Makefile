# Quick start: `make demo` (set up, run the bundled example) and `make test` (set up, run all tests).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= demo-out

.PHONY: demo test lint clean gui-tools

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The package with its runtime dependencies (wheels from the registry); the install builds the compiled
# kernels in place (setup.py), again whenever their source or the build changes.
NATIVE := setup.py src/deftransfer/_native.c

$(VENV)/.installed: pyproject.toml $(NATIVE) | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# ... plus the test extras (and matplotlib, so that the figure scripts' test runs too), and the build
# backend itself, with which tests/test_wheel.py builds the wheel without fetching anything.
$(VENV)/.installed-test: pyproject.toml $(NATIVE) | $(BIN)/python
	$(BIN)/python -m pip install --quiet 'setuptools>=77'
	$(BIN)/python -m pip install --quiet -e '.[test,figures]'
	touch $@ $(VENV)/.installed

# The Khronos glTF validator (npm) that the glTF tests run with node; installed once, skipped without npm.
NODE_DIR := .node
$(NODE_DIR)/node_modules/gltf-validator/package.json:
	@if command -v npm >/dev/null 2>&1; then npm install --silent --prefix $(NODE_DIR) gltf-validator || \
	  echo "npm install gltf-validator failed: the glTF tests will try again and fail"; \
	else echo "npm not found: the glTF validator tests will be skipped"; fi

demo: $(VENV)/.installed
	$(BIN)/deftransfer demo -o $(OUT)

# The picker's window test needs a virtual X display and scripted input (Debian: xvfb, xdotool). Installed
# with apt-get when missing and apt-get exists; without them that test skips.
gui-tools:
	@if ! command -v Xvfb >/dev/null 2>&1 || ! command -v xdotool >/dev/null 2>&1; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing xvfb and xdotool for the picker's window test"; \
	    (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb xdotool >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb xdotool >/dev/null 2>&1)) || \
	    echo "could not install xvfb and xdotool: the picker's window test will skip"; \
	  fi; \
	fi

test: $(VENV)/.installed-test gui-tools $(NODE_DIR)/node_modules/gltf-validator/package.json
	$(BIN)/python -m pytest

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests scripts
	$(BIN)/ruff format --check src tests scripts

clean:
	rm -rf $(VENV) $(NODE_DIR) $(OUT) .pytest_cache .ruff_cache .hypothesis build \
	  src/deftransfer/_native_*.so src/deftransfer/_native_build.json
