# The two commands of the README: `make demo` runs a multi-process swarm on the embedded
# Zenoh router and writes its run directory; `make test` runs lint, types and every test tier.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test lint typecheck unit slow bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*; touch $@

demo: venv
	$(VENV)/bin/isapf run collaborative --zis 0.4 --out runs/demo

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: venv
	$(VENV)/bin/mypy

unit: venv
	$(PY) -m pytest -q -m "not slow and not containers and not netns"

slow: venv
	$(PY) -m pytest -q -m "slow or netns"

test: lint typecheck
	$(PY) -m pytest -q -n 2 -m "not netns and not containers" --timeout 900
	$(PY) -m pytest -q -m "netns" --timeout 900

bench: venv
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
