# Every command is a target; CI (.ci/run) calls `make test`, exactly what the README tells a newcomer.
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
# Headless MuJoCo rendering uses Mesa's EGL (software llvmpipe on a machine without a GPU).
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
# Debian packages: Mesa for headless MuJoCo, Redis for the session store and its tests,
# docker-compose (v1) to validate the compose file without a Docker engine, Chromium and its
# WebDriver for the admin pages' browser test (the test never downloads a browser).
APT_PACKAGES := libosmesa6 libegl1 libgl1 libglx-mesa0 libegl-mesa0 redis-server docker-compose chromium chromium-driver
TORCH_PIN := torch==2.13.0

.PHONY: help setup lint typecheck proto proto-check test test-fast demo bench artifacts evidence clean

help:
	@echo "make demo   - set up and run the end-to-end demo"
	@echo "make test   - set up, lint, type-check, check generated code, run the whole test suite"
	@echo "make bench  - run the benchmarks, writing results/*.json"
	@echo "make proto  - regenerate rewind/api/v1 from proto/"
	@echo "make artifacts - train and calibrate every task's models (long)"
	@echo "make evidence  - the paper's tables for every shipped model -> results/ (long)"

setup: $(STAMP)

$(STAMP): pyproject.toml
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
	    echo "installing Debian packages: $(APT_PACKAGES)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(APT_PACKAGES) >/dev/null; \
	  fi; \
	else \
	  echo "not root: install these Debian packages yourself if missing: $(APT_PACKAGES)"; \
	fi
	@[ -x $(PY) ] || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# A GPU user may install their own torch first; otherwise pin the CPU wheel (an unpinned torch pulls CUDA).
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q $(TORCH_PIN)
	$(PY) -m pip install -q -e '.[all,dev]'
	@touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: setup
	$(VENV)/bin/mypy

proto: setup
	PYTHON=$(PY) tools/gen_proto.sh

proto-check: setup
	$(VENV)/bin/buf lint
	@tmp=$$(mktemp -d) && PYTHON=$(PY) tools/gen_proto.sh $$tmp >/dev/null && \
	  for f in $$tmp/rewind/api/v1/*; do \
	    cmp -s $$f rewind/api/v1/$$(basename $$f) || { echo "generated code is stale: $$(basename $$f) (run make proto)"; rm -rf $$tmp; exit 1; }; \
	  done; \
	  n=$$(ls rewind/api/v1/*_pb2*.py* | wc -l); m=$$(ls $$tmp/rewind/api/v1/* | wc -l); rm -rf $$tmp; \
	  [ $$n = $$m ] || { echo "rewind/api/v1 has $$n generated files, protoc makes $$m"; exit 1; }; \
	  echo "generated code up to date"

test: setup lint typecheck proto-check
	$(PY) -m pytest

test-fast: setup
	$(PY) -m pytest -x -q

demo: setup
	$(VENV)/bin/rewind demo

bench: setup
	@mkdir -p results
	@for b in core_bench sim_bench policy_bench services_bench; do \
	  if [ -f benchmarks/$$b.py ]; then echo "== $$b"; $(PY) -m benchmarks.$$b || exit 1; \
	  else echo "== $$b: not written yet, skipped"; fi; \
	done

artifacts: setup
	@if [ -f tools/make_artifacts.sh ]; then PYTHON=$(PY) tools/make_artifacts.sh; \
	else echo "make artifacts: the training pipeline has not landed yet (issue: policies)"; exit 1; fi

evidence: setup
	PYTHON=$(PY) tools/run_evidence.sh

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache build *.egg-info
