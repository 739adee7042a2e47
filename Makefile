# Two entry points: `make demo` and `make test`. Both create .venv and install from pyproject.toml.
# `make docs` builds the documentation site into site/ (warnings are errors).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-floors docs docs-serve bench lint clean

$(STAMP): pyproject.toml hatch_build.py src/jaxcons/_native/build.py $(wildcard src/jaxcons/_native/*.cc)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/jaxcons reproduce --out demo-output

# The suite runs in parallel (pytest-xdist), one worker per core up to 4, each test file on one
# worker (module fixtures are built once), and lists its 30 slowest tests (to keep it short).
# `$(BIN)/python -m pytest -q` runs it in one process. The package's bytecode is written first:
# the suite starts many Python processes (command lines, notebook kernels, several devices), and
# where the environment sets PYTHONDONTWRITEBYTECODE each of them would otherwise compile every
# module of the package from source.
test: $(STAMP)
	$(BIN)/python -m compileall -q src/jaxcons
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile --durations=30

# The core of the suite at the oldest dependency versions pyproject.toml allows (.ci/floors.txt),
# in its own environment.
FLOORS_VENV := .venv-floors
FLOORS_TESTS := tests/test_models.py tests/test_graph.py tests/test_spectral.py \
	tests/test_threshold.py tests/test_moments.py tests/test_simulate.py tests/test_guided.py \
	tests/test_engine.py tests/test_design.py tests/test_lyapunov.py tests/test_results_convention.py
test-floors:
	test -x $(FLOORS_VENV)/bin/python || $(PY) -m venv $(FLOORS_VENV)
	$(FLOORS_VENV)/bin/python -m pip install -q --upgrade pip
	$(FLOORS_VENV)/bin/python -m pip install -q -c .ci/floors.txt -e ".[test]"
	$(FLOORS_VENV)/bin/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile $(FLOORS_TESTS)

# The documentation tools are in the test extra (the test suite builds the site too).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

docs-serve: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[test,bench]"
	$(BIN)/python benchmarks/mc_throughput.py

lint: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[dev]"
	$(BIN)/ruff check src tests benchmarks notebooks docs
	$(BIN)/ruff format --check src tests benchmarks docs/gen_benchmarks.py

clean:
	rm -rf $(VENV) $(FLOORS_VENV) demo-output site
