# One-command set-up: every target creates .venv and installs the project into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
JOBS ?= 2

.PHONY: demo test install bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Byte-compile the project at install time: a process reads the .pyc when present, even under
# PYTHONDONTWRITEBYTECODE=1 (which only stops writing them), so no start-up recompiles the
# 1.8 MB generated dialect (protocol/dialect/flysend_v20.py) and the rest; see README, Performance.
COMPILE := protocol services sim_vehicles

$(STAMP): $(BIN)/python pyproject.toml setup.py tests/foxglove_reader/package-lock.json
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -m compileall -q $(COMPILE)
	npm ci --prefix tests/foxglove_reader --no-audit --no-fund --silent
	touch $(STAMP)

install: $(STAMP)
	$(BIN)/python -m compileall -q $(COMPILE)

demo: $(STAMP)
	$(BIN)/flysend demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n $(JOBS) -q

bench: $(STAMP)
	$(BIN)/flysend bench --out out/bench

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
