# Quick start: `make demo` (set up, run the bundled example) and `make test` (set up, run all tests).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= demo-out

.PHONY: demo test lint clean gui-tools blender-extension

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The package with its core dependencies (wheels from the registry): what the demo needs. The install
# builds the compiled kernels in place (setup.py), again whenever their source or the build changes.
NATIVE := setup.py src/deftransfer/_native.c

$(VENV)/.installed: pyproject.toml $(NATIVE) | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# ... plus every extra and the test tools (and matplotlib, so that the figure scripts' test runs too),
# the build backend itself (tests/test_wheel.py builds the wheel without fetching anything), and
# Blender as a Python module for the add-on's tests (bpy: Python 3.11 only, with numpy < 2). Where
# bpy cannot be installed, the rest is installed without it and the Blender tests skip.
$(VENV)/.installed-test: pyproject.toml $(NATIVE) | $(BIN)/python
	$(BIN)/python -m pip install --quiet 'setuptools>=77'
	$(BIN)/python -m pip install --quiet -e '.[all,test,figures,blender]' || \
	  (echo "bpy could not be installed: the Blender tests will be skipped" && \
	   $(BIN)/python -m pip install --quiet -e '.[all,test,figures]')
	touch $@ $(VENV)/.installed

# The wheels the Blender extension bundles for this machine's platform, for the packaging test (which
# never reaches the network); skipped without bpy.
BLENDER_WHEELS := .blender-wheels
$(BLENDER_WHEELS)/.done: scripts/assets/build_blender_extension.py | $(VENV)/.installed-test
	@if $(BIN)/python -c 'import bpy' >/dev/null 2>&1; then \
	  $(BIN)/python scripts/assets/build_blender_extension.py --download-only --host --wheels $(BLENDER_WHEELS) && touch $@ || \
	  echo "could not download the extension's wheels: the packaging test will skip"; \
	else echo "bpy not installed: the Blender packaging test will be skipped"; fi

# The Blender extension, one zip per platform (downloads the wheels it bundles).
blender-extension: $(VENV)/.installed-test
	$(BIN)/python scripts/assets/build_blender_extension.py --wheels $(BLENDER_WHEELS) --out dist/blender

# The Khronos glTF validator (npm) that the glTF tests run with node: the exact version and its hash in
# tests/node/ (package.json, package-lock.json), installed with `npm ci` into .node/ at set-up, again when
# the pin changes; the tests never install it. Without npm its tests skip; a failed install stops here.
NODE_DIR := .node
NODE_PIN := tests/node/package.json tests/node/package-lock.json
$(NODE_DIR)/node_modules/gltf-validator/package.json: $(NODE_PIN)
	@if command -v npm >/dev/null 2>&1; then \
	  rm -rf $(NODE_DIR) && mkdir -p $(NODE_DIR) && cp $(NODE_PIN) $(NODE_DIR)/ && \
	  npm ci --loglevel=error --no-audit --no-fund --prefix $(NODE_DIR) && touch $@; \
	else echo "npm not found: the glTF validator tests will be skipped"; fi

.PHONY: gltf-validator
gltf-validator: $(NODE_DIR)/node_modules/gltf-validator/package.json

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

test: $(VENV)/.installed-test gui-tools $(NODE_DIR)/node_modules/gltf-validator/package.json $(BLENDER_WHEELS)/.done
	$(BIN)/python -m pytest

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests scripts
	$(BIN)/ruff format --check src tests scripts

clean:
	rm -rf $(VENV) $(NODE_DIR) $(BLENDER_WHEELS) $(OUT) .pytest_cache .ruff_cache .hypothesis build \
	  src/deftransfer/_native_*.so src/deftransfer/_native_build.json
