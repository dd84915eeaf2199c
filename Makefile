# Two commands: `make run` (the whole DVC pipeline) and `make test` (the test suite).
# `make run` installs requirements.txt (runtime + [pipeline]); `make test` adds
# requirements-test.txt ([test]). Each stamp is remade when a requirements file it installs, or
# pyproject.toml, changes.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# Tests never reach a model hub: load only cached weights, and name what is missing.
TEST_ENV := AFFORDTISSUE_OFFLINE=1 HF_HUB_OFFLINE=1
# pytest-xdist: one worker per core, tests handed out one at a time (conftest puts the longest
# first); `make test PYTEST_ARGS=` runs them in one process.
PYTEST_ARGS ?= -n auto --maxschedchunk 1

.PHONY: run test install install-test bench bench-scale clean-venv

$(STAMP): requirements.txt pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

$(TEST_STAMP): $(STAMP) requirements.txt requirements-test.txt pyproject.toml
	$(BIN)/python -m pip install --quiet -r requirements-test.txt
	touch $(TEST_STAMP)

install: $(STAMP)

install-test: $(TEST_STAMP)

run: $(STAMP)
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro

test: $(TEST_STAMP)
	PATH="$(CURDIR)/$(BIN):$$PATH" $(TEST_ENV) $(BIN)/python -m pytest $(PYTEST_ARGS)

# bench_metrics.py compares with MONAI, a test dependency. bench_repro.py needs a second checkout
# (--base) and takes about 40 minutes: run it by hand (docs/scale.md).
bench: $(TEST_STAMP)
	for b in benchmarks/bench_*.py; do case $$b in benchmarks/bench_scale.py|benchmarks/bench_repro.py) continue;; esac; \
		PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/python $$b || exit 1; done

# The scale benchmark runs the whole synthetic benchmark at 1x, 4x and 16x: about an hour on 2 cores.
bench-scale: $(TEST_STAMP)
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/python benchmarks/bench_scale.py

clean-venv:
	rm -rf $(VENV)
