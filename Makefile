# One command each: `make test` sets up a fresh machine and runs the suite;
# `make serve` sets it up and serves the shipped models; `make data` builds the
# dataset. Everything lands in .venv (ignored by git).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install test lint serve data stats bench proto clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest

serve: install
	$(BIN)/pop serve

# regenerate the committed gRPC stubs after editing proto/pop/v1/*.proto
proto: install
	$(BIN)/python proto/generate.py

data: install
	$(BIN)/pop data build --plan full

stats: install
	$(BIN)/pop data stats --by-city --markdown docs/data_stats.md --plot docs/history_lengths.png --av2 tests/fixtures/av2

bench: install
	$(BIN)/python bench/data_read.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
