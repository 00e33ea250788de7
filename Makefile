# The two commands of the README: `make demo` runs a multi-process swarm on the embedded Zenoh
# router and writes its run directory; `make test` runs lint, types and every test tier.
# Both set up what they need on a fresh machine with Python 3.11: the venv, and (as root,
# for the network-namespace and container tiers) the Debian packages below.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
SYSDEPS := iptables iproute2 podman podman-compose debootstrap docker-compose chromium

.PHONY: demo test lint typecheck unit slow netns containers sysdeps nodedeps bench clean venv figures

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*; touch $@

demo: venv
	$(VENV)/bin/isapf run collaborative --zis 0.4 --seed 1 --out runs/demo --force

# Debian packages for the netns (iptables, ip) and containers (podman...) tiers and the view
# page test (chromium); without root
# or apt the tiers skip and say why.
sysdeps:
	@missing=""; for p in $(SYSDEPS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing:$$missing"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null) \
	    || echo "warning: could not install$$missing: the tiers that need them will skip"; \
	else echo "note: not root or no apt: missing$$missing, the netns/containers tiers will skip"; fi

# Foxglove's own client library (npm @foxglove/ws-protocol) for tests/test_view.py, from
# tests/node/package-lock.json; without npm or the registry those tests skip and say why.
nodedeps:
	@if ! command -v npm >/dev/null; then echo "note: no npm: the FoxgloveClient view tests will skip"; \
	elif [ ! -d tests/node/node_modules/@foxglove/ws-protocol ]; then \
	  npm ci --prefix tests/node --no-audit --no-fund >/dev/null \
	    || echo "warning: npm ci in tests/node failed: the FoxgloveClient view tests will skip"; fi

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: venv
	$(VENV)/bin/mypy

unit: venv
	$(PY) -m pytest -q -m "not slow and not containers and not netns"

slow: venv
	$(PY) -m pytest -q -n 2 -m "slow and not containers and not netns"

netns: venv sysdeps
	$(PY) -m pytest -q -m netns --timeout 900

containers: venv sysdeps
	$(PY) -m pytest -q -m containers --timeout 2400

# (pytest exits 5 when a tier selects no test: not a failure)
test: lint typecheck sysdeps nodedeps
	$(PY) -m pytest -q -n 2 -m "not netns and not containers" --timeout 900
	$(PY) -m pytest -q -m netns --timeout 900 || test $$? -eq 5
	$(PY) -m pytest -q -m containers --timeout 2400 || test $$? -eq 5

# Every figure of docs/figures from the current code (numbers.json records the commit that
# made them): the paper's set and the errata studies (isapf reproduce), the errata-6 remedies
# grid and the beyond-the-paper study (isapf sweep + isapf compare, REPRODUCTION.md); the
# sweeps resume in $(FIGWORK). (view_page.png: tests/test_view.py with ISAPF_UPDATE_FIGURES=1.)
FIGS    ?= docs/figures
FIGWORK ?= runs/figures
JOBS    ?= 2
SWEEP    = $(VENV)/bin/isapf sweep --runs 20 --jobs $(JOBS) --resume --quiet --no-plots
figures: venv
	$(VENV)/bin/isapf reproduce --out $(FIGS) --work $(FIGWORK)/reproduce --jobs $(JOBS) --quiet
	$(SWEEP) noncollaborative --positions estimated --out $(FIGWORK)/remedies --grid zis=0,0.3,0.6,0.9 \
	  --grid attraction=conic,combined --grid fade_is=false,true --grid d_star=1,3
	$(VENV)/bin/isapf compare $(FIGWORK)/remedies --where zis=0.6 \
	  --out $(FIGS)/remedies_compare_z06.png > /dev/null
	for S in noncollaborative collaborative; do \
	  W=$(FIGWORK)/$$S; E="--zis 0:0.9:0.3 --positions estimated"; \
	  $(SWEEP) $$S --zis 0:0.9:0.3 --positions true --out $$W-true && \
	  $(SWEEP) $$S $$E --grid filter=none,ekf --grid adapt_is=false,true \
	    --out $$W-grid && \
	  $(SWEEP) $$S $$E --fade-is --d-star 3 --out $$W-fade && \
	  $(SWEEP) $$S $$E --filter ekf --adapt-is --attraction combined \
	    --goal-confidence 0.9 --out $$W-best && \
	  $(VENV)/bin/isapf compare $$W-true $$W-grid $$W-fade $$W-best --where zis=0.9 \
	    --out $(FIGS)/beyond_$${S}_z09.png > /dev/null || exit 1; \
	done

bench: venv
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache tests/node/node_modules
