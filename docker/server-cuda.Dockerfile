# The rndf gRPC server on an NVIDIA GPU (RNDF_DEVICE=cuda). Build from the repository root:
#   docker build -f docker/server-cuda.Dockerfile -t rndf-server:cuda .
#   docker run --gpus all -p 50051:50051 rndf-server:cuda
# torch's CUDA wheels carry CUDA's libraries, so the small "base" flavour of nvidia/cuda is
# enough (the driver comes from the host through the NVIDIA container toolkit). On the GPU the
# models run through torch (rndf.fast); the C kernel is the CPU's and is not built here.
ARG BASE=nvidia/cuda:12.8.1-base-ubuntu24.04

# ---- builder: a virtual environment with rndf[server] and torch's CUDA build ------------------
FROM ${BASE} AS builder
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/rndf/venv \
 && pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY . /src
RUN pip install "/src[server]" \
 && install -D -m 0644 /src/docker/healthcheck.py /opt/rndf/healthcheck.py \
 && pip uninstall -y pip

# ---- runtime: python3, the environment, a non-root user ----------------------------------------
FROM ${BASE} AS runtime
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 rndf \
 && useradd --system --uid 10001 --gid rndf --create-home --home-dir /home/rndf --shell /usr/sbin/nologin rndf
COPY --from=builder /opt/rndf /opt/rndf
ENV PATH=/opt/rndf/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    RNDF_NATIVE=0 \
    RNDF_ADDRESS=0.0.0.0:50051 \
    RNDF_DEVICE=cuda
USER 10001:10001
WORKDIR /home/rndf
EXPOSE 50051
HEALTHCHECK --interval=5s --timeout=4s --start-period=120s --retries=3 \
  CMD ["/opt/rndf/venv/bin/python", "/opt/rndf/healthcheck.py"]
ENTRYPOINT ["/opt/rndf/venv/bin/rndf-server"]
