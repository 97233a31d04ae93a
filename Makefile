# The two commands: `make demo` (main job) and `make test` (whole suite).
# Each creates .venv/ at the repo root and installs zigloc into it by itself.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp
ARGS ?=

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e '.[test,foxglove]'
	$(VENV)/bin/zigloc warm-up || echo "zigloc warm-up failed: the kernels are JIT-compiled at the first start instead"
	touch $(STAMP)

.PHONY: demo test lint bench install
install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/zigloc demo $(ARGS)

test: $(STAMP)
	bash scripts/system-packages.sh
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/pytest -n 2 --dist loadfile

bench: $(STAMP)
	$(VENV)/bin/python bench/run_all.py
