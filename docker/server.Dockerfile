# The rndf gRPC server (rndf-server), CPU. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t rndf-server .            # public base image
#   make image                                                           # this repo's machines
# Configuration: RNDF_* environment variables (rndf-server --help); docker/README.md.
# The base is an argument so that a local stand-in for python:3.11-slim (Debian bookworm with
# python3 and python3-venv) can be used where no registry is reachable. Few instructions:
# every one is a full copy of the file system with Docker's vfs storage driver.
ARG BASE=python:3.11-slim-bookworm

# ---- builder: a virtual environment with rndf[server], and the C kernel compiled ------------
FROM ${BASE} AS builder
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RNDF_NATIVE_CACHE=/opt/rndf/native
# gcc builds the kernel (rndf/native.py); Debian bookworm's versions, the same on both bases.
# torch: the CPU build. A wheel in docker/wheels/ (make image copies the one in $PIP_FIND_LINKS)
# is installed from there; otherwise the CPU index is asked (PyPI's torch pulls CUDA's libraries).
COPY docker/wheels/ /tmp/wheels/
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/rndf/venv \
 && if ls /tmp/wheels/torch-"${TORCH_VERSION}"*.whl >/dev/null 2>&1; then \
      pip install /tmp/wheels/torch-"${TORCH_VERSION}"*.whl; \
    else \
      pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"; \
    fi \
 && rm -rf /tmp/wheels
COPY . /src
# rndf[server] (not editable: the sources stay behind), the kernel compiled where the runtime
# stage looks for it (docker/prebuild_kernel.py), the probe and the stand-in compiler, all
# readable by every user (rndf.native writes the kernel owner-only); then pip leaves
RUN pip install "/src[server]" \
 && python /src/docker/prebuild_kernel.py /opt/rndf/cc-version.txt \
 && install -D -m 0755 /src/docker/kernel-cc.sh /opt/rndf/bin/cc \
 && install -m 0644 /src/docker/healthcheck.py /opt/rndf/healthcheck.py \
 && pip uninstall -y pip \
 && chmod -R a+rX /opt/rndf

# ---- runtime: the environment, the kernel, a non-root user; no compiler, no pip, no tests -----
FROM ${BASE} AS runtime
RUN groupadd --system --gid 10001 rndf \
 && useradd --system --uid 10001 --gid rndf --create-home --home-dir /home/rndf --shell /usr/sbin/nologin rndf
# RNDF_NATIVE_CACHE and CC: the kernel built in the builder stage, found through the stand-in
# compiler (docker/kernel-cc.sh). The server listens on every interface of the container.
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    RNDF_NATIVE_CACHE=/opt/rndf/native \
    CC=/opt/rndf/bin/cc \
    RNDF_ADDRESS=0.0.0.0:50051 \
    RNDF_DEVICE=cpu
USER 10001:10001
WORKDIR /home/rndf
EXPOSE 50051
# SERVING once the models have loaded (NOT_SERVING while they load and during a drain)
HEALTHCHECK --interval=5s --timeout=4s --start-period=60s --retries=3 \
  CMD ["/opt/rndf/venv/bin/python", "/opt/rndf/healthcheck.py"]
# exec form: rndf-server is PID 1 and receives SIGTERM itself (drain, then exit 0)
ENTRYPOINT ["/opt/rndf/venv/bin/rndf-server"]
# the environment last: with the vfs storage driver every instruction after it would copy it again
COPY --from=builder /opt/rndf /opt/rndf
