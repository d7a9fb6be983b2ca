# Every target sets up its own virtual environment first (created once, reused after).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup run test bench soak studies lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --upgrade pip==26.3
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev,dask]'
	touch $(STAMP)

setup: $(STAMP)

## run: the thesis's headline: SC-PSO against PID and SMC on the helix, ideal and over the
## emulated DS1104 bench, every run over two processes in lockstep (about a minute)
run: $(STAMP)
	$(BIN)/hil table configs/quadrotor-pid.toml configs/quadrotor-smc.toml configs/quadrotor-sc-pso.toml \
	    --with-bench configs/quadrotor-pid-ds1104.toml --hil

## test: the whole test suite (end-to-end tests start real processes on loopback), one worker
## process per CPU (pytest-xdist; TEST_JOBS=0 runs it in one process, one test at a time)
TEST_JOBS ?= auto
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_JOBS) --dist worksteal

## bench: loop rate against a bare ping-pong, real-time pacing, chains, swarm and tuning, plant cost,
## the filter against real time (about 3 minutes)
bench: $(STAMP)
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
