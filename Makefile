# Quick start (see README.md):
#   make run    set everything up and run the main job
#   make test   set everything up and run the tests (what CI runs)
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test lint typecheck proto buf data check-gt quickstart-data

setup:
	scripts/setup.sh

# Main job: the gRPC server on the bundled pretrained iiwa models, 127.0.0.1:50051
# (flags and RNDF_* environment variables: rndf-server --help).
run: setup
	$(VENV)/bin/rndf-server

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy
	$(PY) scripts/generate_proto.py --check
	scripts/buf.sh
	$(PY) -m pytest

lint:
	$(VENV)/bin/ruff check .

# mypy --strict on the client SDK and the model core (settings in pyproject.toml)
typecheck:
	$(VENV)/bin/mypy

proto:
	$(PY) scripts/generate_proto.py

buf:
	scripts/buf.sh

# The training and evaluation sets used for the bundled models (see docs/datasets.md).
data: setup
	$(VENV)/bin/rndf-train data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
	$(VENV)/bin/rndf-train data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

check-gt: setup
	$(VENV)/bin/rndf-train check-gt --robot iiwa

# A small dataset to look at: 2,000 configurations x 200 points, and its statistics.
quickstart-data: setup
	$(VENV)/bin/rndf-train data --robot iiwa --configs 2000 --seed 0 --out data/iiwa-quickstart
	$(VENV)/bin/rndf-train stats data/iiwa-quickstart
