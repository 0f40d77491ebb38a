# Quick start (see README.md):
#   make run    set everything up and run the main job
#   make test   set everything up and run the tests (what CI runs)
VENV ?= .venv
PY := $(VENV)/bin/python
# pytest workers for make test (pytest-xdist; whole test files to each, so that a module's
# fixtures are built once); TEST_WORKERS=0 runs the suite in this process
TEST_WORKERS ?= 2

.PHONY: setup run test lint typecheck proto buf data check-gt quickstart-data wheel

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
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile

lint:
	$(VENV)/bin/ruff check .

# The distribution as a wheel in dist/, for machines without a clone (README.md, "Installing"):
# pip install dist/rndf-*.whl (the client), 'dist/rndf-...whl[server]' and so on for the extras.
# Needs only a Python with pip (setuptools comes by pip's build isolation); build/ is emptied
# first so that no module deleted since the last build stays in the wheel.
WHEEL_PYTHON ?= $(if $(wildcard $(PY)),$(PY),python3)
wheel:
	rm -rf build/lib build/bdist.*
	$(WHEEL_PYTHON) -m pip wheel --no-deps -w dist .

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

# Container images, compose and Kubernetes: docker/README.md. Not part of `make test`.
# DOCKER_BASE: the base image (default: the Dockerfiles' own, python:3.11-slim-bookworm /
# debian:bookworm-slim; a local stand-in, local/debian:bookworm, is used where it exists).
IMAGE ?= rndf-server:dev
DOCKER_BASE ?= $(shell docker image inspect local/debian:bookworm >/dev/null 2>&1 && echo local/debian:bookworm)
BASE_ARG = $(if $(DOCKER_BASE),--build-arg BASE=$(DOCKER_BASE))

.PHONY: docker-wheels image image-test image-train image-cuda compose-images compose-test

# the CPU torch wheel of $PIP_FIND_LINKS, where there is one, into the build context
docker-wheels:
	@for wheel in $(PIP_FIND_LINKS)/torch-2.13.0+cpu-*.whl; do \
	  if [ -f "$$wheel" ]; then cp -u "$$wheel" docker/wheels/; fi; done

image: docker-wheels
	docker build -f docker/server.Dockerfile $(BASE_ARG) -t $(IMAGE) .
	@docker image inspect -f '$(IMAGE): {{.Size}} bytes' $(IMAGE)

image-test: setup image
	$(PY) docker/image_test.py --image $(IMAGE)

image-train: docker-wheels
	docker build -f docker/train.Dockerfile $(BASE_ARG) -t rndf-train:dev .

image-cuda:
	docker build -f docker/server-cuda.Dockerfile -t rndf-server:cuda .

compose-images: image
	docker build $(BASE_ARG) -t rndf-proxy:dev docker/proxy
	docker build $(BASE_ARG) -t rndf-prometheus:dev docker/prometheus

compose-test: setup compose-images
	$(PY) docker/compose_test.py
