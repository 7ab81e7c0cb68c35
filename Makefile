# Quick start (fresh machine, Python 3.11):
#   make demo   -> set up .venv and run the main job on the bundled sample scene
#   make test   -> set up .venv and run the test suite (the command CI runs)
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
SCENE ?= data_samples/toy_room
OUT ?= out/toy_room

.PHONY: setup demo lint test test-all clean

$(BIN)/.installed: pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (or run: make PYTHON=python3 ...)"; exit 1; }
	@# open3d needs the system library libusb-1.0; install it where missing and we are root
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			(apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq libusb-1.0-0 >/dev/null)) ; \
		else echo "warning: libusb-1.0 missing; open3d features need it (apt-get install libusb-1.0-0)"; fi; fi
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	@# compile the numba kernels (BiNI, bundle adjustment) once (cached beside the sources), so the first run does not pay it
	$(BIN)/python -c "from recon import bini; from calib import bundle; bini.warm_up(); bundle.warm_up()"
	@touch $@

setup: $(BIN)/.installed

demo: setup
	$(BIN)/run_sparse_recon $(SCENE) -o $(OUT) --overwrite

lint: setup
	$(BIN)/ruff check .

test: setup lint
	$(BIN)/python -m pytest -q

test-all: setup
	$(BIN)/python -m pytest -q -m ""

clean:
	rm -rf $(VENV) out
