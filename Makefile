# Quick start (see README.md):
#   make run    set everything up and run the main job
#   make test   set everything up and run the tests (what CI runs)
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup run test lint proto data check-gt

setup:
	scripts/setup.sh

# Main job (until the server lands): generate a small exact ground-truth dataset
# for the iiwa and print its statistics.
run: setup
	$(VENV)/bin/rndf-train data --robot iiwa --configs 2000 --seed 0 --out data/iiwa-quickstart
	$(VENV)/bin/rndf-train stats data/iiwa-quickstart

test: setup
	$(VENV)/bin/ruff check .
	$(PY) scripts/generate_proto.py --check
	$(PY) -m pytest

lint:
	$(VENV)/bin/ruff check .

proto:
	$(PY) scripts/generate_proto.py

# The training and evaluation sets used for the bundled models (see docs/datasets.md).
data: setup
	$(VENV)/bin/rndf-train data --robot iiwa --configs 100000 --seed 0 --out data/iiwa-train
	$(VENV)/bin/rndf-train data --robot iiwa --configs 1000 --seed 1 --out data/iiwa-test

check-gt: setup
	$(VENV)/bin/rndf-train check-gt --robot iiwa
