# Two commands on a fresh machine:
#   make serve   set up and run the worker (models are built on first use)
#   make test    set up and run the test suite (what CI runs)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: setup setup-test system-test-deps js-test-deps serve test lint

$(VENV)/.stamp-base: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.stamp-test: $(VENV)/.stamp-base
	$(PY) -m pip install -q -e '.[test,train]'
	touch $@

setup: $(VENV)/.stamp-base

setup-test: $(VENV)/.stamp-test system-test-deps js-test-deps

# npm packages the tests read our files with (tests/js/package.json, pinned by its lock):
# the Khronos glTF-Validator, three.js and three-vrm-animation.
js-test-deps:
	@if [ -f tests/js/package-lock.json ] && command -v npm >/dev/null; then \
	  npm ci --prefix tests/js --no-audit --no-fund --silent; fi

# Debian packages the tests use: real sample media (opencv-doc: vtest.avi), a real browser
# (chromium) for the viewer page, and Blender, whose own importers read our BVH and GLB files
# (its glTF add-on needs Debian's python3-numpy).
system-test-deps:
	@if { [ ! -e /usr/share/doc/opencv-doc/examples/data/vtest.avi ] || [ ! -x /usr/bin/chromium ] \
	  || [ ! -x /usr/bin/blender ] || [ ! -d /usr/lib/python3/dist-packages/numpy ]; } && command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	  opencv-doc chromium blender python3-numpy >/dev/null; fi

serve: setup
	$(VENV)/bin/xnect serve

test: setup-test
	$(PY) -m ruff check .
	$(PY) -m mypy
	$(PY) -m pytest

lint: setup-test
	$(PY) -m ruff check . && $(PY) -m ruff format --check . && $(PY) -m mypy
