# Two entry points: `make run` (the main job) and `make test` (the test suite).
# Each creates .venv and installs what it needs; the CPU build of torch is installed first so a
# bare torch requirement does not pull a multi-GB CUDA build.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_CPU ?= torch==2.13.0

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install -q "$(TORCH_CPU)"
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

install: $(BIN)/.installed

# The Mixline pipeline on the CPU default (hours; run it again to resume: every step is cached).
# PRESET=smoke runs the same recipe in a few minutes.
PRESET ?= cpu
run: install
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/mixline run --preset $(PRESET) --out runs/mixline-$(PRESET)

test: install
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest -q

# ruff with the rule sets in pyproject.toml, and the layer contracts of DESIGN.md (import-linter,
# [tool.importlinter] in pyproject.toml); CI runs both before the tests
lint: install
	$(BIN)/ruff check src tests benchmarks tools
	$(BIN)/lint-imports

# d3rlpy (the optional extra `d3rlpy`) beside mixline in .venv-d3rlpy: it pins gymnasium 1.0.0
D3_VENV := .venv-d3rlpy
$(D3_VENV)/bin/.installed: pyproject.toml
	test -x $(D3_VENV)/bin/python || $(PY) -m venv $(D3_VENV)
	$(D3_VENV)/bin/python -m pip install -q --upgrade pip
	$(D3_VENV)/bin/python -c "import torch" 2>/dev/null || $(D3_VENV)/bin/python -m pip install -q "$(TORCH_CPU)"
	$(D3_VENV)/bin/python -m pip install -q -e ".[d3rlpy]"
	touch $@

d3rlpy: $(D3_VENV)/bin/.installed

.PHONY: install run test lint d3rlpy
