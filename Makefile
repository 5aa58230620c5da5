# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-loaded bench lint vcan test-vcan montecarlo clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/vstb demo

# pytest-randomly shuffles the order and prints "Using --randomly-seed=N" first; `make test SEED=N` repeats it.
# TEST_WORKERS pytest-xdist processes share the files (a file's tests stay together, with their module
# fixtures): most tests wait on processes they started, so 2 on 2 cores took 10 min where 1 took 16 (README).
# TEST_WORKERS=0 runs the suite in this one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(PY) -m pytest --junitxml=out/test-results.xml -n $(TEST_WORKERS) --dist loadfile \
		$(if $(SEED),-p randomly --randomly-seed=$(SEED),)

# The whole suite beside `make bench`'s busy-loop load (BUSY CPU-bound processes for as long as it runs):
# the suite has no timed test, so it must pass on a starved CPU too.
BUSY ?= 2
test-loaded: $(STAMP)
	$(PY) -m benchmarks.loaded -n $(BUSY) -- $(PY) -m pytest -p no:cacheprovider $(if $(SEED),-p randomly --randomly-seed=$(SEED),)

bench: $(STAMP)
	$(VENV)/bin/vstb bench --json out/bench.json --markdown out/bench.md

# Flakiness, measured: the kinematic campaign SOAK_KIN times and the physics one SOAK_PHYS times (--jobs 2,
# same seed); lists every test whose verdict (or end truth pose, or end tick) differs between runs.
# out/soak/soak.md. SOAK_ONLY="T4.4 T4.8" runs only those scenarios/tests (as vstb campaign --only).
.PHONY: soak
SOAK_KIN ?= 20
SOAK_PHYS ?= 5
SOAK_ONLY ?=
soak: $(STAMP)
	$(PY) -m procedures.soak --kinematic $(SOAK_KIN) --physics $(SOAK_PHYS) --jobs 2 --out out/soak \
		$(if $(strip $(SOAK_ONLY)),--only $(SOAK_ONLY))

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

vcan: $(STAMP)
	$(VENV)/bin/vstb vcan

# The socketcan tests on a real vcan0, in a User-Mode Linux guest (installs it; skips where it cannot).
test-vcan: $(STAMP)
	bash ci/vcan_vm.sh

# Monte Carlo V&V: MC_RUNS (test, draw) runs (default: vstb montecarlo's, 200) of the ARC_TO / ARC_UNTIL_TO
# tests on the default Mars Yard dispersions, kinematic plant, one local Dask worker per core
# -> out/montecarlo (README "Monte Carlo").
MC_RUNS ?=
MC_SEED ?= 0
montecarlo: $(STAMP)
	$(VENV)/bin/vstb montecarlo $(if $(MC_RUNS),--runs $(MC_RUNS),) --seed $(MC_SEED) --plant kinematic \
		--out out/montecarlo

clean:
	rm -rf $(VENV) out runs .pytest_cache .hypothesis
