# One command each: `make test` sets up a fresh machine and runs the suite;
# `make serve` sets it up and serves the shipped models; `make data` builds the
# dataset. Everything lands in .venv (ignored by git).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install test lint serve data stats bench proto clean lock image image-check

install: $(VENV)/.installed

# the two distributions (the server here, the client in clients/), editable, with every
# third-party package at the version of requirements-dev.lock (`make lock` rewrites it)
$(VENV)/.installed: pyproject.toml clients/pyproject.toml requirements-dev.lock
	$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements-dev.lock
	$(BIN)/python -m pip install --quiet --no-deps -e ./clients -e .
	$(BIN)/python -m pip check
	touch $@

# resolve pyproject's ranges afresh: requirements-dev.lock (both distributions, every extra:
# make install, CI) and requirements.lock (what `pop serve` needs: the image), the second
# resolved under the first so that the two agree
FREEZE = pip freeze --all --exclude pop-client --exclude pop-prediction-service \
	--exclude pip --exclude setuptools --exclude wheel
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet ./clients ".[dev]"
	{ echo "# make lock: pip install ./clients '.[dev]' (Python 3.11, Linux x86_64)"; \
	  .lock-venv/bin/python -m $(FREEZE); } > requirements-dev.lock
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet -c requirements-dev.lock ./clients .
	{ echo "# make lock: pip install ./clients . (Python 3.11, Linux x86_64), as in requirements-dev.lock"; \
	  .lock-venv/bin/python -m $(FREEZE); } > requirements.lock
	rm -rf .lock-venv

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	# the client distribution on the oldest Python it supports
	$(BIN)/mypy --python-version 3.10 clients/pop

test: lint
	$(BIN)/python -m pytest

serve: install
	$(BIN)/pop serve

# regenerate the committed gRPC stubs after editing proto/pop/v1/*.proto, and the dataset
# formats' message classes after editing pop/data/waymo/scenario.proto
proto: install
	$(BIN)/python proto/generate.py

data: install
	$(BIN)/pop data build --plan lean

stats: install
	$(BIN)/pop data stats --by-city --markdown docs/data_stats.md --plot docs/history_lengths.png --av2 tests/fixtures/av2

bench: install
	$(BIN)/python bench/data_read.py

# the container image of `pop serve` (deploy/Dockerfile), tagged with the package's version:
# IMAGE_BUILD is any Dockerfile builder, IMAGE_BUILD_ARGS its options, e.g. --build-arg
# BASE_IMAGE=... TORCH_INDEX_URL=... (deploy/README.md); `make image-check` builds it from a
# local Debian base and a local torch with buildah, runs it and predicts (bench/image_check.py)
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
IMAGE ?= pop-prediction-service:$(VERSION)
IMAGE_BUILD ?= docker build
IMAGE_BUILD_ARGS ?=
image:
	$(IMAGE_BUILD) -f deploy/Dockerfile -t $(IMAGE) $(IMAGE_BUILD_ARGS) .

image-check: install
	$(BIN)/python bench/image_check.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
