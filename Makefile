# Every target sets up its own virtual environment first (created once, reused after).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup bytecode browser run test bench soak studies lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip==26.3
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev,dask]'
	touch $(STAMP)

# The live view's charts: uPlot from npm, copied into the package (served from there: no CDN).
UPLOT_VERSION := 1.6.32
VENDOR := hil_bridge/live/static/vendor
$(VENDOR)/uPlot.iife.min.js: Makefile
	npm install --silent --no-audit --no-fund --prefix build/npm uplot@$(UPLOT_VERSION)
	mkdir -p $(VENDOR)
	cp build/npm/node_modules/uplot/dist/uPlot.iife.min.js build/npm/node_modules/uplot/dist/uPlot.min.css \
	    build/npm/node_modules/uplot/LICENSE $(VENDOR)/

# The browser tests' browser (tests/test_live.py): Debian's chromium, installed when missing and
# this is root; elsewhere the tests skip, saying why.
browser:
	@if [ ! -x /usr/bin/chromium ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -q && apt-get install -y -q chromium; fi

# Our packages' bytecode, written ahead (quick when it is up to date). An editable install has none,
# and where PYTHONDONTWRITEBYTECODE is set no process writes it: every process a run starts then
# compiles each of our modules from source, about 0.2 s of CPU per `hil run` of three processes.
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q plant_node controller_node pairings hil_bridge

setup: $(STAMP) bytecode $(VENDOR)/uPlot.iife.min.js browser

## run: the thesis's headline: SC-PSO against PID and SMC on the helix, ideal and over the
## emulated DS1104 bench, every run over two processes in lockstep (about a minute)
run: $(STAMP) bytecode
	$(BIN)/hil table configs/quadrotor-pid.toml configs/quadrotor-smc.toml configs/quadrotor-sc-pso.toml \
	    --with-bench configs/quadrotor-pid-ds1104.toml --hil

## test: the whole test suite (end-to-end tests start real processes on loopback), one worker
## process per CPU and one more (pytest-xdist; TEST_JOBS=0 runs it in one process, one test at a
## time). The extra worker fills the CPU a test leaves idle while it waits for a timeout or a grace
## period (an autopilot that never connects, a stalled peer): 134 s against 143 s on 2 CPUs.
TEST_JOBS ?= $(shell expr $$(nproc) + 1)
test: setup
	$(BIN)/python -m pytest -n $(TEST_JOBS) --dist worksteal

## bench: loop rate against a bare ping-pong, real-time pacing, chains, swarm and tuning, plant cost,
## the filter against real time (about 3 minutes)
bench: $(STAMP) bytecode
	$(BIN)/hil bench

## soak: the quadrotor at 1 kHz in real time for an hour, each node's RSS, descriptors and misses
## sampled every minute, then a verdict (not in CI; SOAK_S=600 for a shorter one)
SOAK_S ?= 3600
soak: $(STAMP)
	$(BIN)/hil soak configs/quadrotor-pid.toml --duration $(SOAK_S)

## studies: the README's study tables (Studies, Tables): every margin search into runs/studies/, two at
## a time (an hour or more on 2 CPUs; a search already done is kept), then the tables (runs/studies/tables.md)
studies: $(STAMP)
	nice -n 19 $(BIN)/python tools/studies.py --jobs 2

## lint: ruff and mypy --strict
lint: $(STAMP)
	$(BIN)/ruff check plant_node controller_node pairings hil_bridge tests
	$(BIN)/mypy

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
