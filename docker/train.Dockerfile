# rndf-train (ground truth, training, evaluation: the "train" extra), CPU. From the repository root:
#   docker build -f docker/train.Dockerfile -t rndf-train .
#   docker run --rm -v "$PWD/data:/work/data" rndf-train data --robot iiwa --configs 2000 --seed 0 --out data/q
# Training takes the C kernel's gradients (rndf_training.native_step), compiled on first use for
# the CPU it runs on (-march=native), so this image keeps gcc; its cache is the user's home.
ARG BASE=python:3.11-slim-bookworm

# ---- builder: a virtual environment with rndf[train] ---------------------------------------------
FROM ${BASE} AS builder
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY docker/wheels/ /tmp/wheels/
RUN python3 -m venv /opt/rndf/venv \
 && if ls /tmp/wheels/torch-"${TORCH_VERSION}"*.whl >/dev/null 2>&1; then \
      pip install /tmp/wheels/torch-"${TORCH_VERSION}"*.whl; \
    else \
      pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"; \
    fi \
 && rm -rf /tmp/wheels
COPY . /src
RUN pip install "/src[train]" \
 && pip uninstall -y pip

# ---- runtime: the environment, gcc for the kernel, a non-root user --------------------------------
FROM ${BASE} AS runtime
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 rndf \
 && useradd --system --uid 10001 --gid rndf --create-home --home-dir /home/rndf --shell /usr/sbin/nologin rndf \
 && install -d -o 10001 -g 10001 /work
COPY --from=builder /opt/rndf /opt/rndf
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg
USER 10001:10001
WORKDIR /work
ENTRYPOINT ["/opt/rndf/venv/bin/rndf-train"]
CMD ["--help"]
