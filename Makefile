# qbfd: two commands set everything up on a fresh machine.
#   make test   installs (if needed) and runs the whole suite
#   make demo   runs the live demo on loopback (DURATION=240 seconds by default)

PYTHON ?= python3
DURATION ?= 240
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

BENCH_STAMP := $(VENV)/.installed-bench

.PHONY: install test demo bench soak clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,plot]'
	touch $(STAMP)

install: $(STAMP)

# in two workers, then the latency tests with nothing beside them (tests/conftest.py)
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m "not alone"
	$(PY) -m pytest -q -m alone

# router, two simulated robots with a failure schedule, agents, diagnoser and
# the live view on loopback; prints live correctness and detection latency
demo: $(STAMP)
	$(PY) -m qbfd sim demo --duration $(DURATION)

# what the benchmarks need beyond the suite's packages (pyproject.toml: bench)
$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	touch $(BENCH_STAMP)

# speed, as ratios against a baseline measured side by side in the same run;
# figures in bench/results.json (the agent and detection benchmarks install
# Debian's prometheus and prometheus-process-exporter when missing)
bench: $(BENCH_STAMP)
	$(PY) -m qbfd.bench.filter
	$(PY) -m qbfd.bench.diagnoser
	$(PY) -m qbfd.bench.decode
	$(PY) -m qbfd.bench.recombination
	$(PY) -m qbfd.bench.receive
	$(PY) -m qbfd.bench.shards
	$(PY) -m qbfd.bench.pipeline
	$(PY) -m qbfd.agent.bench
	$(PY) -m qbfd.bench.agent
	$(PY) -m qbfd.bench.detection

# 100 robots x 10 components at 1 Hz through one diagnoser for 10 minutes, failures injected (MINUTES=10)
MINUTES ?= 10
soak: $(STAMP)
	$(PY) -m qbfd.bench.soak --minutes $(MINUTES)

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
