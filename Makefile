# pepperq — the two commands that matter: `make demo` and `make test`. Both set up everything from a bare
# machine with Python 3.11 and the package registries.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export PREFECT_LOGGING_LEVEL ?= WARNING
# Prefect gives its ephemeral server 20 s to start; on a loaded 2-core machine that is not always enough.
export PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS ?= 120

.PHONY: install demo demo-farm test test-fast bench browser clean help

help:
	@echo "make demo   - simulate a small farm for a few nights and run the nightly flow on it"
	@echo "              (reports in build/demo/store/reports/; e.g. make demo DEMO_ARGS=\"--reports-dir reports\")"
	@echo "make demo-farm - the farm's truth loop: hand counts, select-frames, fine-tune, promote, rerun"
	@echo "make test   - run the test suite"
	@echo "make bench  - run the benchmarks (results in benchmarks/results/)"

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) (Python 3.11) on PATH, or run: make PYTHON=/path/to/python3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --upgrade pip >/dev/null
	$(PY) -m pip install -e '.[test,mot,scale]'
	@# trackers / trackeval want opencv-python (GUI); one cv2 build only: ours is the headless (pyproject's mot extra).
	$(PY) -m pip install --no-deps 'trackers>=2.6,<3' 'trackeval>=1.3,<2'
	@if $(PY) -m pip show -q opencv-python >/dev/null 2>&1; then \
	  $(PY) -m pip uninstall -y -q opencv-python && $(PY) -m pip install -q --force-reinstall --no-deps opencv-python-headless; fi
	@touch $(STAMP)

install: $(STAMP)

# Headless Chromium for the report rendering tests (Debian package; the tests skip only where apt is absent).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	      || echo "warning: could not install chromium; browser tests will be skipped"; \
	  else echo "note: chromium not installed and cannot apt-get; browser tests will be skipped"; fi; }

demo: $(STAMP)
	@# Prefect creates its home folder but not the parents: on a fresh clone work/ does not exist yet.
	@mkdir -p "$${PREFECT_HOME:-$(CURDIR)/work/prefect-home}"
	PREFECT_HOME=$${PREFECT_HOME:-$(CURDIR)/work/prefect-home} $(PY) -m flows.demo $(DEMO_ARGS)

# The farm's own truth loop on a simulated farm in another look (flows/demo_farm.py; about 20 min on 2 cores).
demo-farm: $(STAMP)
	@mkdir -p "$${PREFECT_HOME:-$(CURDIR)/work/prefect-home}"
	PREFECT_HOME=$${PREFECT_HOME:-$(CURDIR)/work/prefect-home} $(PY) -m flows.demo_farm

test: $(STAMP) browser
	PREFECT_HOME=$$(mktemp -d) $(PY) -m pytest -q --timeout=900

test-fast: $(STAMP)
	PREFECT_HOME=$$(mktemp -d) $(PY) -m pytest -q -m "not slow" -x

bench: $(STAMP)
	@mkdir -p benchmarks/results
	@for b in benchmarks/bench_*.py; do echo "== $$b"; nice -n 5 $(PY) $$b || exit 1; done
	@echo "results in benchmarks/results/"

clean:
	rm -rf work .pytest_cache
