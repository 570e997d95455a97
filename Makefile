# Every target sets itself up: a fresh clone needs nothing installed but Python 3.10+.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test test-fast lint format docs docs-serve compare ablation sweep suite bench generalize clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)  ## the whole suite, slow learning tests included
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=25

test-fast: $(STAMP)  ## the default fast suite
	$(PY) -m pytest -q -n 2 --dist loadgroup -m "not slow"

DOCS_STAMP := $(VENV)/.installed-docs

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)  ## the documentation site into site/ (offline; broken links and references fail)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

docs-serve: $(DOCS_STAMP)  ## the site at http://127.0.0.1:8000, rebuilt on every edit
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

lint: $(STAMP)  ## ruff (lint and format) and mypy over the core
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

compare: $(STAMP)  ## the main job: the paper's comparison
	$(PY) experiments/compare.py $(ARGS)

ablation: $(STAMP)  ## each component added to DQN and removed from all, on three maps (results/ablation)
	$(PY) experiments/ablation.py $(ARGS)

sweep: $(STAMP)
	$(PY) experiments/sweep.py $(ARGS)

suite: $(STAMP)  ## the default preset on the map suite and every preset map (results/suite/by_shape.md)
	$(PY) experiments/sweep.py --spec experiments/suite.toml $(ARGS)

bench: $(STAMP)
	$(PY) experiments/bench.py $(ARGS)

generalize: $(STAMP)  ## one agent on random maps, scored on held-out maps
	$(PY) experiments/generalize.py $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis site
