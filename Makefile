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

$(STAMP): $(BIN)/python pyproject.toml tests/foxglove_reader/package-lock.json
	$(BIN)/python -m pip install --quiet -e '.[test]'
	npm ci --prefix tests/foxglove_reader --no-audit --no-fund --silent
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/flysend demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n $(JOBS) -q

bench: $(STAMP)
	$(BIN)/flysend bench --out out/bench

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
