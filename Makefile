# Two set-up commands: `make demo` and `make test`. Each bootstraps .venv from pyproject.toml
# on first use (and again whenever pyproject.toml changes), using only python3 -m venv and pip:
# pip fetches uv from PyPI, and uv installs the project (the same requirements, several times
# faster than pip); where uv cannot be had, pip installs it.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: demo test check lint venv bench results clean

# Every process the tests start imports numpy, scipy, numba, pymavlink and zenoh: without
# bytecode files each one compiles those sources again (about 2 s of CPU a process), and an
# environment with PYTHONDONTWRITEBYTECODE set never writes them. So the install compiles the
# packages' bytecode and this project's, and make's commands may write bytecode.
unexport PYTHONDONTWRITEBYTECODE
SOURCES := gcs rover_model sitl_rover mocap_bridge filters rover_common

$(STAMP): pyproject.toml config/uv_overrides.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q 'uv>=0.4,<1' \
	  && $(PY) -m uv pip install --python $(PY) -q --compile-bytecode --override config/uv_overrides.txt -e '.[test]' \
	  || { $(PY) -m pip install --disable-pip-version-check -q --upgrade pip \
	       && $(PY) -m pip install --disable-pip-version-check -q --compile -e '.[test]'; }
	$(PY) -m compileall -q -j 0 $(SOURCES) > /dev/null
	# compile the model kernel once into its numba cache, so no test or process pays it: two
	# processes on disjoint entry points (rover_model.dynamics.WARM_UP_GROUPS), one per core
	$(PY) -c "from rover_model.dynamics import warm_up; warm_up(('scalar', 'grid', 'slew'))" & pid=$$!; \
	  $(PY) -c "from rover_model.dynamics import warm_up; warm_up(('rows', 'threaded'))" && wait $$pid
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rover-gcs demo

# The edit loop: the linter, then the unit and property tests (no real processes, no whole
# fits: everything marked integration, e2e or heavy stays out) on both cores, within a minute.
UNIT := not integration and not e2e and not heavy

lint: $(STAMP)
	$(VENV)/bin/ruff check .

check: lint
	$(PY) -m pytest -q -n 2 --timeout=120 --durations=5 -m "$(UNIT)" $(PYTEST_ARGS)

# Everything: the linter, unit and loopback integration tests in parallel (three workers on two
# cores: the loopback tests spend much of their time waiting for processes), then the e2e runs
# that need the machine to themselves (`alone`: the live drills, whose diagnoses take both cores,
# and the tracking runs, which hold the frame timing) one at a time, then the other end-to-end
# runs of the three processes two at a time (one keeps well under a core busy, most of it waiting
# on the clock). --dist loadgroup hands out one test at a time in collection order
# (the `heavy` ones first, tests/conftest.py), so every worker stays busy to the end.
# The e2e runs collect only the test files that mark an e2e test (collecting all of them costs
# each pytest process seconds of imports); the markers still select. PYTEST_ARGS naming test
# paths (tests/...) gives the paths instead.
E2E_FILES := $(if $(filter tests/%,$(PYTEST_ARGS)),,$(shell grep -l 'pytest.mark.e2e' tests/test_*.py))

test: lint
	$(PY) -m pytest -q -n 3 --dist loadgroup --timeout=600 --durations=15 -m "not e2e" $(PYTEST_ARGS)
	$(PY) -m pytest -q --timeout=600 --durations=5 -m "e2e and alone" $(PYTEST_ARGS) $(E2E_FILES)
	$(PY) -m pytest -q -n 2 --dist loadgroup --timeout=600 --durations=10 -m "e2e and not alone" $(PYTEST_ARGS) $(E2E_FILES)

bench: $(STAMP)
	$(VENV)/bin/rover-gcs bench observers
	$(VENV)/bin/rover-gcs bench speed

# docs/RESULTS.md: every benchmark with --json into $(RESULTS_DIR) (stamped with the commit and
# the machine), then the page rendered from those files alone. RESULTS_ONLY=observers,speed
# runs a subset (the page then shows only what that directory holds).
RESULTS_DIR ?= runs/results
RESULTS_ONLY ?=
results: $(STAMP)
	$(VENV)/bin/rover-gcs results --run --from $(RESULTS_DIR) $(if $(RESULTS_ONLY),--only $(RESULTS_ONLY)) -o docs/RESULTS.md

clean:
	rm -rf $(VENV) runs .pytest_cache
