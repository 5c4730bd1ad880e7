# Two set-up commands: `make demo` and `make test`. Each bootstraps .venv from pyproject.toml
# on first use (and again whenever pyproject.toml changes), using only python3 -m venv and pip.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: demo test venv bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q --upgrade pip
	$(PY) -m pip install --disable-pip-version-check -q -e '.[test]'
	# compile the model kernel once into its numba cache, so no test or process pays it
	$(PY) -c "from rover_model.dynamics import warm_up; warm_up()"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rover-gcs demo

# Unit and loopback integration tests in parallel on both cores, then the end-to-end runs of
# the three processes one at a time (each e2e run keeps three processes busy at 10x real time).
# --dist loadgroup hands out one test at a time in collection order (the `heavy` ones first,
# tests/conftest.py); the default `load` sends consecutive chunks and gave one worker them all.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup --timeout=600 --durations=15 -m "not e2e" $(PYTEST_ARGS)
	$(PY) -m pytest -q --timeout=600 --durations=10 -m e2e $(PYTEST_ARGS)

bench: $(STAMP)
	$(VENV)/bin/rover-gcs bench observers
	$(VENV)/bin/rover-gcs bench speed

clean:
	rm -rf $(VENV) runs .pytest_cache
