# make up | make test | make test-fast | make test-docker | make demo | make bench — each creates .venv and installs the project first.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

PROMETHEUS := $(VENV)/opt/prometheus/usr/bin/prometheus
FOXGLOVE_DECODE := $(VENV)/opt/foxglove-decode/node_modules/.package-lock.json
FOXGLOVE_STUDIO := $(VENV)/opt/foxglove-studio/node_modules/.package-lock.json

.PHONY: up demo test test-fast test-docker bench studio chromium clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

up: $(STAMP)
	mkdir -p out
	$(BIN)/maopose up --seconds 30 --summary-json out/up.json

demo: $(STAMP)
	mkdir -p out
	$(BIN)/maopose eval --scene mafia --cameras 5 --frames 100 --seeds 3 \
	    --json out/demo.json --markdown out/demo.md --plot out/demo.png

# The compose tests scrape the services with a real Prometheus: Debian's package, unpacked (not
# installed: no service is started) where none is on the PATH.
$(PROMETHEUS): | $(STAMP)
	@if command -v prometheus >/dev/null; then mkdir -p $(dir $@) && ln -sf "$$(command -v prometheus)" $@; else \
	  mkdir -p $(VENV)/opt && cd $(VENV)/opt && \
	  { apt-get download prometheus 2>/dev/null || { apt-get update -qq && apt-get download prometheus; }; } && \
	  dpkg -x prometheus_*.deb prometheus && rm -f prometheus_*.deb; fi

# The pinned npm packages of deploy/foxglove/decode (the JavaScript libraries the Foxglove app reads
# MCAP with, for a test) and deploy/foxglove/studio (Foxglove Studio 1.48's web bundle, for
# `maopose view` and its tests), installed here where npm is; without npm those tests are skipped.
$(VENV)/opt/foxglove-%/node_modules/.package-lock.json: deploy/foxglove/%/package-lock.json | $(STAMP)
	@if command -v npm >/dev/null; then mkdir -p $(VENV)/opt/foxglove-$* && \
	  cp deploy/foxglove/$*/package.json deploy/foxglove/$*/package-lock.json $(VENV)/opt/foxglove-$*/ && \
	  { npm ci --prefix $(VENV)/opt/foxglove-$* --ignore-scripts --no-audit --no-fund --loglevel=error || \
	    { rm -rf $(VENV)/opt/foxglove-$*/node_modules; echo "npm ci failed: the tests that need deploy/foxglove/$* will be skipped"; }; }; \
	else echo "npm not found: the tests that need deploy/foxglove/$* will be skipped"; fi

# `maopose view --png` and its test draw the app in headless Chromium: the one on the PATH, or
# Debian's package, installed where this runs as root with apt (the 3D panel needs its WebGL).
chromium:
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	    { export DEBIAN_FRONTEND=noninteractive; apt-get install -y -qq chromium >/dev/null 2>&1 || \
	      { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }; }; } || \
	  echo "no chromium, and none installable here: the test that opens a session in Foxglove Studio will be skipped"

studio: $(FOXGLOVE_STUDIO) chromium

test: $(STAMP) $(PROMETHEUS) $(FOXGLOVE_DECODE) studio
	$(BIN)/python -m pytest

# the tests that start no stack, containers, browser or training (under a minute)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

# compose.yaml under a Docker engine of your own: builds the image, pulls the router's and
# Prometheus' images, runs the stack in containers (tests/test_docker.py)
test-docker: $(STAMP)
	MAOPOSE_TEST_DOCKER=1 $(BIN)/python -m pytest tests/test_docker.py

bench: $(STAMP)
	mkdir -p out
	$(BIN)/maopose bench fusion --out out/bench-fusion.json
	$(BIN)/maopose bench env --out out/bench-env.json
	$(BIN)/maopose bench pipeline --seconds 30 --rate 10 --out out/bench-pipeline-10hz.json
	$(BIN)/maopose bench pipeline --seconds 30 --rate 0 --out out/bench-pipeline-free.json

clean:
	rm -rf $(VENV) out
