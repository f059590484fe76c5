# Apadana — `make run` sets everything up and serves http://127.0.0.1:8000; `make test` checks it all.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
APT_PACKAGES := python3-venv redis-server chromium nodejs npm libegl1 libgl1-mesa-dri libgles2
PORT ?= 8000
DATA ?= data

.PHONY: setup apt python frontend run worker test lint typecheck pytest bench device-carve clean

setup: apt python frontend

# Debian packages: Redis (tests, and the Redis broker), Chromium (browser tests), Node (frontend
# build), Mesa EGL (GPU stages on llvmpipe). Installs only what is missing.
apt:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v node >/dev/null && command -v npm >/dev/null; then missing=$$(echo $$missing | tr ' ' '\n' | grep -v -x -e nodejs -e npm | tr '\n' ' '); fi; \
	fi; \
	if [ -n "$$(echo $$missing)" ]; then \
	  echo "apt: installing$$missing"; SUDO=$$([ $$(id -u) = 0 ] || echo sudo); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

python: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.lock
	$(BIN)/pip install -q --no-deps -e .
	touch $@

frontend: frontend/dist/index.html

frontend/dist/index.html: frontend/package.json frontend/package-lock.json frontend/index.html $(shell find frontend/src -type f 2>/dev/null) frontend/vite.config.js
	cd frontend && npm ci --no-audit --no-fund --loglevel=error && npm run build --silent
	touch $@

run: setup
	$(BIN)/apadana serve --port $(PORT) --data $(DATA)

worker: setup
	$(BIN)/apadana worker --data $(DATA)

lint: python
	$(BIN)/ruff check backend worker tests
	$(BIN)/ruff format --check backend worker tests

typecheck: python
	$(BIN)/mypy

pytest: setup
	$(BIN)/python -m pytest -q -ra --durations=15

test: setup lint typecheck pytest

bench: setup
	mkdir -p bench
	$(BIN)/python -m worker.bench --out bench/track.json
	$(BIN)/python -m worker.bench_calibrate --pycolmap --out bench/calibrate.json
	$(BIN)/python -m worker.bench_carve --out bench/carve.json
	$(BIN)/python -m worker.bench_mesh --out bench/mesh.json
	$(BIN)/python -m worker.bench_pipeline --out bench/pipeline.json
	$(BIN)/python -m worker.bench_load --out bench/load.json
	$(BIN)/python frontend/e2e/bench_viewer.py --out bench/viewer.json

# the carve speed case packed for a GPU machine (docs/stages.md, "On a GPU machine")
device-carve: setup
	bash tools/device_carve/prepare.sh

clean:
	rm -rf $(VENV) frontend/node_modules frontend/dist .mypy_cache .ruff_cache .pytest_cache
