# RT-Cache: `make demo` runs the main job end to end on embedded defaults; `make test` runs the tests.
# Both create .venv at the repo root from the pinned requirements when it is missing or stale.
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
MONGO_VENV := .venv-mongo
MONGO_STAMP := $(MONGO_VENV)/.installed
DEMO_DIR ?= demo-data

.PHONY: venv demo test lint bench clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-lock.txt pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found (RT-Cache needs Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.txt -c requirements-lock.txt 2>&1 | sed '/^WARNING: Location/d'
	$(PY) -m pip install -q --no-deps --no-build-isolation -e . 2>&1 | sed '/^WARNING: Location/d'
	$(PY) -m pip check 2>&1 | sed '/^WARNING: Location/d'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m flows.demo --out $(DEMO_DIR)

# the test-only MongoDB server (SecantusDB, a separate process; requirements-test-mongo.txt)
$(MONGO_STAMP): requirements-test-mongo.txt
	test -x $(MONGO_VENV)/bin/python || $(PYTHON) -m venv $(MONGO_VENV)
	$(MONGO_VENV)/bin/python -m pip install -q --pre -r requirements-test-mongo.txt 2>&1 | sed '/^WARNING: Location/d'
	touch $(MONGO_STAMP)

test: lint $(STAMP) $(MONGO_STAMP)
	RTCACHE_TEST_SECANTUSD=$(abspath $(MONGO_VENV))/bin/secantusd-py $(PY) -m pytest $(PYTEST_ARGS)

# the layer rules (import-linter contracts in pyproject.toml), then ruff's lint and format checks
lint: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) bench/ingest.py

clean:
	rm -rf $(VENV) $(MONGO_VENV) $(DEMO_DIR) .rtcache
